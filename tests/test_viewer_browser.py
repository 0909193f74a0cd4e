"""The map viewer in a real browser: headless Chromium (Debian's) driven by Playwright loads
/map for a mission that has learned, draws imagery and the cost overlay from served tiles."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.api_helpers import make_app, push_batches
from tests.live_server import LiveServer

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
VIEWPORT = {"width": 1000, "height": 700}
TIMEOUT_MS = 20_000
# every tile image in the map has finished loading, successfully or not
TILES_SETTLED = """() => {
  const tiles = Array.from(document.querySelectorAll('#map img.leaflet-tile'));
  return tiles.length > 0 && tiles.every((t) => t.complete);
}"""


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (.venv/bin/pip install playwright)")
    executable = CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium")
    if executable is None:
        pytest.skip(f"no Chromium at {CHROMIUM} or on PATH (apt-get install chromium)")
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(
            executable_path=executable, args=CHROMIUM_ARGS, headless=True
        )
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def served_mission(tmp_path_factory: pytest.TempPathFactory):
    """A live server whose newest mission has learned four batches: (server, mission id)."""
    app = make_app(tmp_path_factory.mktemp("viewer"))
    client = TestClient(app)
    r = client.post("/missions", json={"scene": "dubai-sample"})
    assert r.status_code == 201, r.text
    mission = r.json()["id"]
    push_batches(client, mission, range(4), start=(200, 200), step=(150, 170))
    with LiveServer(app) as server:
        yield server, mission


def decode(png: bytes) -> np.ndarray:
    """(rows, cols, 3) uint8 BGR of a PNG screenshot."""
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def test_map_shows_imagery_and_the_cost_overlay_from_served_tiles(
    browser, served_mission, tmp_path: Path
) -> None:
    server, mission = served_mission
    page = browser.new_page(viewport=VIEWPORT)
    tiles: list[tuple[str, int, str]] = []
    errors: list[str] = []
    page.on(
        "response",
        lambda r: (
            tiles.append((r.url, r.status, r.headers.get("content-type", "")))
            if "/tiles/" in r.url
            else None
        ),
    )
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.on(
        "console",
        lambda m: (
            errors.append(f"{m.location['url']}: {m.text}")
            if m.type == "error" and not m.location["url"].endswith("/favicon.ico")
            else None
        ),
    )

    page.goto(f"{server.url}/map?mission={mission}", timeout=TIMEOUT_MS)
    # the viewer has read the mission's model version and put it into the cost tile URLs
    page.wait_for_function(
        "() => document.getElementById('status').textContent.includes('model version 4')",
        timeout=TIMEOUT_MS,
    )
    page.wait_for_function(TILES_SETTLED, timeout=TIMEOUT_MS)
    page.wait_for_load_state("networkidle", timeout=TIMEOUT_MS)
    map_area = page.locator("#map")
    with_cost = map_area.screenshot(path=str(tmp_path / "map-cost.png"))

    cost_box = page.locator(".leaflet-control-layers label", has_text="cost").locator("input")
    assert cost_box.is_checked()
    cost_box.uncheck()
    page.wait_for_function(
        "() => !document.querySelector('#map img[src*=\"layer=cost\"]')", timeout=TIMEOUT_MS
    )
    page.wait_for_function(TILES_SETTLED, timeout=TIMEOUT_MS)
    without_cost = map_area.screenshot(path=str(tmp_path / "map-imagery.png"))
    box = map_area.bounding_box()
    page.goto("about:blank")
    blank = page.screenshot(clip=box)
    page.close()

    assert not errors, errors
    imagery = [t for t in tiles if "/scenes/" in t[0]]
    cost = [t for t in tiles if "/missions/" in t[0] and "layer=cost" in t[0]]
    assert imagery and cost, tiles
    assert {status for _, status, _ in tiles} == {200}, [t for t in tiles if t[1] != 200]
    assert {kind for _, _, kind in tiles} == {"image/png"}
    assert any("&v=4" in url for url, _, _ in cost)  # tiles of the current model version

    shown, plain, empty = decode(with_cost), decode(without_cost), decode(blank)
    assert plain.std() > 20  # imagery has texture; a blank or grey page does not
    assert np.abs(plain.astype(int) - empty.astype(int)).mean() > 20
    # the overlay changes a good part of the picture, and tints it (cost colours are
    # saturated: green roads, yellow to red obstacles, over grey-brown desert imagery)
    changed = np.abs(shown.astype(int) - plain.astype(int)).max(axis=-1) > 20
    assert changed.mean() > 0.2
    saturation = [cv2.cvtColor(img, cv2.COLOR_BGR2HSV)[..., 1].mean() for img in (shown, plain)]
    assert saturation[0] > saturation[1] + 10
