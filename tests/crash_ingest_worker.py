"""A mission client for the crash tests: ingests numbered batches, acknowledging each.

    python crash_ingest_worker.py DATA_DIR DATABASE_URL MISSION_ID BATCHES_NPZ [FIRST]

opens the mission with a fresh `MissionService` and ingests batches FIRST, FIRST+1, … of
BATCHES_NPZ (arrays x, y, cost, range_m and `starts`, the first sample of each batch; batch
i has id "batch-<i>"), printing "ACK <batch_id>" and flushing stdout after each `ingest`
returns. The test kills it with SIGKILL at random moments.

    python crash_ingest_worker.py --serve

imports everything once and then, for each line "RUN DATA_DIR DATABASE_URL MISSION_ID
BATCHES_NPZ" on stdin, forks a child that does the above (the child first prints
"CHILD <pid>"); when the child has ended the server prints "EXIT <pid> <status>". This makes
each trial cost a fork instead of a Python start-up with numpy, scipy and scikit-learn.
Nothing touches a database or a raster before the fork.
"""

from __future__ import annotations

import itertools
import os
import sys

import numpy as np

from mollsvc.service.missions import MissionService, SampleBatch


def batch_id(i: int) -> str:
    return f"batch-{i}"


def load_batches(path: str) -> list[SampleBatch]:
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    bounds = [*arrays["starts"].tolist(), len(arrays["x"])]
    return [
        SampleBatch(
            batch_id(i),
            arrays["x"][a:b],
            arrays["y"][a:b],
            arrays["cost"][a:b],
            arrays["range_m"][a:b],
        )
        for i, (a, b) in enumerate(itertools.pairwise(bounds))
    ]


def run(data_dir: str, url: str, mission_id: str, batches_npz: str, first: int = 0) -> None:
    service = MissionService.open(data_dir, url)
    for batch in load_batches(batches_npz)[first:]:
        service.ingest(mission_id, batch)
        sys.stdout.write(f"ACK {batch.batch_id}\n")
        sys.stdout.flush()


def serve() -> None:
    sys.stdout.write("READY\n")
    sys.stdout.flush()
    for line in sys.stdin:
        command, *args = line.split()
        if command != "RUN":
            continue
        sys.stdout.flush()
        pid = os.fork()
        if pid == 0:
            code = 0
            try:
                sys.stdout.write(f"CHILD {os.getpid()}\n")
                sys.stdout.flush()
                run(*args)
            except BaseException as exc:
                sys.stderr.write(f"worker failed: {exc!r}\n")
                code = 1
            finally:
                sys.stdout.flush()
                os._exit(code)
        _, status = os.waitpid(pid, 0)
        sys.stdout.write(f"EXIT {pid} {status}\n")
        sys.stdout.flush()


if __name__ == "__main__":
    if sys.argv[1:] == ["--serve"]:
        serve()
    else:
        data_dir, url, mission_id, npz, *rest = sys.argv[1:]
        run(data_dir, url, mission_id, npz, int(rest[0]) if rest else 0)
