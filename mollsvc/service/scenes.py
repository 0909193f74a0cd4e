"""Scene service: ingest with features, the feature-set registry, and scene summaries.

Feature sets live in DATA_DIR/featuresets/<id>.json so that a set fitted on one scene can be
applied to another (`ingest(..., featureset=…)`), giving features in the same space.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

from rasterio.crs import CRS
from rasterio.enums import Resampling

from mollsvc.features import FeatureParams, FeatureSet
from mollsvc.sample import sample_scene
from mollsvc.service.features import (
    compute_features,
    feature_layer_name,
    fit_and_compute_features,
)
from tiles.errors import InvalidInput, TilesError
from tiles.ingest import AssignedGeoref, InputRaster, ingest_scene
from tiles.store import Scene, SceneStore, write_json_atomic

log = logging.getLogger(__name__)

Progress = Callable[[float, str], None]
FEATURESET_ID = re.compile(r"^fs-[0-9a-f]{12}$")


def _no_progress(fraction: float, message: str) -> None:
    pass


class FeatureSetRegistry:
    """Saved feature sets of a data directory, by id. An id is a digest of the set's
    content, so a set once read stays valid: it is kept in memory (every patch, tile and
    sample batch asks for its mission's set)."""

    def __init__(self, data_dir: str | Path) -> None:
        self.root = Path(data_dir) / "featuresets"
        self._loaded: dict[str, FeatureSet] = {}

    def save(self, featureset: FeatureSet) -> str:
        self.root.mkdir(parents=True, exist_ok=True)
        path = self.root / f"{featureset.id}.json"
        if not path.exists():
            write_json_atomic(path, featureset.to_dict())
        return featureset.id

    def ids(self) -> list[str]:
        return sorted(p.stem for p in self.root.glob("fs-*.json")) if self.root.is_dir() else []

    def load(self, featureset_id: str) -> FeatureSet:
        """A saved feature set by id (`fs-` and 12 hex digits); never a path."""
        loaded = self._loaded.get(featureset_id)
        if loaded is not None:
            return loaded
        path = self.root / f"{featureset_id}.json"
        if not FEATURESET_ID.match(featureset_id) or not path.is_file():
            known = ", ".join(self.ids()) or "none"
            raise InvalidInput(f"no feature set {featureset_id!r} (saved: {known})")
        loaded = self._loaded[featureset_id] = load_feature_set_file(path)
        return loaded


def load_feature_set_file(path: str | Path) -> FeatureSet:
    """A feature set from a JSON file (command line only; HTTP takes ids)."""
    path = Path(path)
    try:
        return FeatureSet.from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InvalidInput(f"{path} is not a readable feature set: {exc}") from None


def ingest(
    store: SceneStore,
    name: str,
    inputs: Sequence[InputRaster],
    *,
    resolution: float | None = None,
    crs: CRS | str | None = None,
    assigned: AssignedGeoref | None = None,
    resampling: Resampling = Resampling.bilinear,
    features: bool = True,
    params: FeatureParams | None = None,
    featureset: FeatureSet | None = None,
    progress: Progress = _no_progress,
) -> Scene:
    """Ingest a scene and (by default) compute its feature stack before it becomes visible.

    With `featureset` the saved set is applied (same feature space as the scene it was fitted
    on); otherwise a new one is fitted on this scene with `params` and saved.
    """
    registry = FeatureSetRegistry(store.data_dir)

    def finalize(scene: Scene, report: Progress) -> None:
        if featureset is None:
            fitted, _ = fit_and_compute_features(scene, params, progress=report)
        else:
            fitted = featureset
            compute_features(scene, fitted, progress=report)
        scene.manifest["default_feature_set"] = fitted.id
        write_json_atomic(scene.folder / "scene.json", scene.manifest)
        registry.save(fitted)

    return ingest_scene(
        store,
        name,
        inputs,
        resolution=resolution,
        crs=crs,
        assigned=assigned,
        resampling=resampling,
        finalize=finalize if features else None,
        progress=progress,
    )


def scene_summary(store: SceneStore, name: str) -> dict:
    """What a user wants to know about a scene: grid, bounds, layers, features, cache stats."""
    scene = store.open(name)
    grid = scene.grid
    registry = FeatureSetRegistry(store.data_dir)
    layers = {
        n: {"kind": ly.kind, "bands": list(ly.bands), "file": ly.file}
        for n, ly in scene.layers.items()
    }
    features = {}
    for layer in scene.layers.values():
        if layer.kind == "features" and layer.source:
            fs = registry.load(layer.source)
            features[layer.source] = {
                "layer": feature_layer_name(layer.source),
                "names": list(fs.names),
                "ranges": {
                    n: [float(lo), float(hi)]
                    for n, lo, hi in zip(fs.raw_names, fs.low, fs.high, strict=True)
                },
                "params": fs.to_dict()["params"],
            }
    cache = store.cache.stats()
    return {
        "name": scene.name,
        "georeference": scene.manifest["georeference"],
        "crs": grid.crs.to_string(),
        "resolution_m": grid.resolution,
        "width": grid.width,
        "height": grid.height,
        "bounds": list(grid.bounds),
        "area_km2": grid.width * grid.height * grid.resolution**2 / 1e6,
        "layers": layers,
        "default_feature_set": scene.manifest.get("default_feature_set"),
        "feature_sets": features,
        "cache": {
            "hits": cache.hits,
            "misses": cache.misses,
            "evictions": cache.evictions,
            "hit_rate": cache.hit_rate,
            "bytes": cache.bytes,
            "max_bytes": cache.max_bytes,
        },
    }


def register_sample_scene(
    store: SceneStore,
    progress: Progress = _no_progress,
    params: FeatureParams | None = None,
) -> str:
    """Ingest the bundled sample scene into `store` unless it is there; returns its name.
    With feature `params` other than the defaults it is its own scene, named after them
    (e.g. `dubai-sample-gmm12` for 12 mixture components); parameters only elevation uses
    (height steps) do not count: the sample is imagery."""
    sample = sample_scene()
    name = sample.name
    imagery = ("image",)  # parameters only elevation uses do not make another scene
    params = params.for_inputs(imagery) if params is not None else None
    default = FeatureParams().for_inputs(imagery)
    if params is not None and params != default:
        name = f"{sample.name}-{params_tag(params, default)}"
    if not store.exists(name):
        ingest(
            store,
            name,
            [InputRaster("image", sample.image)],
            assigned=AssignedGeoref(
                CRS.from_user_input(sample.crs), sample.pixel_size_m, sample.origin
            ),
            params=params,
            progress=progress,
        )
    return name


def params_tag(params: FeatureParams, default: FeatureParams | None = None) -> str:
    """A short name for feature parameters other than `default` (the defaults): `gmm<n>`
    when only the mixture size differs, else a hash of the parameters (without height
    steps when there are none, so names given before they existed stay)."""
    base = asdict(default or FeatureParams())
    differ = {k: v for k, v in asdict(params).items() if v != base[k]}
    if set(differ) == {"mixture_components"}:
        return f"gmm{differ['mixture_components']}"
    fields = asdict(params)
    if not fields["height_steps_m"]:
        del fields["height_steps_m"]
    text = json.dumps(fields, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:8]


def warm_feature_blocks(store: SceneStore, max_bytes: int) -> list[str]:
    """Read the default feature stack (full resolution) of scenes into the paging cache,
    newest scenes first, each whose blocks still fit `max_bytes` in all; returns their names.

    A vehicle's first batches and patches then decode nothing: on the sample scene the first
    patches of ten vehicles starting at once took 50–190 ms in the server, 9–30 ms warm."""
    scenes = [store.open(name) for name in store.names()]
    scenes.sort(key=lambda scene: str(scene.manifest.get("created", "")), reverse=True)
    warmed, left = [], max_bytes
    for scene in scenes:
        fs_id = scene.manifest.get("default_feature_set")
        if not fs_id:
            continue
        try:
            reader = scene.reader(feature_layer_name(fs_id))
            size = reader.decoded_bytes()
            if size > left:
                continue
            reader.preload()
        except (OSError, TilesError) as exc:  # a scene that cannot be read stays cold
            log.warning("scene %s: feature blocks not read into the cache: %s", scene.name, exc)
            continue
        left -= size
        warmed.append(scene.name)
    return warmed
