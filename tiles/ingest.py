"""Scene ingest: align any number of input rasters to one scene grid and store them as COGs.

Inputs may be in any CRS and resolution. Inputs without a georeference (plain JPEG/PNG/TIFF
pixel grids) are placed with an explicitly assigned grid (CRS, pixel size, upper-left
origin), and the scene records its georeference as "assigned, not surveyed".
Every input is warped block by block, so memory depends on the block size, not the scene.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import rasterio
import rasterio.shutil
import rasterio.warp
from affine import Affine
from pyproj import CRS as ProjCRS
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info
from rasterio.crs import CRS
from rasterio.enums import ColorInterp, Resampling
from rasterio.errors import NotGeoreferencedWarning, RasterioIOError
from rasterio.transform import array_bounds
from rasterio.vrt import WarpedVRT
from rasterio.warp import transform_bounds

from tiles.cog import COG_BLOCK, CogWriter
from tiles.errors import InvalidInput
from tiles.grid import GridSpec, require_metric_crs
from tiles.store import (
    GEOREF_ASSIGNED,
    GEOREF_SURVEYED,
    MANIFEST,
    Layer,
    Scene,
    SceneStore,
    write_json_atomic,
)

IMAGE_KINDS = ("image", "bw")
ELEVATION_KINDS = ("dem", "dsm", "dtm")
KINDS = IMAGE_KINDS + ELEVATION_KINDS
NIR_BAND = "nir"
"""Name of colour imagery's 4th band (near-infrared, e.g. NAIP's)."""
COLOUR_BANDS = ("red", "green", "blue", NIR_BAND)

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class InputRaster:
    """One file to ingest: `kind` is image (colour), bw, dem, dsm or dtm."""

    kind: str
    path: Path


@dataclass(frozen=True)
class AssignedGeoref:
    """A grid given by the user for inputs that have no georeference of their own.

    `origin` is the world (x, y) in metres of the upper-left corner of the upper-left pixel.
    """

    crs: CRS
    pixel_size: float
    origin: tuple[float, float]

    @property
    def transform(self) -> Affine:
        return Affine(self.pixel_size, 0.0, self.origin[0], 0.0, -self.pixel_size, self.origin[1])


@dataclass(frozen=True)
class _Source:
    """An opened input with the CRS and transform to warp it from (its own, or assigned)."""

    spec: InputRaster
    crs: CRS
    transform: Affine
    width: int
    height: int
    count: int
    dtype: str
    nodata: float | None
    assigned: bool


def _no_progress(fraction: float, message: str) -> None:
    pass


def _inspect(spec: InputRaster, assigned: AssignedGeoref | None) -> _Source:
    if spec.kind not in KINDS:
        raise InvalidInput(f"unknown input kind {spec.kind!r}; accepted: {', '.join(KINDS)}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            ds = rasterio.open(spec.path)
    except (RasterioIOError, OSError) as exc:
        raise InvalidInput(f"cannot read {spec.path}: {str(exc).splitlines()[0]}") from None
    with ds:
        if ds.width == 0 or ds.height == 0 or ds.count == 0:
            raise InvalidInput(f"{spec.path} has zero size")
        georeferenced = ds.crs is not None and ds.transform != Affine.identity()
        if georeferenced:
            crs, transform = ds.crs, ds.transform
        elif assigned is not None:
            crs, transform = assigned.crs, assigned.transform
        else:
            raise InvalidInput(
                f"{spec.path} has no georeference: give --crs, --pixel-size and --origin x,y "
                "to assign one"
            )
        return _Source(
            spec,
            crs,
            transform,
            ds.width,
            ds.height,
            ds.count,
            ds.dtypes[0],
            ds.nodata,
            not georeferenced,
        )


def _utm_for(crs: CRS, bounds: tuple[float, float, float, float]) -> CRS:
    lon0, lat0, lon1, lat1 = transform_bounds(crs, "EPSG:4326", *bounds)
    info = query_utm_crs_info(
        datum_name="WGS 84", area_of_interest=AreaOfInterest(lon0, lat0, lon1, lat1)
    )
    return CRS.from_user_input(ProjCRS.from_authority(info[0].auth_name, info[0].code).to_wkt())


def _footprint(src: _Source, crs: CRS) -> tuple[float, float, float, float]:
    bounds = array_bounds(src.height, src.width, src.transform)
    left, bottom, right, top = bounds[0], bounds[1], bounds[2], bounds[3]
    return transform_bounds(src.crs, crs, left, bottom, right, top, densify_pts=21)


def native_pixel_size(src: _Source, crs: CRS) -> float:
    """The source's pixel size in metres of `crs`, measured at its centre (4 significant digits)."""
    col, row = src.width / 2, src.height / 2
    xs, ys = zip(
        *(src.transform @ p for p in ((col, row), (col + 1, row), (col, row + 1))), strict=True
    )
    tx, ty = rasterio.warp.transform(src.crs, crs, list(xs), list(ys))
    step_x = np.hypot(tx[1] - tx[0], ty[1] - ty[0])
    step_y = np.hypot(tx[2] - tx[0], ty[2] - ty[0])
    return float(f"{(step_x + step_y) / 2:.4g}")


