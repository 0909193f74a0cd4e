"""The `mollsvc` command line: scene ingest/list/info, the sample command, and bad input.

Bad input exits with status 2 and one line on stderr ("mollsvc: error: …", after any progress
bar redraws), and leaves neither a scene nor a staging folder in the data directory.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio

from mollsvc.cli import main
from mollsvc.sample import sample_scene


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def error_line(err: str) -> str:
    """The one line written to stderr, without the progress bar's carriage-return redraws."""
    assert err.endswith("\n") and err.count("\n") == 1, repr(err)
    return err.rstrip("\n").split("\r")[-1]


def scene_entries(data_dir: Path) -> list[str]:
    """Everything in data_dir/scenes, hidden staging folders included."""
    root = data_dir / "scenes"
    return sorted(p.name for p in root.iterdir()) if root.is_dir() else []


@pytest.fixture(scope="module")
def ign(shared_data) -> Path:
    return shared_data / "ign_montpellier"


# Successful commands


@pytest.fixture(scope="module")
def ingested(tmp_path_factory) -> tuple[Path, dict]:
    """(data dir, printed JSON summary) after `scene ingest` of the bundled sample with its grid."""
    data_dir = tmp_path_factory.mktemp("cli-data")
    sample = sample_scene()
    x, y = sample.origin
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(
            [
                "scene",
                "ingest",
                "sample-cli",
                "--image",
                str(sample.image),
                "--crs",
                sample.crs,
                "--pixel-size",
                str(sample.pixel_size_m),
                "--origin",
                f"{x},{y}",
                "--mixture-components",
                "3",
                "--data-dir",
                str(data_dir),
                "--json",
            ]
        )
    assert code == 0
    return data_dir, json.loads(printed.getvalue())


def test_scene_ingest_json_describes_the_assigned_grid_layers_and_features(ingested):
    data_dir, summary = ingested
    sample = sample_scene()
    with rasterio.open(sample.image) as ds:
        height, width = ds.height, ds.width
    assert summary["name"] == "sample-cli"
    assert summary["georeference"]["status"] == "assigned, not surveyed"
    assert summary["crs"] == "EPSG:32640"
    assert summary["resolution_m"] == sample.pixel_size_m
    assert (summary["width"], summary["height"]) == (width, height)
    x, y = sample.origin
    assert summary["bounds"] == pytest.approx([x, y - height * 0.5, x + width * 0.5, y])
    assert summary["area_km2"] == pytest.approx(width * height * 0.25 / 1e6)
    assert summary["layers"]["image"]["bands"] == ["red", "green", "blue"]
    fs_id = summary["default_feature_set"]
    assert list(summary["feature_sets"]) == [fs_id]
    features = summary["feature_sets"][fs_id]
    assert summary["layers"][features["layer"]]["kind"] == "features"
    assert features["names"][-4:] == ["gmm_0", "gmm_1", "gmm_2", "const"]
    assert features["params"]["mixture_components"] == 3
    for low, high in features["ranges"].values():
        assert low < high
    assert (data_dir / "featuresets" / f"{fs_id}.json").is_file()


def test_scene_info_json_repeats_the_ingest_summary(ingested, capsys):
    data_dir, summary = ingested
    code, out, _ = run(capsys, "scene", "info", "sample-cli", "--json", "--data-dir", data_dir)
    assert code == 0
    info = json.loads(out)
    assert info.pop("cache")["max_bytes"] == 512 * 2**20
    summary = dict(summary)
    summary.pop("cache")
    assert info == summary


def test_scene_list_json_names_the_ingested_scene(ingested, capsys):
    data_dir, _ = ingested
    code, out, _ = run(capsys, "scene", "list", "--json", "--data-dir", data_dir)
    assert code == 0 and json.loads(out) == ["sample-cli"]


def test_scene_list_and_info_text_show_grid_and_georeference(ingested, capsys):
    data_dir, _ = ingested
    code, out, _ = run(capsys, "--data-dir", data_dir, "scene", "list")
    assert code == 0
    assert out.splitlines() == ["sample-cli\t1126×1058 px\t0.5 m\tEPSG:32640"]
    code, out, _ = run(capsys, "scene", "info", "sample-cli", "--data-dir", data_dir)
    assert code == 0
    assert "assigned, not surveyed" in out and "1126×1058 px at 0.5 m" in out


def test_data_dir_comes_from_the_environment_when_not_given(ingested, capsys, monkeypatch):
    data_dir, _ = ingested
    monkeypatch.setenv("MOLLSVC_DATA_DIR", str(data_dir))
    code, out, _ = run(capsys, "scene", "list", "--json")
    assert code == 0 and json.loads(out) == ["sample-cli"]


