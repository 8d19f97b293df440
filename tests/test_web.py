"""The web viewer in a real browser: Debian's chromium, headless, driven by playwright.

A bundle is written from a hand-built asset, opened from ``file://`` (and over ``catalog serve``),
lit through the ``window.paintlightViewer`` hook, screenshotted at 1:1 and compared with
``paintlight.render.render_display`` at the same light. Every test also checks that the page
logged no console error and asked for nothing outside its bundle.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from catalog import bundle
from tests.test_web_helpers import grey_rms, make_asset, publish_via_catalog

CHROMIUM = "/usr/bin/chromium"
# WebGL 2 without a GPU: ANGLE on SwiftShader (checked here: --use-angle=swiftshader with
# --enable-unsafe-swiftshader gives "WebGL 2.0 (OpenGL ES 3.0 Chromium)" headless).
CHROMIUM_ARGS = [
    "--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run", "--disable-default-apps", "--disable-extensions",
]

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is not installed (make browser installs Debian's chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed in this environment (pip install playwright)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


class Page:
    """A page with console-error and request bookkeeping."""

    def __init__(self, browser, allowed_prefix: str, viewport=(1100, 800)):
        self.ctx = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]},
                                       device_scale_factor=1)
        self.page = self.ctx.new_page()
        self.errors: list[str] = []
        self.requests: list[str] = []
        self.allowed = allowed_prefix
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        self.page.on("request", lambda r: self.requests.append(r.url))

    def open(self, url: str):
        self.page.goto(url)
        self.page.wait_for_function("window.paintlightViewer !== undefined", timeout=20000)
        return self

    def outside(self) -> list[str]:
        return [u for u in self.requests if not (u.startswith(self.allowed) or u.startswith("data:"))]

    def show(self, light, mode="relit", size=None, view=None):
        pg = self.page
        if size:
            pg.evaluate(f"paintlightViewer.setCanvasSize({size[0]}, {size[1]})")
        if view:
            pg.evaluate(f"paintlightViewer.setView({view[0]}, {view[1]}, {view[2]})")
        pg.evaluate(f"paintlightViewer.setLight({light[0]}, {light[1]}, {light[2]})")
        pg.evaluate(f"paintlightViewer.setMode('{mode}')")
        pg.evaluate("paintlightViewer.ready()")

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        box = self.page.locator("#view").bounding_box()
        # the canvas must sit on whole CSS pixels, or the screenshot would resample it
        assert box["x"] == int(box["x"]) and box["y"] == int(box["y"]), box
        png = self.page.screenshot(clip=box)
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def close(self):
        self.ctx.close()


@contextlib.contextmanager
def opened(browser, url: str, allowed_prefix: str, viewport=(1100, 800)):
    """The viewer at ``url`` as a :class:`Page`, closed after the block.

    A block that ends normally has also checked what every test here promises: the page logged
    no console error and asked for nothing outside ``allowed_prefix``.
    """
    pg = Page(browser, allowed_prefix, viewport).open(url)
    try:
        yield pg
        assert not pg.errors, pg.errors
        assert not pg.outside(), pg.outside()
    finally:
        pg.close()


def opened_bundle(browser, folder: Path, **kw):
    """:func:`opened` on a bundle folder's ``index.html`` from ``file://``, allowed only that folder."""
    return opened(browser, (folder / "index.html").as_uri(), folder.as_uri() + "/", **kw)


def publish(asset, tmp_path: Path, name="bundle", **kw) -> Path:
    out = tmp_path / name
    bundle.write_bundle(asset, out, asset_id=name, version=1, **kw)
    return out


def show_1to1(pg: Page, asset, light, mode="relit"):
    H, W = asset.shape
    pg.show(light, mode, size=(W, H), view=(1, W / 2, H / 2))
    shot = pg.screenshot()
    assert shot.shape[:2] == (H, W)
    return shot


def expected(asset, light):
    from paintlight import render

    img = render.render_display(asset, np.asarray(light, dtype=np.float64))
    return np.repeat(img, 3, axis=2) if img.shape[2] == 1 else img


