"""`mollsvc demo` end to end: serves, drives the three modes (MOLL over HTTP), prints the
comparison and writes its results and plots. Outcomes are reported, not asserted."""

from __future__ import annotations

import json
import socket

from PIL import Image

from api.cli import main
from mollsvc.service.missions import MissionService
from mollsvc.sim.drive import DriveParams


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_demo_runs_end_to_end_and_reports_the_comparison(tmp_path, capsys):
    port = free_port()
    argv = ["demo", "--data-dir", str(tmp_path), "--exit", "--courses", "1"]
    code = main([*argv, "--port", str(port), "--min-distance", "80", "--max-distance", "120"])
    out = capsys.readouterr().out
    assert code == 0
    assert f"http://127.0.0.1:{port}/map" in out
    for line in ("time (s, median)", "distance (m, median)", "interventions (total)"):
        assert line in out
    assert "perception" in out and "moll" in out and "oracle" in out
    report = json.loads((tmp_path / "demo" / "table1.json").read_text())
    (course,) = report["courses"]
    assert {"perception", "moll", "oracle"} <= course.keys()
    assert course["moll"]["time_s"] > 0 and report["missions"]
    with Image.open(tmp_path / "demo" / "course-0.png") as image:
        assert image.size[0] > 300
    # MOLL drove the experts learner, with a noise fitted per mixture component
    service = MissionService.open(str(tmp_path), None, 64 << 20)
    (mission,) = report["missions"]
    summary = service.summary(mission)
    assert summary["hyperparameters"]["learner"] == "experts"
    assert report["hyperparameters"] == summary["hyperparameters"]  # recorded with the results
    assert report["drive"]["prior_cap"] == DriveParams().prior_cap
    assert len(summary["component_sigma_l"]) == 6
