"""The HTTP surface of tiles: served tiles read back by GDAL and OWSLib at the right place,
TileJSON, ETags and caching, error statuses, tile formats, legends, and the OpenAPI contract
fuzzed by schemathesis."""

from __future__ import annotations

import io
import shutil
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import rasterio
import schemathesis
from affine import Affine
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pyproj import Transformer
from rasterio.io import MemoryFile
from rasterio.windows import Window
from schemathesis.core.failures import FailureGroup

from mollsvc.service.scenes import warm_feature_blocks
from tests.api_helpers import make_app, push_batches
from tests.live_server import LiveServer
from tiles.store import SceneStore
from tiles.web import WEB_MERCATOR, tile_limits, zoom_range

SCENE = "dubai-sample"
TMS = "WebMercatorQuad"
# half the side of the WebMercatorQuad square (m, EPSG:3857)
MERCATOR_HALF = 20037508.342789244
# tile pixels whose validity or value may differ from the source: pixel centres falling on
# a source-pixel edge, where nearest resampling may pick either neighbour
EDGE_FRACTION = 0.005


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory):
    return make_app(tmp_path_factory.mktemp("tiles-api"))


@pytest.fixture(scope="module")
def client(app) -> TestClient:
    return TestClient(app)


@pytest.fixture(scope="module")
def server(app):
    with LiveServer(app) as live:
        yield live


@pytest.fixture(scope="module")
def grid(app):
    return app.state.service.scenes.open(SCENE).grid


@pytest.fixture(scope="module")
def mission(client: TestClient) -> str:
    """A mission on the sample scene that has learned six batches."""
    r = client.post(
        "/missions",
        json={
            "scene": SCENE,
            "hyperparameters": {"alpha": 0.3, "sigma_l": 0.6, "sigma_g": 0.4, "max_range_m": 11},
        },
    )
    assert r.status_code == 201, r.text
    push_batches(client, r.json()["id"], range(6))
    return r.json()["id"]


@pytest.fixture(scope="module")
def subset_mission(client: TestClient, mission: str) -> str:
    """A mission that uses three of its feature set's features, after six batches."""
    names = list(client.get(f"/missions/{mission}").json()["weights"])
    hyper = {"alpha": 0.3, "max_range_m": 11, "features": [names[1], names[4], names[6]]}
    r = client.post("/missions", json={"scene": SCENE, "hyperparameters": hyper})
    assert r.status_code == 201, r.text
    push_batches(client, r.json()["id"], range(6))
    return r.json()["id"]


@pytest.fixture(scope="module")
def experts_mission(client: TestClient) -> str:
    """A mission with the per-cluster experts learner, after six batches."""
    hyper = {"alpha": 0.3, "max_range_m": 11, "learner": "experts"}
    r = client.post("/missions", json={"scene": SCENE, "hyperparameters": hyper})
    assert r.status_code == 201, r.text
    push_batches(client, r.json()["id"], range(6))
    return r.json()["id"]


def maxzoom_limits(grid) -> tuple[int, tuple[int, int, int, int]]:
    """The native zoom of the scene and its tile limits (min_col, min_row, max_col, max_row)."""
    z = zoom_range(WEB_MERCATOR, grid)[1]
    return z, tile_limits(WEB_MERCATOR, grid, z)


def gdal_tms_xml(url_template: str, zoom: int) -> str:
    """A GDAL WMS/TMS minidriver description of a WebMercatorQuad PNG tile service."""
    return f"""<GDAL_WMS>
  <Service name="TMS"><ServerUrl>{url_template}</ServerUrl></Service>
  <DataWindow>
    <UpperLeftX>{-MERCATOR_HALF}</UpperLeftX><UpperLeftY>{MERCATOR_HALF}</UpperLeftY>
    <LowerRightX>{MERCATOR_HALF}</LowerRightX><LowerRightY>{-MERCATOR_HALF}</LowerRightY>
    <TileLevel>{zoom}</TileLevel><TileCountX>1</TileCountX><TileCountY>1</TileCountY>
    <YOrigin>top</YOrigin>
  </DataWindow>
  <Projection>EPSG:3857</Projection>
  <BlockSizeX>256</BlockSizeX><BlockSizeY>256</BlockSizeY><BandsCount>4</BandsCount>
  <MaxConnections>4</MaxConnections>
</GDAL_WMS>"""