def plan_grid(sources: Sequence[_Source], resolution: float | None, crs: CRS | None) -> GridSpec:
    """The scene grid: the primary image's footprint, in `crs` (default: the image's CRS when it
    is metric, else the UTM zone of its centre), at `resolution` m (default: the image's)."""
    primary = sources[0]
    if crs is None:
        native = primary.crs
        try:
            crs = require_metric_crs(native)
        except InvalidInput:
            crs = _utm_for(native, array_bounds(primary.height, primary.width, primary.transform))
    else:
        crs = require_metric_crs(crs)
    left, bottom, right, top = _footprint(primary, crs)
    if resolution is None:
        resolution = native_pixel_size(primary, crs)
    grid = GridSpec.from_bounds(crs, left, bottom, right, top, resolution)
    for other in sources[1:]:
        o_left, o_bottom, o_right, o_top = _footprint(other, crs)
        if o_left >= right or o_right <= left or o_bottom >= top or o_top <= bottom:
            raise InvalidInput(
                f"{other.spec.path} does not overlap {primary.spec.path} "
                f"(bounds {o_left:.1f},{o_bottom:.1f},{o_right:.1f},{o_top:.1f} vs "
                f"{left:.1f},{bottom:.1f},{right:.1f},{top:.1f} in {crs.to_string()})"
            )
    return grid


def _band_names(src: _Source) -> tuple[str, ...]:
    if src.spec.kind == "image":
        if src.count < 3:
            raise InvalidInput(
                f"{src.spec.path} has {src.count} band(s); colour imagery needs ≥3 (R, G, B[, NIR])"
                " — pass single-band imagery as --bw"
            )
        return COLOUR_BANDS[: min(src.count, 4)]
    if src.spec.kind == "bw":
        return ("intensity",)
    return ("elevation",)


