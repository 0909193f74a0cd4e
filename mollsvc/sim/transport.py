"""How the simulated vehicle talks to mollsvc: HTTP on loopback (the real API, npy bodies)
or in-process (the same service layer below the API, for large experiment batches)."""

from __future__ import annotations

import io
import urllib.parse
import urllib.request

import numpy as np
from numpy.typing import NDArray

from mollsvc.service.missions import MissionService, SampleBatch
from mollsvc.service.patches import prior_patch
from mollsvc.sim.planner import PriorPatch
from tiles.grid import GridSpec


class InProcessClient:
    """Calls MissionService directly: ingest a batch, predict a window."""

    def __init__(self, service: MissionService, mission_id: str) -> None:
        self.service, self.mission = service, mission_id
        record = service.mission(mission_id)
        self.grid = service.scenes.open(record.scene).grid

    def push(self, batch_id: str, rows: NDArray, vehicle: tuple[float, float]) -> None:
        self.service.ingest(self.mission, SampleBatch.from_rows(batch_id, rows, None, vehicle))

    def prior(self, x: float, y: float, radius_m: float, step: int = 1) -> PriorPatch:
        p, _ = prior_patch(self.service, self.mission, x, y, radius_m, step=step)
        return PriorPatch(
            int(p.window.row_off), int(p.window.col_off), p.mu, p.sigma, p.confident, step
        )


class HttpClient:
    """The vehicle's side of the REST API: npy sample batches, npy prior patches."""

    def __init__(
        self, base_url: str, mission_id: str, grid: GridSpec, token: str | None = None
    ) -> None:
        self.base = base_url.rstrip("/")
        self.mission, self.grid = mission_id, grid
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}

    def _request(self, method: str, path: str, query: dict, body: bytes | None = None):
        url = f"{self.base}{path}?{urllib.parse.urlencode(query)}"
        headers = dict(self.headers)
        if body is not None:
            headers["Content-Type"] = "application/x-npy"
        request = urllib.request.Request(url, data=body, method=method, headers=headers)
        try:
            return urllib.request.urlopen(request, timeout=30)
        except urllib.error.HTTPError as exc:
            detail = exc.read().decode(errors="replace")
            raise RuntimeError(f"{method} {path}: {exc.code} {detail}") from None

    def push(self, batch_id: str, rows: NDArray, vehicle: tuple[float, float]) -> None:
        buf = io.BytesIO()
        np.save(buf, np.asarray(rows, np.float64))
        query = {"batch_id": batch_id, "vehicle_x": vehicle[0], "vehicle_y": vehicle[1]}
        with self._request("POST", f"/missions/{self.mission}/samples", query, buf.getvalue()):
            pass

    def prior(self, x: float, y: float, radius_m: float, step: int = 1) -> PriorPatch:
        query = {"x": x, "y": y, "radius": radius_m, "format": "npy", "step": step}
        with self._request("GET", f"/missions/{self.mission}/prior", query) as r:
            data = np.load(io.BytesIO(r.read()))
            gt = [float(v) for v in r.headers["X-Transform"].split(",")]
        t = self.grid.transform
        col0 = round((gt[0] - t.c) / t.a)
        row0 = round((gt[3] - t.f) / t.e)
        mu = np.log(data[0].astype(np.float32))  # NaN where no features
        step = round(gt[1] / t.a)
        return PriorPatch(row0, col0, mu, data[1].astype(np.float32), data[2] > 0.5, step)