@pytest.fixture(scope="module")
def sampled(tmp_path_factory) -> tuple[Path, str]:
    """(data dir, stdout) after `mollsvc sample` in an empty data dir."""
    data_dir = tmp_path_factory.mktemp("sample-data")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["sample", "--data-dir", str(data_dir)]) == 0
    return data_dir, printed.getvalue()


def test_sample_writes_png_previews_of_the_image_and_every_feature(sampled, capsys):
    data_dir, out = sampled
    sample = sample_scene()
    folder = data_dir / "previews" / sample.name
    pngs = sorted(folder.glob("*.png"))
    assert out.splitlines()[-1] == f"previews    {len(pngs)} PNGs in {folder}"
    code, info, _ = run(capsys, "scene", "info", sample.name, "--json", "--data-dir", data_dir)
    assert code == 0
    info = json.loads(info)
    bands = info["feature_sets"][info["default_feature_set"]]["names"]
    assert {p.stem for p in pngs} == {"image", *bands}
    for png in pngs:
        picture = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        assert picture.shape == (round(1058 * 1024 / 1126), 1024, 4)
        assert (picture[..., 3] == 255).all()  # the sample has no missing pixels
    assert cv2.imread(str(folder / "image.png")).std() > 10  # a real picture, not a blank


def test_sample_prints_the_scene_summary(sampled):
    _, out = sampled
    sample = sample_scene()
    assert out.startswith(f"scene {sample.name}\n")
    assert "georef      assigned, not surveyed" in out
    assert "1126×1058 px at 0.5 m" in out and "feature set fs-" in out


def test_sample_run_again_reuses_the_stored_scene(sampled, capsys):
    data_dir, out = sampled
    created = json.loads((data_dir / "scenes" / "dubai-sample" / "scene.json").read_text())
    code, again, _ = run(capsys, "sample", "--data-dir", data_dir)
    assert code == 0 and again.splitlines()[-1] == out.splitlines()[-1]
    assert scene_entries(data_dir) == [sample_scene().name]
    manifest = json.loads((data_dir / "scenes" / "dubai-sample" / "scene.json").read_text())
    assert manifest == created


def test_sample_json_output_is_one_json_document(sampled, capsys):
    data_dir, _ = sampled
    code, out, _ = run(capsys, "sample", "--json", "--data-dir", data_dir)
    assert code == 0
    summary = json.loads(out)  # `--json` output must be machine-readable as a whole
    assert summary["name"] == sample_scene().name


# Bad input


def assert_refused(capsys, data_dir: Path, argv: list, *expected: str) -> str:
    code, out, err = run(capsys, *argv, "--data-dir", data_dir)
    assert code == 2
    assert out == ""
    line = error_line(err)
    assert line.startswith("mollsvc: error: "), line
    for text in expected:
        assert text in line, line
    return line


def test_unreadable_file_is_refused_and_leaves_nothing(tmp_path, capsys):
    junk = tmp_path / "junk.tif"
    junk.write_text("not a raster\n")
    assert_refused(capsys, tmp_path, ["scene", "ingest", "a", "--image", junk], "cannot read")
    assert scene_entries(tmp_path) == []


def test_missing_file_is_refused_and_leaves_nothing(tmp_path, capsys):
    missing = tmp_path / "nowhere.tif"
    assert_refused(capsys, tmp_path, ["scene", "ingest", "a", "--image", missing], "cannot read")
    assert scene_entries(tmp_path) == []


def test_non_georeferenced_image_without_an_assigned_grid_is_refused(tmp_path, capsys):
    image = sample_scene().image
    assert_refused(
        capsys,
        tmp_path,
        ["scene", "ingest", "a", "--image", image],
        "no georeference",
        "--crs",
        "--pixel-size",
        "--origin",
    )
    assert scene_entries(tmp_path) == []


def test_partial_assigned_grid_is_refused(tmp_path, capsys):
    image = sample_scene().image
    argv = ["scene", "ingest", "a", "--image", image, "--pixel-size", "0.5", "--crs", "EPSG:32640"]
    assert_refused(capsys, tmp_path, argv, "--pixel-size, --origin and --crs")
    assert scene_entries(tmp_path) == []


@pytest.mark.parametrize("crs", ["EPSG:999999", "nonsense", "EPSG:bogus"])
def test_unknown_crs_is_refused(tmp_path, capsys, ign, crs):
    argv = ["scene", "ingest", "a", "--image", ign / "ortho_rgb_0p2m.tif", "--crs", crs]
    assert_refused(capsys, tmp_path, argv, "unknown CRS", crs)
    assert scene_entries(tmp_path) == []