def _without_alpha(path: Path, vrt: Path) -> Path:
    """The input itself, or — when it tags a band as alpha (e.g. 4-band NAIP, whose 4th band
    is near-infrared) — a VRT beside `vrt` that reads every band as data: imagery bands are
    R, G, B[, NIR]; validity comes from nodata or the footprint, never from a band."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        with rasterio.open(path) as ds:
            if ColorInterp.alpha not in ds.colorinterp:
                return Path(path)
            rasterio.shutil.copy(ds, vrt, driver="VRT")
    text = vrt.read_text().replace(
        "<ColorInterp>Alpha</ColorInterp>", "<ColorInterp>Undefined</ColorInterp>"
    )
    vrt.write_text(text)
    return vrt


def _warp_layer(
    src: _Source,
    grid: GridSpec,
    out: Path,
    resampling: Resampling,
    progress: Callable[[float], None],
) -> Layer:
    bands = _band_names(src)
    is_image = src.spec.kind in IMAGE_KINDS
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        source = _without_alpha(src.spec.path, out.with_suffix(".src.vrt"))
        ds = rasterio.open(source)
    with ds:
        vrt_args: dict = dict(
            src_crs=src.crs,
            src_transform=src.transform,
            crs=grid.crs,
            transform=grid.transform,
            width=grid.width,
            height=grid.height,
            resampling=resampling,
        )
        if is_image:
            vrt_args |= dict(add_alpha=src.nodata is None, src_nodata=src.nodata, nodata=src.nodata)
            dtype, nodata = src.dtype, src.nodata
        else:
            vrt_args |= dict(src_nodata=src.nodata, nodata=np.nan, dtype="float32")
            dtype, nodata = "float32", np.nan
        indexes = list(range(1, len(bands) + 1))
        with (
            WarpedVRT(ds, **vrt_args) as vrt,
            CogWriter(
                out,
                grid,
                len(bands),
                dtype,
                nodata=nodata,
                descriptions=bands,
                with_mask=is_image and nodata is None,
                average_overviews=is_image,
            ) as writer,
        ):
            blocks = list(grid.blocks(COG_BLOCK))
            for i, (window, _) in enumerate(blocks):
                data = vrt.read(indexes, window=window)
                valid = vrt.dataset_mask(window=window) > 0 if is_image else None
                writer.write(window, data, valid)
                progress((i + 1) / len(blocks))
    if source != Path(src.spec.path):
        source.unlink(missing_ok=True)
    return Layer(src.spec.kind, out.name, src.spec.kind, bands, str(src.spec.path))


def plan_inputs(
    inputs: Sequence[InputRaster],
    resolution: float | None = None,
    crs: CRS | str | None = None,
    assigned: AssignedGeoref | None = None,
) -> tuple[list[_Source], GridSpec]:
    """Check inputs (readable, georeferenced or assigned, overlapping; imagery first) and
    plan the scene grid, reading only headers: the grid of the imagery, or of the first
    elevation input for a scene of elevation only (e.g. gridded LiDAR). Raises
    InvalidInput saying what is wrong."""
    inputs = list(inputs)
    if not inputs:
        raise InvalidInput(
            "nothing to ingest: give imagery (--image or --bw) or elevation (--dem, --dsm, --dtm)"
        )
    kinds = [i.kind for i in inputs]
    for kind in set(kinds):
        if kinds.count(kind) > 1:
            raise InvalidInput(f"more than one {kind} input; give each kind at most once")
    imagery = [i for i in inputs if i.kind in IMAGE_KINDS]
    ordered = imagery + [i for i in inputs if i.kind not in IMAGE_KINDS]
    sources = [_inspect(i, assigned) for i in ordered]
    for src in sources:
        _band_names(src)
    grid = plan_grid(sources, resolution, CRS.from_user_input(crs) if crs else None)
    return sources, grid


def ingest_scene(
    store: SceneStore,
    name: str,
    inputs: Sequence[InputRaster],
    *,
    resolution: float | None = None,
    crs: CRS | str | None = None,
    assigned: AssignedGeoref | None = None,
    resampling: Resampling = Resampling.bilinear,
    finalize: Callable[[Scene, Progress], None] | None = None,
    progress: Progress = _no_progress,
) -> Scene:
    """Align `inputs` to one scene grid and store them as scene `name`.

    The first imagery input (colour or B&W) defines the scene's extent. `finalize`, if given,
    runs on the complete staged scene (e.g. to compute features) before it becomes visible.
    Raises InvalidInput for unusable inputs; nothing is left behind on failure.
    """
    sources, grid = plan_inputs(inputs, resolution, crs, assigned)
    any_assigned = any(s.assigned for s in sources)
    manifest: dict = {
        "name": name,
        "format": 1,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "grid": grid.to_dict(),
        "georeference": {
            "status": GEOREF_ASSIGNED if any_assigned else GEOREF_SURVEYED,
            **(
                {
                    "assigned_crs": assigned.crs.to_string(),
                    "assigned_pixel_size_m": assigned.pixel_size,
                    "assigned_origin": list(assigned.origin),
                }
                if any_assigned and assigned is not None
                else {}
            ),
        },
        "layers": {},
    }
    share = 1.0 / (len(sources) + (1 if finalize else 0))
    with store.staging(name) as folder:
        for k, src in enumerate(sources):
            message = f"aligning {src.spec.kind} {Path(src.spec.path).name}"
            progress(k * share, message)
            layer = _warp_layer(
                src,
                grid,
                folder / f"{src.spec.kind}.tif",
                resampling,
                lambda f, k=k, m=message: progress((k + f) * share, m),
            )
            manifest["layers"][layer.name] = layer.to_dict()
        write_json_atomic(folder / MANIFEST, manifest)
        if finalize is not None:
            base = len(sources) * share
            staged = Scene(folder, store.cache)
            finalize(staged, lambda f, m: progress(base + f * share, m))
            staged.close()
    progress(1.0, "done")
    return store.open(name)
