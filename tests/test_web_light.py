"""The web bundle and viewer for light-basis assets (``paintlight.lightbasis``: lightpca, rbf, ptm, hsh).

The assets are real ones: tiny synthetic captures (a dome with light directions and an arc with
light positions in mm) fitted by ``workflow run`` (serial) into a catalog, then published with
``catalog publish`` and compared with ``catalog render`` at lights between the captured ones.
The bundle tests check the encoding in numpy: the planes keep the stored integers at level 0, and
level 1 is the dequantised 2 x 2 mean re-quantised with the asset's own scale and bias.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from catalog import bundle
from paintlight.errors import InputError
from tests.test_web import browser as browser  # noqa: F401  (the module's chromium fixture)
from tests.test_web import opened_bundle, show_1to1
from tests.test_web_helpers import decoded_asset, grey_rms, read_level

TILE = 16  # a 40 x 32 painting gives three levels: (32, 40), (16, 20), (8, 10)

#: (capture, workflow settings) of every asset the tests publish; "auto" is the default model
CASES = {
    "dome-auto": ("dome", dict(model="auto")),
    "dome-rbf": ("dome", dict(model="rbf")),
    "dome-hsh3": ("dome", dict(model="hsh3")),
    "dome-rbf-16bit": ("dome", dict(model="rbf", coeff_bits=16)),
    "oil-auto": ("oil", dict(model="auto")),
    "oil-rbf": ("oil", dict(model="rbf")),
    "oil-hsh3": ("oil", dict(model="hsh3")),
}


@pytest.fixture(scope="module")
def homes(tmp_path_factory):
    """One catalog home per case, fitted lazily (``auto`` validates candidates: tens of seconds)."""
    from bench.pipeline import store_from_synth
    from paintlight.synth import make_dome, make_oil
    from workflow.executors import SerialExecutor
    from workflow.pipeline import run_home
    from workflow.plan import Settings
    from workflow.progress import NullProgress

    caps = {"dome": make_dome(40, 32, seed=4), "oil": make_oil(40, 30, seed=3)}
    made: dict[str, tuple[Path, str]] = {}

    def get(case: str) -> tuple[Path, str]:
        if case not in made:
            cap_name, kw = CASES[case]
            cap = caps[cap_name]
            home = tmp_path_factory.mktemp(case)
            store_from_synth(home, cap, 32)
            run_home(home, Settings(**kw), SerialExecutor(), NullProgress())
            made[case] = (home, cap.id)
        return made[case]

    return get


def load(home: Path, asset_id: str):
    from catalog.api import Catalog

    with Catalog(home) as cat:
        return cat.load_asset(asset_id)


def publish_cli(home: Path, asset_id: str, tile: int = TILE) -> Path:
    from catalog.cli import main

    r = CliRunner().invoke(main, ["publish", asset_id, "--tile", str(tile), "--home", str(home)])
    assert r.exit_code == 0, r.output
    return home / "published" / asset_id


def render_cli(home: Path, asset_id: str, light, png: Path) -> np.ndarray:
    from PIL import Image

    from catalog.cli import main

    r = CliRunner().invoke(main, ["render", asset_id, "--light", ",".join(repr(float(v)) for v in light),
                                  "-o", str(png), "--home", str(home)])
    assert r.exit_code == 0, r.output
    with Image.open(png) as im:
        return np.asarray(im.convert("RGB"))


def between_lights(asset) -> list[np.ndarray]:
    """Lights in the asset's own convention halfway between pairs of neighbouring captured lights."""
    pos = asset.light_kind == "positions"
    pts = np.asarray(asset.light_positions_mm if pos else asset.light_dirs, dtype=np.float64)
    d = np.asarray(asset.light_dirs, dtype=np.float64)
    out = []
    for k in (0, len(d) // 3, len(d) // 2 + 1):
        cos = d @ d[k]
        cos[k] = -2
        j = int(np.argmax(cos))  # the nearest other light
        mid = 0.5 * (pts[k] + pts[j])
        out.append(mid if pos else mid / np.linalg.norm(mid))
    return out


# ----------------------------------------------------------------------------- the bundle, in numpy


@pytest.mark.parametrize("case", ["dome-rbf", "dome-hsh3", "oil-rbf", "dome-rbf-16bit"])
def test_manifest_carries_the_representation(homes, case):
    home, aid = homes(case)
    asset = load(home, aid)
    out = publish_cli(home, aid)
    man = bundle.read_manifest(out)
    lm = asset.light_model
    M = asset.params["planes"].shape[2]
    nb = asset.light_mean.shape[0]
    assert man["family"] == "light" and man["model"] == asset.model
    assert man["colorspace"] == asset.colorspace == "srgb"
    light = man["light"]
    assert light["family"] == lm["family"] and light["basis"] == lm["basis"]
    assert light["ridge"] == lm["ridge"] and light["n_basis"] == nb and light["n_planes"] == M
    # float32 tables written as shortest decimals: they read back as the very same float32s
    np.testing.assert_array_equal(np.float32(light["mean"]), asset.light_mean.ravel())
    np.testing.assert_array_equal(np.float32(light["components"]), asset.light_components.ravel())
    np.testing.assert_array_equal(np.float32(light["scale"]), np.float32(lm["scale"]))
    np.testing.assert_array_equal(np.float32(light["bias"]), np.float32(lm["bias"]))
    bits = 16 if case.endswith("16bit") else 8
    assert [p["name"] for p in man["planes"]] == [f"q[{m}]" for m in range(M)]
    assert {p["bits"] for p in man["planes"]} == {bits}
    assert man["n_bytes"] == M * bits // 8 and man["n_components"] == 0
    # the manifest.js twin holds the same object
    js = (out / "manifest.js").read_text()
    assert json.loads(js[js.index("{"):js.rindex("}") + 1]) == man


def _published(homes, case):
    """The asset of ``case``, its bundle folder written by ``catalog publish``, and the manifest."""
    home, aid = homes(case)
    asset = load(home, aid)
    out = publish_cli(home, aid)
    return asset, out, bundle.read_manifest(out)


def _level_integers(out, man, lvl: int, dtype) -> np.ndarray:
    """A level's planes as the integers they encode (16-bit planes: high byte, then low byte)."""
    b = read_level(out, man, lvl).astype(np.int64)
    return b[..., 0::2] * 256 + b[..., 1::2] if dtype == np.uint16 else b


@pytest.mark.parametrize("case", ["dome-rbf", "oil-hsh3", "dome-rbf-16bit"])
def test_level0_planes_are_the_stored_integers(homes, case):
    asset, out, man = _published(homes, case)
    stored = np.asarray(asset.params["planes"])
    np.testing.assert_array_equal(_level_integers(out, man, 0, stored.dtype), stored)


def _box_mean_of_integers(q: np.ndarray) -> np.ndarray:
    """The 2 x 2 mean (odd edge repeated) of stored integers, exactly (quarters are exact in float64).

    Dequantisation is affine, ``v = q s + b``, so re-quantising the mean of the dequantised values
    with the same ``s`` and ``b`` gives this mean rounded, in exact arithmetic.
    """
    v = q.astype(np.float64)
    if v.shape[0] % 2:
        v = np.concatenate([v, v[-1:]], axis=0)
    if v.shape[1] % 2:
        v = np.concatenate([v, v[:, -1:]], axis=1)
    return v.reshape(v.shape[0] // 2, 2, v.shape[1] // 2, 2, -1).mean(axis=(1, 3))


@pytest.mark.parametrize("case", ["dome-rbf", "oil-hsh3", "dome-rbf-16bit"])
def test_pyramid_level1_is_the_dequantised_mean_requantised(homes, case):
    asset, out, man = _published(homes, case)
    assert [(lv["height"], lv["width"]) for lv in man["levels"]][:2] == [
        asset.shape, ((asset.shape[0] + 1) // 2, (asset.shape[1] + 1) // 2)]
    stored = np.asarray(asset.params["planes"])
    got = _level_integers(out, man, 1, stored.dtype)
    mean = _box_mean_of_integers(stored)
    tie = (mean - np.floor(mean)) == 0.5
    # the nearest integer to the exact mean; a mean halfway between two goes to either (which
    # one is float rounding in the dequantised values)
    np.testing.assert_array_equal(got[~tie], np.rint(mean[~tie]).astype(np.int64))
    assert np.all((got[tie] == np.floor(mean[tie])) | (got[tie] == np.ceil(mean[tie])))
    # and the coarse level is a real reduction, not a copy of every other pixel
    assert np.mean(got != stored[::2, ::2]) > 0.2


def test_relit_level1_is_the_box_mean_of_the_relit_image(homes):
    """Why the pyramid averages coefficients: the display value is linear in them."""
    from paintlight.lightbasis import predict, representation_from_meta

    home, aid = homes("dome-rbf")
    asset = load(home, aid)
    rep = representation_from_meta(asset.light_model, asset.light_mean, asset.light_components)
    chans = bundle.plan_channels(asset)
    q0 = bundle._level0_values(asset, chans)
    q1 = bundle.decode_bytes(bundle.encode_bytes(bundle._next_level(q0, chans), chans), chans)
    L = np.array([[0.3, 0.2, 0.93]]) / np.linalg.norm([0.3, 0.2, 0.93])
    H, W, M = q0.shape
    y0 = predict(rep, q0.reshape(-1, M), L).reshape(H, W, -1)
    y1 = predict(rep, q1.reshape(-1, M), L).reshape(q1.shape[0], q1.shape[1], -1)
    box = bundle._reduce2(y0)
    # within the re-quantisation of the coarse planes (half a step of each plane)
    step = sum(0.5 * float(s) * np.abs(rep.at(L)[1][m]).max()
               for m, s in enumerate(asset.light_model["scale"]))
    assert np.max(np.abs(y1 - box)) <= step + 1e-5
    assert np.max(np.abs(y1 - box)) < 0.02 * np.ptp(y0)


def test_decoded_asset_of_a_light_basis_asset_renders_the_same(homes, tmp_path):
    from paintlight.render import render_display

    home, aid = homes("oil-hsh3")
    asset = load(home, aid)
    d = decoded_asset(asset, tmp_path / "b")
    assert d.params["planes"].dtype == asset.params["planes"].dtype
    for light in between_lights(asset):
        np.testing.assert_array_equal(render_display(d, light), render_display(asset, light))


def test_bad_light_model_is_refused_and_nothing_is_written(homes, tmp_path):
    from dataclasses import replace

    home, aid = homes("dome-rbf")
    asset = load(home, aid)
    M = asset.params["planes"].shape[2]
    bad = replace(asset, light_model={**asset.light_model, "scale": [1.0] * (M - 1), "bias": [0.0] * (M - 1)})
    with pytest.raises(InputError, match=f"'planes' has shape .*{M - 1} planes"):
        bundle.write_bundle(bad, tmp_path / "b", asset_id="b")
    floaty = replace(asset, params={"planes": asset.params["planes"].astype(np.float32)})
    with pytest.raises(InputError, match="must be uint8 or uint16"):
        bundle.write_bundle(floaty, tmp_path / "b", asset_id="b")
    assert not (tmp_path / "b").exists() and not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- in the browser


@pytest.mark.browser
@pytest.mark.parametrize("case", [
    pytest.param("dome-auto", marks=pytest.mark.slow), "dome-rbf", "dome-hsh3", "dome-rbf-16bit",
    pytest.param("oil-auto", marks=pytest.mark.slow), "oil-rbf", "oil-hsh3",
])
def test_browser_light_basis_matches_catalog_render(browser, homes, tmp_path, case):  # noqa: F811
    home, aid = homes(case)
    asset = load(home, aid)
    out = publish_cli(home, aid, tile=512)
    with opened_bundle(browser, out) as pg:
        rms = []
        for i, light in enumerate(between_lights(asset)):
            ref = render_cli(home, aid, light, tmp_path / f"r{i}.png")
            shot = show_1to1(pg, asset, light)
            rms.append(grey_rms(shot, ref))
            # the light matters: a render at another light is far from this one
            assert grey_rms(ref, render_cli(home, aid, between_lights(asset)[i - 1],
                                            tmp_path / "other.png")) > 2.0
        print(f"{case} ({asset.light_model['family']}, {len(asset.light_model['scale'])} planes): "
              f"RMS vs catalog render {[round(r, 3) for r in rms]}")
        assert max(rms) < 2.0, rms
        # views the representation has no maps for are offered disabled
        disabled = pg.page.evaluate(
            "[...document.querySelectorAll('#modes input')].filter(i => i.disabled).map(i => i.value)")
        assert sorted(disabled) == ["diffuse", "normals", "specular"]


@pytest.mark.browser
def test_browser_coarse_level_matches_render_of_the_box_mean(browser, homes, tmp_path):  # noqa: F811
    """At zoom 1/2 the viewer draws level 1: the relit coefficients' box mean, as rendered in Python."""
    from dataclasses import replace

    from paintlight.render import render_display

    home, aid = homes("dome-hsh3")
    asset = load(home, aid)
    out = publish_cli(home, aid)
    man = bundle.read_manifest(out)
    h, w = man["levels"][1]["height"], man["levels"][1]["width"]
    b = read_level(out, man, 1)
    coarse = replace(asset, params={"planes": np.ascontiguousarray(b.astype(np.uint8))})
    with opened_bundle(browser, out) as pg:
        light = between_lights(asset)[0]
        H, W = asset.shape
        pg.show(light, size=(w, h), view=(0.5, W / 2, H / 2))
        assert pg.page.evaluate("paintlightViewer.getView().level") == 1
        shot = pg.screenshot()
        rms = grey_rms(shot, render_display(coarse, light))
        assert rms < 2.0, rms


def _basis_descriptions() -> list[dict]:
    from paintlight.lightbasis import LightBasis, kernel_basis
    from tests.test_web_helpers import arc_dirs, dome_dirs

    out = [LightBasis("ptm").to_dict()]
    out += [LightBasis("hsh", order=n).to_dict() for n in range(2, 11)]
    kb = kernel_basis(dome_dirs().astype(np.float64), 3.0)
    out.append(kb.to_dict())
    out.append(LightBasis("nrbf", sigma=0.125, centres=tuple(map(tuple, arc_dirs().astype(float)))).to_dict())
    return out


@pytest.mark.browser
def test_js_light_bases_equal_python(browser, homes, tmp_path):  # noqa: F811
    """Every basis kind the viewer ports (ptm, hsh orders 2..10, kernel, nrbf) against LightBasis.values."""
    from paintlight.lightbasis import LightBasis

    home, aid = homes("dome-rbf")
    out = publish_cli(home, aid)
    rng = np.random.default_rng(5)
    L = rng.standard_normal((40, 3))
    L[:, 2] = np.abs(L[:, 2]) + 0.02
    L = np.vstack([L / np.linalg.norm(L, axis=1, keepdims=True), [[0, 0, 1], [1, 0, 0], [0.6, -0.8, 0.0]]])
    with opened_bundle(browser, out) as pg:
        for d in _basis_descriptions():
            js = np.asarray(pg.page.evaluate("([b, l]) => paintlightViewer.lightBasisValues(b, l)",
                                             [d, L.tolist()]))
            py = LightBasis.from_dict(d).values(L)
            assert js.shape == py.shape, (d["kind"], d["order"])
            scale = max(1.0, float(np.abs(py).max()))
            assert np.max(np.abs(js - py)) < 1e-12 * scale, (d["kind"], d["order"], np.max(np.abs(js - py)))
        # and the tables the shader gets: mean(L) and comp_m(L) of this asset, as Representation.at
        from paintlight.lightbasis import representation_from_meta

        asset = load(home, aid)
        rep = representation_from_meta(asset.light_model, asset.light_mean, asset.light_components)
        for l in L[:5]:
            b, mean, comps = pg.page.evaluate("(l) => paintlightViewer.lightTables(l)", l.tolist())
            m_py, c_py = rep.at(l[None])
            np.testing.assert_allclose(np.float32(mean), m_py[0], rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(np.float32(comps).reshape(rep.n_planes, -1), c_py[:, 0],
                                       rtol=1e-6, atol=1e-7)