def test_geographic_scene_crs_is_refused(tmp_path, capsys, ign):
    argv = ["scene", "ingest", "a", "--image", ign / "ortho_rgb_0p2m.tif", "--crs", "EPSG:4326"]
    assert_refused(capsys, tmp_path, argv, "projected")
    assert scene_entries(tmp_path) == []


def test_inputs_that_do_not_overlap_are_refused(tmp_path, capsys, ign, shared_data):
    argv = [
        "scene",
        "ingest",
        "a",
        "--image",
        ign / "ortho_rgb_0p2m.tif",
        "--dsm",
        shared_data / "alexandria" / "dsm.tif",
    ]
    assert_refused(capsys, tmp_path, argv, "does not overlap", "alexandria")
    assert scene_entries(tmp_path) == []


@pytest.mark.parametrize("name", ["bad name", "../escape", ".hidden", "x" * 65, "é"])
def test_invalid_scene_name_is_refused(tmp_path, capsys, ign, name):
    argv = ["scene", "ingest", name, "--image", ign / "ortho_rgb_0p2m.tif", "--no-features"]
    assert_refused(capsys, tmp_path, argv, "invalid scene name")
    assert scene_entries(tmp_path) == []
    assert not (tmp_path.parent / "escape").exists()


def test_existing_scene_name_is_refused_and_the_scene_is_kept(tmp_path, capsys, ign):
    ortho = ign / "ortho_rgb_0p2m.tif"
    argv = ["scene", "ingest", "a", "--image", ortho, "--no-features", "--data-dir", tmp_path]
    assert run(capsys, *argv)[0] == 0
    manifest = (tmp_path / "scenes" / "a" / "scene.json").read_text()
    assert_refused(
        capsys, tmp_path, ["scene", "ingest", "a", "--image", ortho, "--bw", ortho], "exists"
    )
    assert scene_entries(tmp_path) == ["a"]
    assert (tmp_path / "scenes" / "a" / "scene.json").read_text() == manifest


def test_single_band_raster_as_colour_imagery_is_refused_and_leaves_nothing(tmp_path, capsys, ign):
    argv = ["scene", "ingest", "a", "--image", ign / "derived_dsm_0p2m.tif"]
    assert_refused(capsys, tmp_path, argv, "1 band", "--bw")
    assert scene_entries(tmp_path) == []


def test_feature_set_that_does_not_fit_the_inputs_is_refused_and_leaves_nothing(
    tmp_path, capsys, ign
):
    ortho = ign / "ortho_rgb_0p2m.tif"
    code, out, _ = run(
        capsys,
        *["scene", "ingest", "ortho", "--image", ortho, "--mixture-components", "2", "--json"],
        *["--data-dir", tmp_path],
    )
    assert code == 0
    fs_id = json.loads(out)["default_feature_set"]
    argv = ["scene", "ingest", "b", "--image", ortho, "--dsm", ign / "derived_dsm_0p2m.tif"]
    assert_refused(capsys, tmp_path, [*argv, "--feature-set", fs_id], fs_id, "needs layers")
    assert scene_entries(tmp_path) == ["ortho"]


def test_unknown_feature_set_is_refused(tmp_path, capsys, ign):
    argv = ["scene", "ingest", "a", "--image", ign / "ortho_rgb_0p2m.tif", "--feature-set", "fs-0"]
    assert_refused(capsys, tmp_path, argv, "no feature set 'fs-0'")
    assert scene_entries(tmp_path) == []


def test_info_on_a_missing_scene_is_refused(tmp_path, capsys):
    assert_refused(capsys, tmp_path, ["scene", "info", "nothing"], "no scene 'nothing'")


def test_preview_pixels_are_the_scene_image(tmp_path, capsys, shared_data):
    """Previews of a scene smaller than `max_px` are its image, pixel for pixel (BGR PNG)."""
    from mollsvc.service.previews import write_previews
    from tiles.store import SceneStore

    ortho = shared_data / "ign_montpellier" / "ortho_rgb_0p2m.tif"
    argv = ["scene", "ingest", "o", "--image", ortho, "--no-features", "--data-dir", tmp_path]
    assert run(capsys, *argv)[0] == 0
    scene = SceneStore(tmp_path).open("o")
    (png,) = write_previews(scene, tmp_path / "p")
    picture = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    with rasterio.open(scene.path("image")) as ds:
        stored = ds.read(masked=True)
    valid = ~np.ma.getmaskarray(stored).any(axis=0)
    np.testing.assert_array_equal(picture[..., 3] == 255, valid)
    bgr = np.moveaxis(np.ma.getdata(stored)[::-1], 0, -1)
    np.testing.assert_array_equal(picture[..., :3][valid], bgr[valid])