# Lights in each asset's own convention: captured lights and lights between them.
DIR_LIGHTS = [(0.0, 0.0, 1.0), (0.35, 0.2, 0.91), (-0.6, 0.3, 0.74), (0.1, -0.8, 0.59)]
CASES = {
    "paper-dome-srgb": dict(),
    "paper-arc-positions": dict(rig="arc", light_kind="positions", seed=2),
    "paper-dome-camera-16bit-coeffs": dict(camera=True, coeff_bits=16, seed=3),
    "diffuse-grey-linear": dict(model="diffuse", C=1, colorspace="linear", M=2, seed=4),
    "ptm": dict(model="ptm", seed=5),
    "hsh3-float-coeffs": dict(model="hsh3", coeff_bits=0, seed=6),
}


def lights_for(asset):
    if asset.light_kind == "positions":
        arc = [(0.0, 0.0, 600.0), (210.0, 0.0, 560.0), (-330.0, 0.0, 500.0), (120.0, 15.0, 590.0)]
        return arc
    return DIR_LIGHTS


@pytest.mark.parametrize("case", sorted(CASES))
def test_browser_render_matches_catalog_render(browser, tmp_path, case):
    pytest.importorskip("paintlight.models.paper")
    asset = make_asset(**CASES[case])
    out = publish(asset, tmp_path)
    with opened_bundle(browser, out) as pg:
        rms = []
        for light in lights_for(asset):
            shot = show_1to1(pg, asset, light)
            rms.append(grey_rms(shot, expected(asset, light)))
        print(f"{case}: RMS vs render_display per light {[round(r, 3) for r in rms]}")
        assert max(rms) < 2.0, rms


def test_view_toggles_show_the_maps(browser, tmp_path):
    pytest.importorskip("paintlight.models.paper")
    from paintlight.color import encode, to_uint8
    from paintlight.models.paper import render as paper_render

    asset = make_asset(M=0, seed=7)
    H, W = asset.shape
    out = publish(asset, tmp_path)
    with opened_bundle(browser, out) as pg:
        diffuse = show_1to1(pg, asset, (0.3, 0.2, 0.93), "diffuse")
        assert grey_rms(diffuse, to_uint8(encode(asset.params["kd"], "srgb"))) < 1.0
        normals = show_1to1(pg, asset, (0.3, 0.2, 0.93), "normals")
        assert grey_rms(normals, to_uint8(asset.params["normal"] * 0.5 + 0.5)) < 1.0
        light = np.array([0.3, 0.2, 0.93])
        spec_only = dict(asset.params, kd=np.zeros_like(asset.params["kd"]))
        flat = {k: v.reshape((H * W,) + v.shape[2:]) for k, v in spec_only.items()}
        spec = paper_render(flat, (light / np.linalg.norm(light))[None])[:, 0].reshape(H, W, 3)
        shot = show_1to1(pg, asset, light, "specular")
        assert grey_rms(shot, to_uint8(encode(np.clip(spec, 0, 1), "srgb"))) < 2.0
        # the toggles really change the picture
        relit = show_1to1(pg, asset, light, "relit")
        assert grey_rms(relit, shot) > 5 and grey_rms(relit, diffuse) > 5


@pytest.mark.parametrize("rig", ["dome", "arc"])
def test_js_basis_weights_equal_render_basis_weights(browser, tmp_path, rig):
    render = pytest.importorskip("paintlight.render")
    asset = make_asset(H=8, W=8, rig=rig)
    out = publish(asset, tmp_path)
    with opened_bundle(browser, out) as pg:
        rng = np.random.default_rng(11)
        lights = rng.standard_normal((60, 3))
        lights[:, 2] = np.abs(lights[:, 2]) + 0.05
        lights = np.vstack([lights, asset.light_dirs[:5].astype(np.float64), [[0, 0, 1], [0.99, 0, 0.1]]])
        worst = 0.0
        for light in lights:
            call = f"paintlightViewer.basisWeights([{light[0]}, {light[1]}, {light[2]}])"
            js = np.asarray(pg.page.evaluate(call))
            py = render.basis_weights(light, asset.light_dirs, asset.rig)
            err = float(np.max(np.abs(js - py)))
            if err > worst:
                worst, at = err, (light, js, py)
        assert worst < 1e-9, at