def scene_cells(grid, transform, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the scene cells under the pixel centres of an EPSG:3857 raster with
    `transform` and `shape` (rows, cols); may fall outside the scene."""
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]]
    x = transform.c + (cols + 0.5) * transform.a
    y = transform.f + (rows + 0.5) * transform.e
    to_scene = Transformer.from_crs("EPSG:3857", grid.crs.to_wkt(), always_xy=True)
    sx, sy = to_scene.transform(x.ravel(), y.ravel())
    col = np.floor((sx - grid.transform.c) / grid.resolution).astype(int).reshape(shape)
    row = np.floor((grid.transform.f - sy) / grid.resolution).astype(int).reshape(shape)
    return row, col


def test_served_imagery_tiles_read_back_through_gdal_at_the_same_coordinates(
    server, app, grid, tmp_path: Path
) -> None:
    z, (c0, r0, c1, r1) = maxzoom_limits(grid)
    template = f"{server.url}/scenes/{SCENE}/tiles/{TMS}/${{z}}/${{x}}/${{y}}.png"
    xml = tmp_path / "tms.xml"
    xml.write_text(gdal_tms_xml(template, z))
    with rasterio.open(xml) as ds:
        assert ds.crs.to_epsg() == 3857 and ds.count == 4
        window = Window(c0 * 256, r0 * 256, (c1 - c0 + 1) * 256, (r1 - r0 + 1) * 256)
        served = ds.read(window=window)
        transform = ds.window_transform(window)
    with rasterio.open(app.state.service.scenes.open(SCENE).path("image")) as src:
        source, source_valid = src.read(), src.read_masks(1) > 0

    row, col = scene_cells(grid, transform, served.shape[1:])
    inside = (row >= 0) & (row < grid.height) & (col >= 0) & (col < grid.width)
    expected_valid = inside.copy()
    expected_valid[inside] = source_valid[row[inside], col[inside]]
    served_valid = served[3] == 255
    assert set(np.unique(served[3])) <= {0, 255}
    assert 0.3 < served_valid.mean() < 0.95  # the scene, and tile corners beyond it
    assert (served_valid != expected_valid).mean() <= EDGE_FRACTION
    both = served_valid & expected_valid
    expected = source[:, row[both], col[both]]
    differs = (served[:3, both] != expected).any(axis=0)
    assert differs.mean() <= EDGE_FRACTION
    assert (served[:3, ~served_valid] == 0).all()


def fetch_npy_mosaic(client: TestClient, mission: str, z: int, limits, layer: str) -> np.ndarray:
    """The (rows, cols) mosaic of a mission layer's float16 NPY tiles over tile `limits`
    (min_col, min_row, max_col, max_row), inclusive."""
    c0, r0, c1, r1 = limits
    mosaic = np.empty(((r1 - r0 + 1) * 256, (c1 - c0 + 1) * 256), np.float32)
    for ty in range(r0, r1 + 1):
        for tx in range(c0, c1 + 1):
            r = client.get(f"/missions/{mission}/tiles/{TMS}/{z}/{tx}/{ty}.npy?layer={layer}")
            assert r.status_code == 200, r.text
            tile = np.load(io.BytesIO(r.content))
            assert tile.dtype == np.float16 and tile.shape == (1, 256, 256)
            row, col = (ty - r0) * 256, (tx - c0) * 256
            mosaic[row : row + 256, col : col + 256] = tile[0]
    return mosaic


@pytest.mark.parametrize("layer", ["cost", "sigma"])
@pytest.mark.parametrize("features", ["all", "subset", "experts"])
def test_npy_mission_tiles_equal_the_service_prediction_at_the_same_coordinates(
    request, client, app, grid, layer, features
) -> None:
    fixture = {"all": "mission", "subset": "subset_mission", "experts": "experts_mission"}
    mission = request.getfixturevalue(fixture[features])
    # a block of tiles over the scene's upper-left corner: its edges and its interior
    z, (c0, r0, _, _) = maxzoom_limits(grid)
    mosaic = fetch_npy_mosaic(client, mission, z, (c0, r0, c0 + 3, r0 + 2), layer)
    corner = WEB_MERCATOR.xy_bounds(c0, r0, z)
    res = (corner.right - corner.left) / 256
    transform = Affine(res, 0, corner.left, 0, -res, corner.top)
    row, col = scene_cells(grid, transform, mosaic.shape)
    inside = (row >= 0) & (row < grid.height) & (col >= 0) & (col < grid.width)
    window = Window(0, 0, col[inside].max() + 1, row[inside].max() + 1)
    prediction = app.state.service.predict(mission, window)
    truth = prediction.cost if layer == "cost" else prediction.sigma
    expected = np.full(mosaic.shape, np.nan, np.float32)
    expected[inside] = truth[row[inside], col[inside]]
    served_valid, expected_valid = np.isfinite(mosaic), np.isfinite(expected)
    assert 0.3 < served_valid.mean() < 0.95
    assert (served_valid != expected_valid).mean() <= EDGE_FRACTION
    both = served_valid & expected_valid
    # float16 keeps 11 significant bits: relative rounding ≤ 2^-11
    close = np.isclose(mosaic[both], expected[both], rtol=2e-3, atol=1e-3)
    assert (~close).mean() <= EDGE_FRACTION


def test_owslib_reads_the_wmts_capabilities_and_fetches_a_tile(server, grid, mission) -> None:
    from owslib.wmts import WebMapTileService

    wmts = WebMapTileService(f"{server.url}/missions/{mission}/WMTSCapabilities.xml")
    assert set(wmts.contents) == {"cost", "sigma", "confidence", "imagery"}
    minzoom, maxzoom = zoom_range(WEB_MERCATOR, grid)
    matrices = wmts.tilematrixsets[TMS].tilematrix
    assert sorted(matrices, key=int) == [str(z) for z in range(minzoom, maxzoom + 1)]
    z, (c0, r0, c1, r1) = maxzoom_limits(grid)
    limits = wmts.contents["cost"].tilematrixsetlinks[TMS].tilematrixlimits[str(z)]
    listed = (limits.mintilecol, limits.mintilerow, limits.maxtilecol, limits.maxtilerow)
    assert listed == (c0, r0, c1, r1)
    col, row = (c0 + c1) // 2, (r0 + r1) // 2
    tile = wmts.gettile(layer="cost", tilematrixset=TMS, tilematrix=str(z), row=row, column=col)
    body = tile.read()
    direct = httpx.get(
        f"{server.url}/missions/{mission}/tiles/{TMS}/{z}/{col}/{row}.png?layer=cost"
    )
    assert body == direct.content
    rgba = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_UNCHANGED)
    assert rgba.shape == (256, 256, 4) and (rgba[..., 3] > 0).any()


def test_tilejson_describes_the_scene_in_lon_lat_and_its_template_fetches(
    server, grid, mission
) -> None:
    tj = httpx.get(f"{server.url}/missions/{mission}/tilejson.json").json()
    assert {"tilejson", "tiles", "minzoom", "maxzoom", "bounds"} <= set(tj)
    assert tj["tilejson"].startswith("3.") and tj["tileSize"] == 256
    assert (tj["minzoom"], tj["maxzoom"]) == zoom_range(WEB_MERCATOR, grid)
    west, south, east, north = tj["bounds"]
    assert 54 < west < east < 56 and 24 < south < north < 26  # Dubai, lon/lat order
    z, (c0, r0, _, _) = maxzoom_limits(grid)
    url = tj["tiles"][0].replace("{z}", str(z)).replace("{x}", str(c0)).replace("{y}", str(r0))
    r = httpx.get(url)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"


def tile_url(kind: str, ident: str, z: int, x: int, y: int, fmt: str = "png", **query) -> str:
    q = "&".join(f"{k}={v}" for k, v in query.items())
    return f"/{kind}/{ident}/tiles/{TMS}/{z}/{x}/{y}.{fmt}" + (f"?{q}" if q else "")


def inner_tile(grid) -> tuple[int, int, int]:
    z, (c0, r0, c1, r1) = maxzoom_limits(grid)
    return z, (c0 + c1) // 2, (r0 + r1) // 2


def test_etag_is_strong_stable_and_answers_304_without_a_body(client, grid, mission) -> None:
    z, x, y = inner_tile(grid)
    for url in (tile_url("scenes", SCENE, z, x, y), tile_url("missions", mission, z, x, y)):
        first, second = client.get(url), client.get(url)
        etag = first.headers["ETag"]
        assert etag.startswith('"') and etag.endswith('"')  # strong: no W/ prefix
        assert second.headers["ETag"] == etag and second.content == first.content
        cached = client.get(url, headers={"If-None-Match": etag})
        assert cached.status_code == 304
        assert cached.headers["ETag"] == etag and cached.content == b""
        assert client.get(url, headers={"If-None-Match": '"other"'}).status_code == 200


def test_a_new_model_version_changes_mission_etags_but_not_imagery_etags(client, grid) -> None:
    r = client.post("/missions", json={"scene": SCENE})
    assert r.status_code == 201, r.text
    mission = r.json()["id"]
    z, x, y = inner_tile(grid)
    imagery, cost = tile_url("scenes", SCENE, z, x, y), tile_url("missions", mission, z, x, y)
    before = client.get(imagery).headers["ETag"], client.get(cost).headers["ETag"]
    push_batches(client, mission, range(1), seed=11)
    after = client.get(imagery).headers["ETag"], client.get(cost).headers["ETag"]
    assert after[0] == before[0]
    assert after[1] != before[1]
    assert client.get(cost, headers={"If-None-Match": before[1]}).status_code == 200


@pytest.mark.parametrize("kind", ["scenes", "missions"])
def test_a_tile_inside_the_tms_but_away_from_the_scene_is_transparent(
    client, grid, mission, kind
) -> None:
    z, (c0, r0, _, _) = maxzoom_limits(grid)
    r = client.get(tile_url(kind, SCENE if kind == "scenes" else mission, z, c0 - 5, r0 - 5))
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    rgba = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert rgba.shape == (256, 256, 4)
    assert (rgba[..., 3] == 0).all()


@pytest.mark.parametrize(
    ("z", "x", "y"), [(30, 0, 0), (3, 8, 0), (3, 0, 8), (3, -1, 0), (-1, 0, 0)]
)
@pytest.mark.parametrize("kind", ["scenes", "missions"])
def test_tiles_outside_the_tms_are_404_and_not_cached(client, mission, kind, z, x, y) -> None:
    r = client.get(tile_url(kind, SCENE if kind == "scenes" else mission, z, x, y))
    assert r.status_code == 404, r.text
    assert r.headers["cache-control"] == "no-store"
    assert "outside" in r.json()["detail"]


def test_unknown_tile_matrix_set_is_404_naming_the_accepted_ones(client) -> None:
    r = client.get(f"/scenes/{SCENE}/tiles/NoSuchTMS/15/0/0.png")
    assert r.status_code == 404
    assert "WebMercatorQuad" in r.json()["detail"] and "SceneGrid" in r.json()["detail"]


def test_unknown_layers_are_4xx_naming_the_accepted_layers(client, grid, mission) -> None:
    z, x, y = inner_tile(grid)
    scene = client.get(tile_url("scenes", SCENE, z, x, y, layer="nope"))
    assert 400 <= scene.status_code < 500
    assert "image" in scene.json()["detail"] and "hue_sin" in scene.json()["detail"]
    tiles = client.get(tile_url("missions", mission, z, x, y, layer="nope"))
    assert 400 <= tiles.status_code < 500
    assert all(name in tiles.json()["detail"] for name in ("cost", "sigma", "confidence"))


def test_unknown_tile_format_is_4xx_naming_the_accepted_formats(client, grid) -> None:
    z, x, y = inner_tile(grid)
    r = client.get(tile_url("scenes", SCENE, z, x, y, fmt="gif"))
    assert 400 <= r.status_code < 500
    assert "png" in r.json()["detail"] and "npy" in r.json()["detail"]


def edge_tile(grid) -> tuple[int, int, int]:
    """A maxzoom tile on the scene's upper-left corner: partly data, partly none."""
    z, (c0, r0, _, _) = maxzoom_limits(grid)
    return z, c0, r0


def test_npy_tiles_are_float16_with_nan_exactly_where_the_png_is_transparent(
    client, grid, mission
) -> None:
    z, x, y = edge_tile(grid)
    npy = np.load(io.BytesIO(client.get(tile_url("missions", mission, z, x, y, "npy")).content))
    png = client.get(tile_url("missions", mission, z, x, y, "png")).content
    rgba = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert npy.dtype == np.float16 and npy.shape == (1, 256, 256)
    masked = np.isnan(npy[0])
    assert masked.any() and not masked.all()
    np.testing.assert_array_equal(masked, rgba[..., 3] == 0)
    assert (npy[0][~masked] >= np.float16(16)).all()  # costs are ≥ 16 (distance ratio)


def test_tif_tiles_carry_the_tile_georeference_and_equal_the_npy_tiles(
    client, grid, mission
) -> None:
    z, x, y = edge_tile(grid)
    npy = np.load(io.BytesIO(client.get(tile_url("missions", mission, z, x, y, "npy")).content))
    r = client.get(tile_url("missions", mission, z, x, y, "tif", layer="cost"))
    assert r.status_code == 200 and r.headers["content-type"] == "image/tiff"
    bounds = WEB_MERCATOR.xy_bounds(x, y, z)
    with MemoryFile(r.content) as mem, mem.open() as ds:
        assert ds.crs.to_epsg() == 3857
        assert (ds.width, ds.height, ds.count) == (256, 256, 1)
        np.testing.assert_allclose(tuple(ds.bounds), tuple(bounds), rtol=0, atol=1e-6)
        assert ds.descriptions == ("cost",)
        values = ds.read(1)
    np.testing.assert_array_equal(np.isnan(values), np.isnan(npy[0]))
    np.testing.assert_allclose(npy[0].astype(np.float32), values, rtol=2e-3)


def test_tif_tiles_of_scene_imagery_carry_its_three_colour_bands(client, grid) -> None:
    z, x, y = edge_tile(grid)
    r = client.get(tile_url("scenes", SCENE, z, x, y, "tif"))
    assert r.status_code == 200, r.text
    png = client.get(tile_url("scenes", SCENE, z, x, y, "png")).content
    rgba = cv2.cvtColor(
        cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGBA
    )
    with MemoryFile(r.content) as mem, mem.open() as ds:
        assert ds.crs.to_epsg() == 3857 and ds.count == 3
        values = ds.read()
    valid = rgba[..., 3] == 255
    np.testing.assert_array_equal(np.isnan(values[0]), ~valid)
    np.testing.assert_array_equal(values[:, valid], np.moveaxis(rgba[..., :3], -1, 0)[:, valid])


@pytest.mark.parametrize("name", ["cost", "sigma", "confidence", "feature"])
def test_legends_are_png_colour_bars(client, name) -> None:
    r = client.get(f"/legend/{name}.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (58, 300, 3)
    assert img.std() > 10  # a bar and labels, not a blank image


def test_unknown_legend_is_404(client) -> None:
    r = client.get("/legend/nope.png")
    assert r.status_code == 404 and "cost" in r.json()["detail"]


# --- the OpenAPI contract, fuzzed: no 5xx anywhere, JSON bodies as declared ------------------

# values that name real things, offered beside the generated ones so that fuzzing reaches past
# the 404s and 422s into tile rendering, predictions and learning
KNOWN_VALUES = {
    "scene": [SCENE],
    "tms": [TMS],
    "fmt": ["png", "npy", "tif"],
    "name": ["cost", "sigma", "confidence", "feature"],
    "layer": ["image", "hue_sin", "cost", "sigma", "confidence"],
    "style": ["", "", "", "cost", "feature", "rgb"],
    "crs": ["EPSG:32640", "EPSG:4326"],
}

# .npy sample batches are bytes on the wire, like any binary body
schemathesis.serializer.alias("application/x-npy", "application/octet-stream")


def offered(values: dict | None, known: dict[str, list]) -> st.SearchStrategy:
    """Each value of `values` as generated (a quarter of the time) or one of the known values
    for its key."""
    if not isinstance(values, dict):
        return st.just(values)

    def one(key: str, value: object) -> st.SearchStrategy:
        if key not in known:
            return st.just(value)
        choices = st.sampled_from(known[key])
        return st.integers(0, 3).flatmap(lambda i: choices if i else st.just(value))

    return st.fixed_dictionaries({k: one(k, v) for k, v in values.items()})


@pytest.fixture(scope="module")
def api_schema(server, grid, mission):
    """The app's OpenAPI document; path, query and body values mostly mapped onto the real
    scene, mission, tile matrix set, layers, tiles of the scene and points in it."""
    document = httpx.get(f"{server.url}/openapi.json").json()
    schema = schemathesis.openapi.from_dict(document)
    known = {**KNOWN_VALUES, "mission": [mission]}
    minzoom, maxzoom = zoom_range(WEB_MERCATOR, grid)
    left, bottom, right, top = grid.bounds

    def scene_tile(z: int) -> st.SearchStrategy:
        c0, r0, c1, r1 = tile_limits(WEB_MERCATOR, grid, z)
        xs, ys = st.integers(c0 - 1, c1 + 1), st.integers(r0 - 1, r1 + 1)
        return st.fixed_dictionaries({"z": st.just(z), "x": xs, "y": ys})

    @schema.hook
    def flatmap_path_parameters(context, path_parameters: dict | None) -> st.SearchStrategy:
        named = offered(path_parameters, known)
        if not path_parameters or not {"z", "x", "y"} <= set(path_parameters):
            return named
        tiles = st.one_of(st.just({}), st.integers(minzoom, maxzoom).flatmap(scene_tile))
        return st.tuples(named, tiles).map(lambda parts: {**parts[0], **parts[1]})

    @schema.hook
    def flatmap_query(context, query: dict | None) -> st.SearchStrategy:
        named = offered(query, known)
        if not query or not {"x", "y"} <= set(query):
            return named
        inside = st.fixed_dictionaries(
            {"x": st.floats(left, right), "y": st.floats(bottom, top), "crs": st.none()}
        )
        return st.tuples(named, st.one_of(st.just({}), inside)).map(
            lambda parts: {k: v for k, v in {**parts[0], **parts[1]}.items() if v is not None}
        )

    @schema.hook
    def flatmap_body(context, body: object) -> st.SearchStrategy:
        return offered(body, known)

    return schema.exclude(path="/missions/{mission}/costmap.tif")


CONTRACT_CHECKS = [
    schemathesis.checks.not_a_server_error,
    schemathesis.checks.response_schema_conformance,
]


def test_no_endpoint_answers_5xx_and_json_bodies_match_the_schema(api_schema, server) -> None:
    # one Hypothesis run per operation (schemathesis' own pytest loader for fixtures does not
    # run under pytest 9); each failure is shrunk and reported with the request to reproduce it
    failures = []
    for result in api_schema.get_all_operations():
        operation = result.ok()

        @given(case=operation.as_strategy())
        @settings(
            max_examples=25,
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def fuzz(case: schemathesis.Case) -> None:
            case.call_and_validate(base_url=server.url, checks=CONTRACT_CHECKS)

        try:
            fuzz()
        except (Exception, FailureGroup) as exc:
            failures.append(f"{operation.label}: {exc}")
    assert not failures, "\n\n".join(failures)


def json_refs(node: object):
    """Every `$ref` string in a JSON document."""
    if isinstance(node, dict):
        if isinstance(node.get("$ref"), str):
            yield node["$ref"]
        for value in node.values():
            yield from json_refs(value)
    elif isinstance(node, list):
        for value in node:
            yield from json_refs(value)


def test_every_reference_in_the_openapi_document_resolves(client) -> None:
    document = client.get("/openapi.json").json()
    dangling = []
    for ref in set(json_refs(document)):
        node = document
        for part in ref.removeprefix("#/").split("/"):
            part = part.replace("~1", "/").replace("~0", "~")
            node = node.get(part) if isinstance(node, dict) else None
        if node is None:
            dangling.append(ref)
    assert not dangling


def test_422_bodies_match_the_declared_error_schema(client) -> None:
    document = client.get("/openapi.json").json()
    declared = document["paths"]["/scenes/{scene}"]["get"]["responses"]["422"]
    ref = declared["content"]["application/json"]["schema"]["$ref"]
    detail = document["components"]["schemas"][ref.rpartition("/")[2]]["properties"]["detail"]
    r = client.get("/scenes/%C3%97")
    assert r.status_code == 422
    json_types = {"array": list, "string": str, "object": dict}
    assert isinstance(r.json()["detail"], json_types[detail["type"]])


def test_binary_endpoints_declare_their_media_types(client) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    declared = {
        path: set(paths[path]["get"]["responses"]["200"].get("content", {}))
        for path in (
            "/scenes/{scene}/tiles/{tms}/{z}/{x}/{y}.{fmt}",
            "/missions/{mission}/tiles/{tms}/{z}/{x}/{y}.{fmt}",
            "/legend/{name}.png",
            "/missions/{mission}/WMTSCapabilities.xml",
        )
    }
    assert all("application/json" not in types for types in declared.values()), declared


@pytest.mark.parametrize("warm_mb", [128, 0])
def test_start_up_reads_the_feature_blocks_within_the_warm_budget(app, mission, warm_mb):
    fresh = make_app(app.state.settings.data_dir, warm_mb=warm_mb)
    cache = fresh.state.service.scenes.cache
    assert cache.stats().entries == 0
    with TestClient(fresh) as client:
        scene = fresh.state.service.scenes.open(SCENE)
        reader = scene.reader(f"features-{scene.manifest['default_feature_set']}")
        blocks = -(-reader.height // reader.block_rows) * -(-reader.width // reader.block_cols)
        before = cache.stats()
        assert before.entries == (blocks if warm_mb else 0)
        left, bottom, right, top = scene.grid.bounds
        at = {"x": (left + right) / 2, "y": (bottom + top) / 2, "radius": 75}
        r = client.get(f"/missions/{mission}/prior", params=at)
        assert r.status_code == 200, r.text
        # a patch on warm blocks decodes nothing
        assert (cache.stats().misses == before.misses) == bool(warm_mb)


def test_a_scene_whose_features_cannot_be_read_stays_cold_and_start_up_goes_on(app, tmp_path):
    source = Path(app.state.settings.data_dir) / "scenes" / SCENE
    shutil.copytree(source, tmp_path / "scenes" / SCENE)
    store = SceneStore(tmp_path)
    scene = store.open(SCENE)
    features = scene.path(f"features-{scene.manifest['default_feature_set']}")
    assert warm_feature_blocks(store, 1 << 30) == [SCENE]
    features.write_bytes(features.read_bytes()[:5000])  # truncated: header only
    fresh = SceneStore(tmp_path)
    assert warm_feature_blocks(fresh, 1 << 30) == []
    assert fresh.cache.stats().entries == 0
