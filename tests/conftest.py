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


# --- missions: one small Dubai scene, and the mission store over SQLite and PostgreSQL ------


@pytest.fixture(scope="session")
def mission_scene(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):
    """A data dir holding one Dubai scene (tile 2, part 1: 509×544 px at an assigned 0.5 m
    grid, features with small non-default parameters). Returns (data_dir, scene)."""
    from missions_helpers import dubai_image, ingest_dubai

    data_dir = tmp_path_factory.mktemp("missions-data")
    scene = ingest_dubai(
        data_dir, "dubai-t2-1", dubai_image(shared_data, 2, 1), (401000.0, 2790000.0)
    )
    return data_dir, scene


@pytest.fixture(scope="session")
def postgres_url():
    """A URL of a fresh PostgreSQL schema for this session (dropped afterwards); skips
    without MOLLSVC_TEST_POSTGRES_URL."""
    from missions_helpers import POSTGRES_ENV, postgres_base_url, postgres_schema

    base = postgres_base_url()
    if base is None:
        pytest.skip(
            f"{POSTGRES_ENV} not set: PostgreSQL mission-store tests need a server "
            "(CI sets postgresql://postgres@127.0.0.1:5432/test)"
        )
    with postgres_schema(base) as url:
        yield url


@pytest.fixture(params=["sqlite", "postgres"])
def store_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """The mission store URL: a fresh SQLite file, or the session's PostgreSQL schema."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'missions.db'}"
    return request.getfixturevalue("postgres_url")