def test_large_painting_loads_only_visible_tiles(browser, tmp_path):
    """A pyramid of 5 levels: opening fits the view from the coarse levels; zooming to 1:1 in a
    corner loads only the tiles under the canvas."""
    pytest.importorskip("paintlight.models.paper")
    asset = make_asset(H=1100, W=1500, M=2, seed=8)
    out = publish(asset, tmp_path, tile=128, compress_level=1)
    man = bundle.read_manifest(out)
    total = sum(lv["rows"] * lv["cols"] for lv in man["levels"])
    assert len(man["levels"]) == 5 and total == 108 + 30 + 9 + 4 + 1
    with opened_bundle(browser, out, viewport=(700, 500)) as pg:
        pg.page.evaluate("paintlightViewer.setCanvasSize(400, 300)")
        pg.page.evaluate("paintlightViewer.fit()")
        pg.page.evaluate("paintlightViewer.ready()")
        first = pg.page.evaluate("paintlightViewer.stats.requested.slice()")
        level = pg.page.evaluate("paintlightViewer.getView().level")
        # fit: zoom 400/1500 = 0.267 -> level 1 (texels >= 0.53 canvas px): 30 tiles of it, + top
        assert level == 1
        assert set(k.split("/")[0] for k in first) <= {"1", "4"}
        assert len(first) <= 31
        pg.page.evaluate("paintlightViewer.setView(1, 200, 150)")
        pg.page.evaluate("paintlightViewer.ready()")
        later = pg.page.evaluate("paintlightViewer.stats.requested.slice()")[len(first):]
        # 400 x 300 canvas pixels at 1:1 at the top-left corner: level-0 tiles rows 0-2, cols 0-3
        assert sorted(later) == sorted(f"0/{r}_{c}" for r in range(3) for c in range(4))
        shot = pg.screenshot()
        ref = expected(asset, pg.page.evaluate("paintlightViewer.getLight()"))[:300, :400]
        assert grey_rms(shot, ref) < 2.0


def test_served_bundle_over_http_stays_inside_its_folder(browser, tmp_path):
    pytest.importorskip("paintlight.models.paper")
    from catalog.web_commands import serve_in_thread

    root = tmp_path / "published"
    asset = make_asset(seed=9)
    publish(asset, root, name="oil")
    server, base = serve_in_thread(root)
    try:
        with opened(browser, base + "/oil/", base + "/oil/") as pg:
            light = (0.35, 0.2, 0.91)
            rms = grey_rms(show_1to1(pg, asset, light), expected(asset, light))
            assert rms < 2.0
            assert any(u.endswith("/oil/tiles/0/0_0.js") for u in pg.requests)
    finally:
        server.shutdown()
        server.server_close()


def test_bundle_opens_when_copied_elsewhere(browser, tmp_path):
    """Self-contained: nothing in the bundle points back to where it was written."""
    pytest.importorskip("paintlight.models.paper")
    asset = make_asset(seed=10, M=1)
    out = publish(asset, tmp_path / "a")
    moved = tmp_path / "b" / "copy"
    shutil.copytree(out, moved)
    shutil.rmtree(out)
    with opened_bundle(browser, moved) as pg:
        light = (0.0, 0.0, 1.0)
        assert grey_rms(show_1to1(pg, asset, light), expected(asset, light)) < 2.0


def test_published_from_the_catalog_matches_catalog_render_png(browser, tmp_path):
    """The whole path a user takes: catalog publish, open the bundle, then catalog render -o PNG."""
    pytest.importorskip("catalog.api")
    from click.testing import CliRunner
    from PIL import Image

    from catalog.cli import main

    home = tmp_path / "home"
    asset = make_asset(H=36, W=52, rig="arc", light_kind="positions", M=3, seed=12)
    runner = CliRunner()
    out = publish_via_catalog(home, asset, runner)
    with opened_bundle(browser, out) as pg:
        for light in [(250.0, 0.0, 545.0), (-80.0, 10.0, 590.0)]:
            png = tmp_path / "r.png"
            r = runner.invoke(main, ["render", "oil", "--light", ",".join(map(str, light)), "-o", str(png),
                                     "--home", str(home)])
            assert r.exit_code == 0, r.output
            ref = np.asarray(Image.open(png).convert("RGB"))
            rms = grey_rms(show_1to1(pg, asset, light), ref)
            print(f"catalog render PNG vs browser at {light}: RMS {rms:.3f}")
            assert rms < 2.0
