"""The scene store: one folder per scene in the data directory, with a small JSON manifest.

Layout::

    DATA_DIR/scenes/NAME/scene.json      manifest: grid, georeference, layers
    DATA_DIR/scenes/NAME/LAYER.tif       one COG per layer (image, bw, dem, dsm, dtm, features-…)

A scene is built in a hidden staging folder and renamed into place when complete, so a
failed or interrupted ingest leaves no scene behind.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rasterio.windows import Window

from tiles.cache import BlockCache
from tiles.errors import InvalidInput, LayerNotFound, SceneExists, SceneNotFound
from tiles.grid import GridSpec
from tiles.reader import RasterReader

MANIFEST = "scene.json"
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
GEOREF_SURVEYED = "surveyed"
GEOREF_ASSIGNED = "assigned, not surveyed"


def check_scene_name(name: str) -> str:
    """`name` if usable as a scene name (1–64 of letters, digits, '_', '-', '.')."""
    if not NAME_PATTERN.match(name):
        raise InvalidInput(
            f"invalid scene name {name!r}: use 1–64 letters, digits, '_', '-' or '.', "
            "starting with a letter or digit"
        )
    return name


@dataclass(frozen=True)
class Layer:
    """One stored raster of a scene: its file (relative to the scene folder) and band names."""

    name: str
    file: str
    kind: str
    bands: tuple[str, ...]
    source: str | None = None

    def to_dict(self) -> dict:
        return {
            "file": self.file,
            "kind": self.kind,
            "bands": list(self.bands),
            "source": self.source,
        }

    @classmethod
    def from_dict(cls, name: str, d: dict) -> Layer:
        return cls(name, d["file"], d["kind"], tuple(d["bands"]), d.get("source"))


def write_json_atomic(path: Path, payload: dict) -> None:
    """Write JSON to `path` so that readers see the old or the new file, never a torn one."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(payload, fh, indent=2)
        fh.flush()
        os.fsync(fh.fileno())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


class Scene:
    """A stored scene: its grid, georeference status, layers, and window reads through the cache."""

    def __init__(self, folder: Path, cache: BlockCache) -> None:
        self.folder = folder
        self.cache = cache
        with open(folder / MANIFEST) as fh:
            self.manifest: dict = json.load(fh)
        self.name: str = self.manifest["name"]
        self.grid = GridSpec.from_dict(self.manifest["grid"])
        self._readers: dict[str, RasterReader] = {}
        self._lock = threading.Lock()

    @property
    def georeference(self) -> str:
        """'surveyed', or 'assigned, not surveyed' (a grid the user gave to unreferenced data)."""
        return self.manifest["georeference"]["status"]

    @property
    def layers(self) -> dict[str, Layer]:
        return {n: Layer.from_dict(n, d) for n, d in self.manifest["layers"].items()}

    def layer(self, name: str) -> Layer:
        try:
            return self.layers[name]
        except KeyError:
            raise LayerNotFound(
                f"scene {self.name!r} has no layer {name!r}; it has: {', '.join(self.layers)}"
            ) from None

    def path(self, layer: str) -> Path:
        return self.folder / self.layer(layer).file

    def reader(self, layer: str) -> RasterReader:
        """The cached-block reader of a layer (one per layer, shared by threads)."""
        with self._lock:
            reader = self._readers.get(layer)
            if reader is None:
                reader = self._readers[layer] = RasterReader(self.path(layer), self.cache)
            return reader

    def read(self, layer: str, window: Window, bands: list[int] | None = None) -> np.ma.MaskedArray:
        """Pixels (bands, rows, cols) of `window` of a layer on the scene grid; outside → masked."""
        return self.reader(layer).read(window, bands)

    def add_layer(self, layer: Layer) -> None:
        """Record a layer whose file is already in the scene folder (atomic manifest update)."""
        if not (self.folder / layer.file).exists():
            raise InvalidInput(f"layer file {layer.file} is missing from scene {self.name!r}")
        with self._lock:
            self.manifest["layers"][layer.name] = layer.to_dict()
            self._readers.pop(layer.name, None)
            write_json_atomic(self.folder / MANIFEST, self.manifest)

    def close(self) -> None:
        with self._lock:
            for reader in self._readers.values():
                reader.close()
            self._readers.clear()


class SceneStore:
    """All scenes under `data_dir/scenes`, sharing one block cache."""

    def __init__(self, data_dir: str | Path, cache: BlockCache | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.root = self.data_dir / "scenes"
        self.cache = cache if cache is not None else BlockCache()
        self._open: dict[str, Scene] = {}
        self._lock = threading.Lock()

    def names(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(
            p.name
            for p in self.root.iterdir()
            if not p.name.startswith(".") and (p / MANIFEST).is_file()
        )

    def exists(self, name: str) -> bool:
        return (self.root / name / MANIFEST).is_file()

    def open(self, name: str) -> Scene:
        """The scene called `name` (opened once, then shared)."""
        check_scene_name(name)
        with self._lock:
            scene = self._open.get(name)
            if scene is None:
                if not self.exists(name):
                    known = ", ".join(self.names()) or "none"
                    raise SceneNotFound(f"no scene {name!r} (scenes: {known})")
                scene = self._open[name] = Scene(self.root / name, self.cache)
            return scene

    @contextmanager
    def staging(self, name: str) -> Iterator[Path]:
        """A hidden folder to build scene `name` in, renamed into place when the block succeeds.

        The block must leave a manifest in the folder; on any error the folder is removed.
        """
        check_scene_name(name)
        if self.exists(name):
            raise SceneExists(f"scene {name!r} already exists")
        self.root.mkdir(parents=True, exist_ok=True)
        folder = Path(tempfile.mkdtemp(dir=self.root, prefix=f".staging-{name}-"))
        try:
            yield folder
            if not (folder / MANIFEST).is_file():
                raise InvalidInput(f"scene {name!r} was not completed (no manifest)")
            if self.exists(name):
                raise SceneExists(f"scene {name!r} was created meanwhile")
            folder.chmod(0o755)
            os.rename(folder, self.root / name)
        finally:
            if folder.exists():
                shutil.rmtree(folder, ignore_errors=True)
