"""Shared fixtures: the real data folder beside the repository, temporary data dirs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED_DATA = Path(
    os.environ.get("MOLLSVC_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """`../shared/data` (real imagery, labels, elevation); tests needing it skip without it."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder not found at {SHARED_DATA} (set MOLLSVC_SHARED_DATA)")
    return SHARED_DATA


# Small fits keep ingest fast; the subject of the tests is the tiling, not the mixture quality.
FAST_PARAMS_SAMPLES = 4000


@pytest.fixture(scope="session")
def autzen_scene(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):
    """Autzen ortho (feet, Oregon Lambert) ingested at 0.6 m (→ UTM 10N), nearest, with features.

    About 1700×2300 px: several 512-px blocks in each direction, rotated footprint (no-data
    corners). Returns (store, scene, source path).
    """
    from rasterio.enums import Resampling

    from mollsvc.features import FeatureParams
    from mollsvc.service.scenes import ingest
    from tiles.ingest import InputRaster
    from tiles.store import SceneStore

    source = shared_data / "autzen" / "autzen.jpg"
    store = SceneStore(tmp_path_factory.mktemp("autzen-data"))
    scene = ingest(
        store,
        "autzen",
        [InputRaster("image", source)],
        resolution=0.6,
        resampling=Resampling.nearest,
        params=FeatureParams(mixture_samples=FAST_PARAMS_SAMPLES),
    )
    return store, scene, source
