"""Synthetic captures: deterministic, physically consistent with their truth, and written correctly."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from paintlight import synth
from paintlight.color import encode
from paintlight.synth import _cast_shadow, _normals, render_truth

W, H = 64, 48


@pytest.fixture(scope="module")
def oil():
    return synth.make_oil(W, H, seed=3)


def test_deterministic_by_seed(oil):
    again = synth.make_oil(W, H, seed=3)
    np.testing.assert_array_equal(again.images, oil.images)
    np.testing.assert_array_equal(again.truth["kd"], oil.truth["kd"])
    other = synth.make_oil(W, H, seed=4)
    assert np.abs(other.images - oil.images).mean() > 0.01


def test_oil_is_the_papers_arc(oil):
    assert oil.light_kind == "positions" and oil.lights.shape == (43, 3)
    np.testing.assert_allclose(oil.lights[:, 1], 0.0)
    np.testing.assert_allclose(np.linalg.norm(oil.lights, axis=1), 1000.0)
    angles = np.degrees(np.arctan2(oil.lights[:, 0], oil.lights[:, 2]))
    np.testing.assert_allclose(np.diff(angles), 2.5, atol=1e-9)
    assert angles[0] == pytest.approx(-52.5) and angles[-1] == pytest.approx(52.5)
    assert oil.images.shape == (43, H, W, 3) and oil.images.dtype == np.float32
    assert (oil.width_mm, oil.height_mm) == (400.0, 300.0)
    assert oil.file_format == "png8" and oil.metadata["medium"] == "oil"


def test_oil_truth_ranges(oil):
    t = oil.truth
    ks = t["ks"][..., 0] / t["exposure"]
    assert (ks == 0).mean() > 0.15  # matte patches
    assert ks.max() == pytest.approx(0.30, abs=0.01)
    assert 20 <= t["shininess"].min() and t["shininess"].max() <= 200
    assert t["shininess"].max() - t["shininess"].min() > 120
    np.testing.assert_allclose(np.linalg.norm(t["normal"], axis=-1), 1.0, atol=1e-5)
    # A few % of the samples saturate, at the highlights: where the specular lobe is strong.
    sat = t["saturated"]
    assert 0.01 < sat.mean() < 0.04
    assert np.all(oil.images[sat] == 1.0) and np.all(oil.images[~sat] < 1.0)


def test_images_are_the_truth_rendered_clipped_plus_noise():
    cap = synth.make_oil(W, H, seed=1, noise=0.0)
    clean = render_truth(cap.truth, cap.lights, light_kind="positions")
    np.testing.assert_allclose(cap.images, np.clip(clean, 0, 1), atol=2e-6)
    noisy = synth.make_oil(W, H, seed=1, noise=0.01)
    ok = (clean > 0.05) & (clean < 0.9)
    d = (noisy.images - clean)[ok]
    assert d.std() == pytest.approx(0.01, rel=0.05) and abs(d.mean()) < 1e-3


def test_exposure_and_relief_knobs():
    base = synth.make_oil(W, H, seed=2)
    bright = synth.make_oil(W, H, seed=2, exposure=2.0)
    assert bright.truth["saturated"].mean() > 2 * base.truth["saturated"].mean()
    assert bright.truth["exposure"] == pytest.approx(2 * base.truth["exposure"])
    flat = synth.make_oil(W, H, seed=2, relief=0.0)
    np.testing.assert_allclose(flat.truth["normal"][..., 2], 1.0)
    assert not flat.truth["shadowed"].any()
    deep = synth.make_oil(W, H, seed=2, relief=4.0)
    assert deep.truth["shadowed"].mean() > max(0.001, 5 * base.truth["shadowed"].mean())
    few = synth.make_oil(W, H, seed=2, n_lights=11, spread_deg=30)
    assert few.lights.shape == (11, 3)
    assert np.degrees(np.arctan2(few.lights[-1, 0], few.lights[-1, 2])) == pytest.approx(30)



@pytest.mark.parametrize("make", [synth.make_oil, synth.make_watercolour, synth.make_dome])
def test_an_unknown_knob_is_refused_by_name(make):
    with pytest.raises(TypeError, match=rf"^{make.__name__}\(\) got an unexpected keyword argument 'relif'$"):
        make(8, 8, seed=0, relif=2.0)

def test_watercolour_has_no_specular_and_no_saturation():
    wc = synth.make_watercolour(W, H, seed=0)
    assert np.all(wc.truth["ks"] == 0) and not wc.truth["saturated"].any()
    assert wc.file_format == "jpeg" and wc.light_kind == "positions"
    assert wc.lights[:, 2].min() > 0
    # Low relief: paper tooth tilts normals by a few degrees, not impasto's tens.
    tilt = np.degrees(np.arccos(wc.truth["normal"][..., 2]))
    assert np.percentile(tilt, 95) < 15


def test_dome_rings_and_gilding():
    d = synth.make_dome(W, H, seed=0)
    assert d.light_kind == "directions" and d.lights.shape == (48, 3) and d.file_format == "tiff16"
    np.testing.assert_allclose(np.linalg.norm(d.lights, axis=1), 1.0)
    elev = np.round(np.degrees(np.arcsin(d.lights[:, 2])), 6)
    np.testing.assert_allclose(np.unique(elev), [15, 35, 55, 75])
    ks = d.truth["ks"] / d.truth["exposure"]
    gold = ks[..., 0] > 0.5
    assert 0.1 < gold.mean() < 0.2  # metallic = 0.15 of the area
    assert np.all(ks[gold][:, 0] > 2 * ks[gold][:, 2])  # coloured (gold) specular
    assert np.all(d.truth["kd"][gold] / d.truth["exposure"] < 0.05)  # almost no diffuse


def test_cast_shadow_behind_a_wall_has_the_geometric_length():
    # A wall 2 mm high at column 40, light from +x at 30 degrees elevation, 0.5 mm pixels:
    # the shadow on the -x side is 2 / tan(30) / 0.5 = 6.93 pixels long.
    h = np.zeros((10, 64), np.float32)
    h[:, 40] = 2.0
    e = np.radians(30)
    L = np.broadcast_to(np.array([np.cos(e), 0, np.sin(e)], np.float32), (10, 64, 3))
    s = _cast_shadow(h, 0.5, L)
    assert s[:, 34:40].all() and not s[:, :34].any() and not s[:, 41:].any()
    # The same light from -x shadows the other side.
    s2 = _cast_shadow(h, 0.5, L * np.array([-1, 1, 1], np.float32))
    assert s2[:, 41:47].all() and not s2[:, 47:].any() and not s2[:, :40].any()


def test_normals_of_a_tilted_plane():
    # h = 0.3 x - 0.2 y (mm, y up) has normal (-0.3, 0.2, 1) / |.|; rows go down the image.
    rows, cols = np.mgrid[0:20, 0:30]
    px = 0.7
    h = (0.3 * cols * px + 0.2 * rows * px).astype(np.float32)
    n = _normals(h, px)
    want = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    np.testing.assert_allclose(n.reshape(-1, 3), np.broadcast_to(want, (600, 3)), atol=1e-5)


def test_collection_and_synth_command(tmp_path):
    from workflow.capture import parse_capture_toml, parse_lp_text, validate_capture
    from workflow.cli import main
    from workflow.imageio import read_image

    caps = synth.make_collection(W, H, seed=5)
    assert [c.id for c in caps] == ["oil", "watercolour", "dome"]
    out = tmp_path / "coll"
    r = CliRunner().invoke(main, ["synth", str(out), "--size", str(W), str(H), "--seed", "5"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir()) == ["dome", "oil", "watercolour"]
    truth = tmp_path / "coll.truth"
    for cap in caps:
        spec = validate_capture(out / cap.id)
        assert spec.n_lights == cap.n_lights and (spec.height, spec.width) == (H, W)
        assert spec.light_kind == cap.light_kind and spec.width_mm == pytest.approx(cap.width_mm)
        np.testing.assert_allclose(spec.lights, cap.lights, atol=1e-6)
        meta = parse_capture_toml((out / cap.id / "capture.toml").read_text())
        assert meta["medium"] == cap.metadata["medium"] and meta["lights"] == cap.light_kind
        entries = parse_lp_text((out / cap.id / f"{cap.id}.lp").read_text())
        img, info = read_image(out / cap.id / entries[7].name)
        want = encode(cap.images[7], "srgb")
        scale = 65535.0 if info.dtype == "uint16" else 255.0
        err = np.abs(img.astype(np.float64) - np.rint(want * scale))
        if cap.file_format == "jpeg":
            assert err.mean() < 3.0  # quality 95 on a busy 64 x 48 image
        else:
            assert err.max() == 0
        t = np.load(truth / f"{cap.id}.npz")
        np.testing.assert_array_equal(t["kd"], cap.truth["kd"])
        assert str(t["light_kind"]) == cap.light_kind
    assert validate_capture(out / "dome").dtype == "uint16"
    # A second run into the same folder refuses rather than mixing two collections.
    r2 = CliRunner().invoke(main, ["synth", str(out), "--size", str(W), str(H)])
    assert r2.exit_code == 2 and "not empty" in r2.stderr


def test_synth_exr_format(tmp_path):
    from workflow.capture import validate_capture
    from workflow.cli import main

    r = CliRunner().invoke(main, ["synth", str(tmp_path / "c"), "--size", "32", "24", "--format", "exr"])
    assert r.exit_code == 0, r.output
    spec = validate_capture(tmp_path / "c" / "oil")
    assert spec.dtype == "float32" and spec.colorspace == "linear" and spec.saturation == 1.0


def test_large_params_are_the_same_in_any_window():
    whole = synth.large_params(0, 90, 0, 130, seed=3)
    part = synth.large_params(40, 77, 61, 130, seed=3)
    for k in whole:
        np.testing.assert_array_equal(whole[k][40:77, 61:], part[k])
    assert np.allclose(np.linalg.norm(whole["normal"], axis=-1), 1, atol=1e-6)
    assert whole["kd"].min() >= 0.04 and whole["kd"].max() <= 0.75
    assert not np.array_equal(synth.large_params(0, 5, 0, 5, seed=4)["kd"], whole["kd"][:5, :5])


def test_render_window_of_a_flat_patch_is_lambert_plus_blinn_phong():
    p = {"kd": np.full((1, 1, 3), 0.5, np.float32), "ks": np.full((1, 1, 3), 0.2, np.float32),
         "shininess": np.full((1, 1), 10.0, np.float32), "normal": np.array([[[0, 0, 1.0]]], np.float32)}
    L = np.array([[0.6, 0.0, 0.8], [0.0, 0.0, -1.0]])
    img = synth.render_window(p, L)
    h = np.array([0.6, 0, 1.8]) / np.linalg.norm([0.6, 0, 1.8])
    np.testing.assert_allclose(img[0, 0, 0], 0.5 * 0.8 + 0.2 * h[2] ** 10, rtol=1e-5)
    np.testing.assert_array_equal(img[1], 0)  # a light behind the painting: black


def test_synth_large_capture_band_by_band_then_ingest(tmp_path, monkeypatch):
    import json

    import tifffile

    from workflow import cmd_synth
    from workflow.cli import main as workflow_main

    monkeypatch.setattr(cmd_synth, "LARGE_BAND_PIXELS", 700)  # 7 rows a band: many bands
    out = tmp_path / "big"
    r = CliRunner().invoke(workflow_main, ["synth", str(out), "--size", "100", "45", "--lights", "7",
                                           "--seed", "2", "--silent"])
    assert r.exit_code == 0, r.output
    assert r.stderr == ""
    recipe = json.loads((tmp_path / "big.truth" / "painting.json").read_text())
    lights = np.array(recipe["lights"])
    assert lights.shape == (7, 3) and np.all(lights[:, 2] > 0)
    expect = synth.render_window(synth.large_params(0, 45, 0, 100, seed=2), lights)
    expect8 = np.clip(np.rint(255 * encode(expect, "srgb")), 0, 255).astype(np.uint8)
    for k in (0, 6):
        got = tifffile.imread(out / "painting" / f"painting_{k:03d}.tif")
        np.testing.assert_array_equal(got, expect8[k])
    home = tmp_path / "home"
    r = CliRunner().invoke(workflow_main, ["ingest", str(out), "--home", str(home)])
    assert r.exit_code == 0, r.output
    from workflow.capture import capture_store_path, open_capture

    cap = open_capture(capture_store_path(home, "painting"))
    assert cap.images.shape == (45, 100, 7, 3)
    np.testing.assert_array_equal(cap.images[:, :, 6], expect8[6])
    r = CliRunner().invoke(workflow_main, ["synth", str(tmp_path / "x"), "--lights", "3"])
    assert r.exit_code == 2 and "--lights must be between 6" in r.stderr
