"""Table 1: perception-only vs MOLL vs the oracle prior on the same seeded courses.

For every course each mode drives from the same start to the same goal with the same
perception noise seed; MOLL learns from scratch on a fresh mission (no prior training),
once per learner configuration (columns "moll" and "moll-<learner>"). Reported per course
and as medians: time (s), distance (m), average speed (m/s), interventions, and each MOLL
column's share of the oracle's time gain, (T_perception − T_moll) / (T_perception − T_oracle).
Beside the medians, totals over the courses (an unfinished course counts the time it was
driven, the run's limit) with the same share of their times, and how many courses each MOLL
column drove faster than perception only: a median of ten chaotic drives, and so a ratio
of two medians' differences, moves with a single course.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from mollsvc.plots import png_figure
from mollsvc.sim.courses import Course
from mollsvc.sim.drive import MODES, DriveParams, PriorClient, RunResult, drive
from mollsvc.sim.explain import SOURCES
from mollsvc.sim.perception import Perception
from mollsvc.sim.world import World

Log = Callable[[str], None]


def run_table1(
    world: World,
    courses: list[Course],
    new_client: Callable[[Course, str], PriorClient],
    *,
    columns: dict[str, tuple[str, str | None]] | None = None,
    params: DriveParams | None = None,
    perception: Perception | None = None,
    log: Log | None = None,
) -> dict[int, dict[str, RunResult]]:
    """Drive every course in every column: name → (mode, learner); default one column per
    mode, "moll" with the service's default learner (learner None). `new_client(course,
    learner)` gives MOLL a fresh mission."""
    columns = columns or {m: (m, None) for m in MODES}
    out: dict[int, dict[str, RunResult]] = {}
    for course in courses:
        out[course.index] = {}
        for name, (mode, learner) in columns.items():
            started = time.perf_counter()
            client = new_client(course, learner) if mode == "moll" else None
            result = drive(
                world,
                course.start,
                course.goal,
                mode,
                client=client,
                params=params,
                perception=perception,
                seed=course.index,
            )
            out[course.index][name] = result
            if log is not None:
                log(
                    f"course {course.index} ({course.length_m:.0f} m) {name:<12} "
                    f"{result.time_s:7.1f} s {result.distance_m:7.1f} m "
                    f"{result.interventions} interventions"
                    f"{'' if result.finished else ' (unfinished)'} "
                    f"[{time.perf_counter() - started:.1f} s wall]"
                )
    return out


MIN_ORACLE_GAIN = 0.02
"""Below this fraction of the perception-only time the oracle's gain is noise: no share."""


def moll_columns(names) -> list[str]:
    """The MOLL columns among column names."""
    return [n for n in names if n == "moll" or n.startswith("moll-")]


def moll_share(t_perception: float, t_moll: float, t_oracle: float) -> float | None:
    """MOLL's share of the oracle's time gain; None when the oracle gains less than
    MIN_ORACLE_GAIN of the perception-only time (a ratio of noise)."""
    gain = t_perception - t_oracle
    if gain <= MIN_ORACLE_GAIN * t_perception:
        return None
    return (t_perception - t_moll) / gain


def summary(results: dict[int, dict[str, RunResult]], courses: list[Course]) -> dict:
    """JSON-ready per-course values and medians per mode."""
    per_course = []
    for c in courses:
        runs = results[c.index]
        row = {
            "course": c.index,
            "start": list(c.start),
            "goal": list(c.goal),
            "straight_m": round(c.length_m, 1),
            **{m: r.to_dict() for m, r in runs.items()},
        }
        if {"perception", "oracle"} <= runs.keys():
            for m in moll_columns(runs):
                row[f"{m}_share_of_oracle_gain"] = moll_share(
                    runs["perception"].time_s, runs[m].time_s, runs["oracle"].time_s
                )
        per_course.append(row)
    modes = list(next(iter(results.values())).keys()) if results else []
    medians = {}
    for m in modes:
        rs = [results[c.index][m] for c in courses]
        medians[m] = {
            "time_s": float(np.median([r.time_s for r in rs])),
            "distance_m": float(np.median([r.distance_m for r in rs])),
            "speed_mps": float(np.median([r.speed_mps for r in rs])),
            "interventions": int(sum(r.interventions for r in rs)),
            "finished": int(sum(r.finished for r in rs)),
            "no_progress_by_cause": no_progress_causes(rs),
        }
    totals = {
        m: {
            "time_s": float(sum(results[c.index][m].time_s for c in courses)),
            "distance_m": float(sum(results[c.index][m].distance_m for c in courses)),
        }
        for m in modes
    }
    out = {"courses": per_course, "median": medians, "total": totals}
    if "perception" in medians:
        runs = [results[c.index] for c in courses]
        for m in moll_columns(modes):
            medians[m]["courses_faster_than_perception"] = int(
                sum(r[m].time_s < r["perception"].time_s for r in runs)
            )
    if {"perception", "oracle"} <= medians.keys():
        for stats in (medians, totals):
            for m in moll_columns(modes):
                stats[m]["share_of_oracle_gain"] = moll_share(
                    stats["perception"]["time_s"], stats[m]["time_s"], stats["oracle"]["time_s"]
                )
                for key in ("time_s", "distance_m"):
                    stats[m][f"{key[:-2]}_change"] = stats[m][key] / stats["perception"][key] - 1.0
    return out


def no_progress_causes(runs: list[RunResult]) -> dict[str, int]:
    """The no-progress interventions of runs counted by what their map got most wrong
    (`mollsvc.sim.explain`): "overpriced-<source>", the source of the worst overpriced cell
    of the true best way; where none is, "underpriced-<source>", that of the worst
    underpriced cell of the vehicle's own plan; "none" where neither; "unreachable" where
    the true map has no way."""
    causes: dict[str, int] = {}
    for run in runs:
        for event in run.events:
            if event["kind"] == "stuck":
                cause = no_progress_cause(event["explained"])
                causes[cause] = causes.get(cause, 0) + 1
    order = [f"{side}-{s}" for side in ("overpriced", "underpriced") for s in SOURCES]
    order += ["none", "unreachable"]
    return {k: causes[k] for k in order if k in causes}


def no_progress_cause(explained: dict) -> str:
    """One no-progress intervention's cause (see `no_progress_causes`)."""
    if explained.get("true_way", True) is None:
        return "unreachable"
    if explained["worst"]:
        return f"overpriced-{explained['worst'][0]['source']}"
    if explained["worst_underpriced"]:
        return f"underpriced-{explained['worst_underpriced'][0]['source']}"
    return "none"


def format_table(report: dict) -> str:
    """The medians as a text table (time, distance, speed, interventions per mode), the
    total time, and each MOLL column's change against perception only in the median and
    in total."""
    med, total = report["median"], report["total"]
    modes = list(med)
    head = f"{'':<22}" + "".join(f"{m:>14}" for m in modes)
    lines = [head]
    rows = (
        (med, "time_s", "time (s, median)", "{:14.1f}"),
        (med, "distance_m", "distance (m, median)", "{:14.1f}"),
        (med, "speed_mps", "speed (m/s, median)", "{:14.2f}"),
        (med, "interventions", "interventions (total)", "{:14d}"),
        (med, "finished", "finished", "{:14d}"),
        (total, "time_s", "time (s, total)", "{:14.1f}"),
    )
    for stats, key, label, fmt in rows:
        lines.append(f"{label:<22}" + "".join(fmt.format(stats[m][key]) for m in modes))
    if {"perception", "oracle"} <= med.keys():
        oracle = [s["oracle"]["time_s"] / s["perception"]["time_s"] - 1.0 for s in (med, total)]
        lines.append(f"time vs perception-only: oracle {oracle[0]:+.0%} (total {oracle[1]:+.0%})")
        for m in moll_columns(modes):
            lines.append(
                f"  {m}: time {med[m]['time_change']:+.0%}, distance "
                f"{med[m]['distance_change']:+.0%}; {_share_text(med[m])}; faster on "
                f"{med[m]['courses_faster_than_perception']} of {len(report['courses'])} courses"
            )
            lines.append(
                f"  {'':<{len(m)}}  total: time {total[m]['time_change']:+.0%}, distance "
                f"{total[m]['distance_change']:+.0%}; {_share_text(total[m])}"
            )
    for m in modes:
        if causes := med[m].get("no_progress_by_cause"):
            said = ", ".join(f"{k} {n}" for k, n in causes.items())
            lines.append(f"{m}: no progress, the map's worst error: {said}")
    return "\n".join(lines)


def _share_text(stats: dict) -> str:
    share = stats["share_of_oracle_gain"]
    if share is None:
        return f"the oracle gains < {MIN_ORACLE_GAIN:.0%} here: no share"
    return f"share of the oracle's gain {share:.0%}"


def write_report(report: dict, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "table1.json"
    path.write_text(json.dumps(report, indent=1))
    return path


def plot_course(
    image: NDArray[np.uint8],
    world: World,
    course: Course,
    runs: dict[str, RunResult],
    path: Path,
) -> Path:
    """The imagery (rows, cols, 3) with each mode's driven track, start and goal (PNG)."""
    grid = world.grid
    left, bottom, right, top = grid.bounds
    from matplotlib.ticker import MaxNLocator

    with png_figure(path, (7, 7)) as (_fig, ax):
        ax.imshow(image, extent=(left, right, bottom, top))
        colours = {
            "perception": "#ff3b1f",
            "moll": "#00c8ff",
            "moll-seed": "#c04cff",
            "oracle": "#ffe100",
        }
        tracks = np.vstack([r.track for r in runs.values()])
        pad = 30.0
        (x0, y0), (x1, y1) = np.nanmin(tracks, axis=0) - pad, np.nanmax(tracks, axis=0) + pad
        for mode, result in runs.items():
            t = result.track
            ax.plot(
                t[:, 0],
                t[:, 1],
                color=colours.get(mode, "white"),
                lw=2.4,
                alpha=0.9,
                label=f"{mode}: {result.time_s:.0f} s, {result.distance_m:.0f} m, "
                f"{result.interventions} int.",
            )
        ax.plot(*course.start, "wo", ms=7, mec="k")
        ax.plot(*course.goal, "w*", ms=12, mec="k")
        ax.set_xlim(max(x0, left), min(x1, right))
        ax.set_ylim(max(y0, bottom), min(y1, top))
        ax.set_xlabel("easting (m)")
        ax.set_ylabel("northing (m)")
        ax.set_title(f"course {course.index}: start ○ → goal ★", fontsize=10)
        ax.legend(loc="lower left", fontsize=8, framealpha=0.85)
        ax.ticklabel_format(useOffset=False, style="plain")
        ax.xaxis.set_major_locator(MaxNLocator(4))
    return path
