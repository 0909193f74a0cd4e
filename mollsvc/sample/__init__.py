"""The bundled sample scene: one real labelled satellite image (CC0), see LICENSE.md."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).parent


@dataclass(frozen=True)
class SampleScene:
    """Files and assigned grid of the bundled scene (origin: upper-left corner, metres)."""

    name: str
    image: Path
    labels: Path
    legend: Path
    crs: str
    pixel_size_m: float
    origin: tuple[float, float]


def sample_scene() -> SampleScene:
    meta = json.loads((HERE / "sample.json").read_text())
    return SampleScene(
        meta["name"],
        HERE / meta["image"],
        HERE / meta["labels"],
        HERE / meta["legend"],
        meta["crs"],
        float(meta["pixel_size_m"]),
        (float(meta["origin"][0]), float(meta["origin"][1])),
    )
