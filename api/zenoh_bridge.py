"""The zenoh bridge: the same sample batches and prior patches as HTTP, over zenoh.

- subscriber `mollsvc/@v1/missions/*/samples`: a JSON batch as for POST …/samples (same
  validation and idempotency); the counts (or {"batch_id", "error"}) are published on
  `mollsvc/@v1/missions/{m}/counts`;
- queryable `mollsvc/@v1/missions/*/prior` with parameters x, y, radius, crs, format,
  scale, step as for GET …/prior; the reply payload holds the same bytes as the HTTP body, its
  encoding the media type; errors reply with {"detail": …}.
Runs in peer mode, listening on `zenoh_listen` (and connecting to `zenoh_connect`).
"""

from __future__ import annotations

import json
import logging

import zenoh
from fastapi import FastAPI

from api.patches import encode_patch
from api.routes.missions import SamplesIn
from api.settings import Settings
from mollsvc.errors import MollsvcError
from mollsvc.service.missions import SampleBatch

log = logging.getLogger(__name__)

PREFIX = "mollsvc/@v1/missions"


def zenoh_config(listen: list[str], connect: list[str]) -> zenoh.Config:
    """Peer mode on explicit endpoints, no multicast scouting (deterministic, loopback-safe)."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def _mission_of(key: str) -> str:
    parts = str(key).split("/")
    return parts[3] if len(parts) >= 5 else ""


class ZenohBridge:
    """Declares the subscriber and the queryable on a session of its own."""

    def __init__(self, app: FastAPI, settings: Settings) -> None:
        self.service = app.state.service
        self.metrics = app.state.metrics
        self.settings = settings
        self.session: zenoh.Session | None = None
        self._handles: list = []

    def start(self) -> None:
        self.session = zenoh.open(
            zenoh_config(self.settings.zenoh_listen, self.settings.zenoh_connect)
        )
        self._handles = [
            self.session.declare_subscriber(f"{PREFIX}/*/samples", self._on_samples),
            self.session.declare_queryable(f"{PREFIX}/*/prior", self._on_prior),
        ]
        log.info("zenoh bridge listening on %s", self.settings.zenoh_listen)

    def stop(self) -> None:
        for handle in self._handles:
            handle.undeclare()
        if self.session is not None:
            self.session.close()
        self.session = None

    def _on_samples(self, sample: zenoh.Sample) -> None:
        mission = _mission_of(sample.key_expr)
        batch_id = None
        try:
            parsed = SamplesIn.model_validate_json(sample.payload.to_bytes())
            batch_id = parsed.batch_id
            vehicle = (parsed.vehicle.x, parsed.vehicle.y) if parsed.vehicle else None
            batch = SampleBatch.from_rows(
                parsed.batch_id, parsed.samples or [], parsed.crs, vehicle
            )
            result = self.service.ingest(mission, batch).to_dict()
            if not result["duplicate"]:
                self.metrics.samples.labels(mission).inc(result["received"])
            self.metrics.model_version.labels(mission).set(result["model_version"])
        except (MollsvcError, ValueError) as exc:
            result = {"batch_id": batch_id, "error": str(exc)}
        self.session.put(f"{PREFIX}/{mission}/counts", json.dumps(result))

    def _on_prior(self, query: zenoh.Query) -> None:
        mission = _mission_of(query.key_expr)
        params = query.parameters
        try:
            body, media, _ = encode_patch(
                self.service,
                self.settings,
                mission,
                float(params.get("x")),
                float(params.get("y")),
                float(params.get("radius") or 75.0),
                params.get("crs") or None,
                params.get("format") or "npy",
                params.get("scale") or "cost",
                int(params.get("step") or 1),
            )
            query.reply(query.key_expr, body, encoding=zenoh.Encoding(media))
        except (MollsvcError, ValueError, TypeError) as exc:
            query.reply_err(json.dumps({"detail": str(exc)}))
