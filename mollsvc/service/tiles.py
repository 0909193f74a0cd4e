"""Web tiles of scenes (imagery, any feature) and of missions (cost, sigma, confidence).

Sources read through the paging cache at the COG overview level matching the tile; a
mission tile predicts on the feature overview (nearest-subsampled features, so each pixel is
the exact prediction of a scene cell) and is warped like any layer. Encoded tiles are kept
in a byte-bounded LRU keyed like their ETag: (kind, id, layer, version, TMS, z, x, y, format,
style), so a new model version makes new keys and old tiles age out.
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass

import numpy as np
from rasterio.windows import Window

from mollsvc.costs import from_log_cost, to_log_cost
from mollsvc.errors import InvalidParameters
from mollsvc.service.features import feature_layer_name
from mollsvc.service.missions import MissionService, predict_stack, shift_cells
from mollsvc.store import MissionRecord
from tiles.cache import BlockCache
from tiles.colormaps import rgb8
from tiles.encode import encode_geotiff, encode_npy, encode_png_colormap, encode_png_rgba
from tiles.web import CogSource, TileData, overview_grid, render_tile, tms_for

MISSION_LAYERS = ("cost", "sigma", "confidence")
FORMATS = {"png": "image/png", "npy": "application/x-npy", "tif": "image/tiff"}


@dataclass(frozen=True)
class TileRequest:
    """kind 'scene' or 'mission', the scene or mission id, a layer, z/x/y of a TMS."""

    kind: str
    id: str
    layer: str
    tms: str
    z: int
    x: int
    y: int
    fmt: str
    style: str = ""


class TileService:
    """Renders, encodes and caches tiles; thread-safe. Callers bound how many tiles render
    at once (rendering holds the GIL for part of its time: more renders at once than cores
    only contend for it)."""

    def __init__(self, service: MissionService, cache_bytes: int = 64 << 20) -> None:
        self.service = service
        self.encoded = BlockCache(cache_bytes)
        self._sources: dict[tuple, CogSource] = {}
        self._lock = threading.Lock()

    def _source(self, path: object, bands: list[int] | None, stored: bool = False) -> CogSource:
        key = (str(path), None if bands is None else tuple(bands), stored)
        with self._lock:
            src = self._sources.get(key)
            if src is None:
                cache = self.service.scenes.cache
                src = self._sources[key] = CogSource(path, cache, bands, stored)
            return src

    def lookup(
        self, req: TileRequest, query: bool = True
    ) -> tuple[str, MissionRecord | None] | None:
        """(ETag, the mission record for mission tiles), at most one store query per request;
        with `query=False`, None when the mission's state would need a store query (callers
        on an event loop then ask again from a thread).

        The ETag hashes the tile's address with what its content depends on: the mission's
        feature set and model version, or the scene's creation and feature set."""
        record = None
        if req.kind == "mission":
            record = self.service.mission(req.id) if query else self.service.cached_mission(req.id)
            if record is None:
                return None
            version = f"{record.featureset_id}:{record.version}"
        else:
            manifest = self.service.scenes.open(req.id).manifest
            version = f"{manifest.get('created')}:{manifest.get('default_feature_set')}"
        digest = hashlib.sha256(repr((req, version)).encode()).hexdigest()[:32]
        return f'"{digest}"', record

    def cached_bytes(self, etag: str) -> bytes | None:
        """The encoded tile of an ETag if the tile cache holds it."""
        value = self.encoded.peek(etag)
        return None if value is None else value.tobytes()

    def render(self, req: TileRequest, record: MissionRecord | None = None) -> TileData:
        if req.fmt not in FORMATS:
            raise InvalidParameters(f"unknown tile format {req.fmt!r}; accepted: png, npy, tif")
        if req.kind == "mission":
            return self._mission_tile(req, record or self.service.mission(req.id))
        return self._scene_tile(req)

    def _scene_tile(self, req: TileRequest) -> TileData:
        scene = self.service.scenes.open(req.id)
        grid = scene.grid
        if req.layer in ("image", "bw"):
            layer = scene.layer(req.layer)
            bands = list(range(min(3, len(layer.bands))))
            # PNG imagery from 8-bit COGs stays uint8; other formats are physical float32
            source = self._source(scene.path(req.layer), bands, stored=req.fmt == "png")
        else:
            fs_id = scene.manifest.get("default_feature_set")
            names = scene.layer(feature_layer_name(fs_id)).bands if fs_id else ()
            if req.layer not in names:
                raise InvalidParameters(
                    f"scene {req.id!r} has no layer {req.layer!r}; accepted: image, "
                    + ", ".join(names)
                )
            path = scene.path(feature_layer_name(fs_id))
            source = self._source(path, [names.index(req.layer)])
        return render_tile(source, grid, tms_for(req.tms, grid), req.z, req.x, req.y)

    def _mission_tile(self, req: TileRequest, record: MissionRecord) -> TileData:
        if req.layer not in MISSION_LAYERS:
            raise InvalidParameters(
                f"unknown mission layer {req.layer!r}; accepted: {', '.join(MISSION_LAYERS)}"
            )
        scene = self.service.scenes.open(record.scene)
        grid = scene.grid
        model = self.service.model(record)
        threshold = self.service.hyper(record).confidence_sigma
        features = self._source(scene.path(feature_layer_name(record.featureset_id)), None)
        fmap = self.service.feature_map(record)
        band = MISSION_LAYERS.index(req.layer)

        def source(level: int | None, window: Window) -> np.ma.MaskedArray:
            d_row, d_col = shift_cells(
                record.offset_x, record.offset_y, overview_grid(grid, level).resolution
            )
            shifted = Window(
                window.col_off + d_col, window.row_off + d_row, window.width, window.height
            )
            # the mean alone needs no σ_p
            mu, sigma, valid = predict_stack(
                model, features.reader(level), shifted, fmap, return_std=band > 0
            )
            if band == 0:
                out = from_log_cost(mu)
            elif band == 1:
                out = sigma
            else:
                out = sigma < threshold
            out = out[None].astype(np.float32, copy=False)
            return np.ma.MaskedArray(out, mask=np.broadcast_to(~valid, out.shape))

        return render_tile(source, grid, tms_for(req.tms, grid), req.z, req.x, req.y)

    def encode(self, req: TileRequest, tile: TileData) -> bytes:
        if req.fmt == "npy":
            return encode_npy(tile.data, tile.mask)
        if req.fmt == "tif":
            names = [req.layer]
            if req.kind == "scene" and req.layer in ("image", "bw"):
                names = list(self.service.scenes.open(req.id).layer(req.layer).bands)
            return encode_geotiff(
                tile.data, tile.mask, tile.crs, tile.transform, names[: tile.data.shape[0]]
            )
        if req.kind == "scene" and req.layer in ("image", "bw"):
            rgb = tile.data if tile.data.dtype == np.uint8 else rgb8(tile.data)
            return encode_png_rgba(rgb, tile.mask)
        if req.kind == "scene":
            return encode_png_colormap(tile.data[0], tile.mask, req.style or "feature")
        values = to_log_cost(tile.data[0]) if req.layer == "cost" else tile.data[0]
        return encode_png_colormap(values, tile.mask, req.style or req.layer)

    def tile_bytes(self, req: TileRequest, etag: str, record: MissionRecord | None) -> bytes:
        """The encoded tile of `lookup`'s ETag, from the encoded-tile cache when it is there."""

        def make() -> np.ndarray:
            return np.frombuffer(self.encode(req, self.render(req, record)), np.uint8)

        return self.encoded.get(etag, make).tobytes()
