"""PTM 1.2 export, checked with an independent reader written here from the format note.

The reader parses the ASCII header line by line (as RTIViewer does), reads the three colour blocks
of 6-byte pixels stored bottom row first, decodes ``a = (q - bias) * scale`` and evaluates
``a0 lu^2 + a1 lv^2 + a2 lu lv + a3 lu + a4 lv + a5`` itself; it shares no code with catalog.ptm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from tests.test_web_helpers import dome_dirs, grey_rms, make_asset

pytest.importorskip("paintlight.models.paper")
from catalog.ptm import export_ptm, fit_ptm  # noqa: E402
from paintlight import render  # noqa: E402


def read_ptm(path):
    raw = Path(path).read_bytes()
    pos = 0
    lines = []
    while len(lines) < 6:
        end = raw.index(b"\n", pos)
        text = raw[pos:end].decode("ascii").strip()
        pos = end + 1
        if text:
            lines.append(text)
    assert lines[0] == "PTM_1.2"
    assert lines[1] == "PTM_FORMAT_RGB"
    w, h = int(lines[2]), int(lines[3])
    scale = np.array([float(x) for x in lines[4].split()])
    bias = np.array([int(x) for x in lines[5].split()])
    assert scale.shape == (6,) and bias.shape == (6,)
    data = np.frombuffer(raw, dtype=np.uint8, offset=pos)
    assert data.size == 3 * h * w * 6, (data.size, 3 * h * w * 6)
    blocks = data.reshape(3, h, w, 6)[:, ::-1]  # file rows run bottom to top
    coef = (blocks.astype(np.float64) - bias) * scale  # (3, h, w, 6)
    return {"width": w, "height": h, "scale": scale, "bias": bias, "coef": coef.transpose(1, 2, 0, 3)}


def ptm_render(ptm, light) -> np.ndarray:
    """8-bit display image of a PTM at unit light direction ``light``."""
    lu, lv = light[0] / np.linalg.norm(light), light[1] / np.linalg.norm(light)
    basis = np.array([lu * lu, lv * lv, lu * lv, lu, lv, 1.0])
    return np.clip(np.rint(ptm["coef"] @ basis), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def diffuse_asset():
    # 17 lights keep the refits quick (each one renders the asset at every light)
    return make_asset(H=40, W=56, model="diffuse", M=2, seed=21, dirs=SMALL_DOME)


SMALL_DOME = dome_dirs(((20, 6), (45, 10)))


def _basis(light):
    l = np.asarray(light, dtype=np.float64) / np.linalg.norm(light)
    return np.array([l[0] ** 2, l[1] ** 2, l[0] * l[1], l[0], l[1], 1.0])


NEW_LIGHTS = [[0.3, 0.2, 0.93], [-0.4, 0.35, 0.85], [0.1, -0.5, 0.86], [0.0, 0.0, 1.0]]


def test_biquadratic_asset_comes_back_exactly(tmp_path):
    """Known truth: a linear-colour PTM asset without residual *is* a biquadratic in display
    values, so the refit, written and read back, must reproduce it at any light up to the 8-bit
    coefficient quantisation."""
    a = make_asset(H=30, W=40, model="ptm", M=0, colorspace="linear", seed=20, dirs=SMALL_DOME)
    export_ptm(a, tmp_path / "t.ptm")
    ptm = read_ptm(tmp_path / "t.ptm")
    worst = max(grey_rms(ptm_render(ptm, light), render.render_display(a, np.asarray(light, float)))
                for light in NEW_LIGHTS + [a.light_dirs[7]])
    assert worst < 1.0, worst


def test_file_holds_the_float_refit_of_the_asset(tmp_path, diffuse_asset):
    a = diffuse_asset
    info = export_ptm(a, tmp_path / "x.ptm")
    ptm = read_ptm(tmp_path / "x.ptm")
    H, W = a.shape
    assert (ptm["height"], ptm["width"]) == (H, W) == (info["height"], info["width"])
    coef, dirs = fit_ptm(a)
    for light in [dirs[0], dirs[12], *NEW_LIGHTS]:
        flt = np.clip(np.rint(coef.astype(np.float64) @ _basis(light)), 0, 255)
        ref = render.render_display(a, np.asarray(light, dtype=np.float64))
        from_file = ptm_render(ptm, light)
        # only the 8-bit coefficients separate the file from the float refit
        assert grey_rms(from_file, flt) < 1.0
        # so the file is as close to the asset as the best biquadratic is (in sRGB values, a
        # Lambertian dome with grazing lights is 7-16 grey levels from any biquadratic: the
        # PTM baseline's own limit, not the writer's)
        assert abs(grey_rms(from_file, ref) - grey_rms(flt, ref)) < 0.6


def test_orientation_bottom_row_first(tmp_path):
    """A painting bright at the top and dark at the bottom must not come back upside down."""
    a = make_asset(H=24, W=30, model="diffuse", M=0, seed=22, dirs=SMALL_DOME)
    kd = a.params["kd"]
    kd[:] = np.linspace(0.9, 0.02, a.shape[0])[:, None, None]
    export_ptm(a, tmp_path / "g.ptm")
    ptm = read_ptm(tmp_path / "g.ptm")
    img = ptm_render(ptm, [0, 0, 1])
    coef, _ = fit_ptm(a)
    assert grey_rms(img, np.clip(np.rint(coef.astype(np.float64) @ _basis([0, 0, 1])), 0, 255)) < 1.0
    assert img[0].mean() > img[-1].mean() + 100  # top row (row 0) is the bright one
    # the raw file: the first pixel of the green block is the bottom-left pixel of the image
    raw = (tmp_path / "g.ptm").read_bytes()
    body = raw[len(raw) - 3 * 24 * 30 * 6:]
    first_green = np.frombuffer(body, np.uint8)[24 * 30 * 6: 24 * 30 * 6 + 6]
    a5 = (first_green[5] - ptm["bias"][5]) * ptm["scale"][5]
    assert abs(a5 - ptm["coef"][-1, 0, 1, 5]) < 1e-9


def test_grey_asset_writes_three_equal_channels(tmp_path):
    a = make_asset(H=10, W=12, model="diffuse", C=1, colorspace="linear", M=0, seed=23, dirs=SMALL_DOME)
    export_ptm(a, tmp_path / "g.ptm")
    c = read_ptm(tmp_path / "g.ptm")["coef"]
    np.testing.assert_array_equal(c[..., 0, :], c[..., 1, :])
    np.testing.assert_array_equal(c[..., 0, :], c[..., 2, :])


def test_catalog_export_ptm_command(tmp_path, diffuse_asset):
    pytest.importorskip("catalog.api")
    from catalog.api import Catalog
    from catalog.cli import main

    home = tmp_path / "home"
    with Catalog(home) as cat:
        cat.write_asset("wc", diffuse_asset, {"settings": {"model": "diffuse"}, "settings_hash": "h",
                                              "capture_revision": None,
                                              "metrics": {"fit_rms": 1.0, "bytes_per_pixel": 3.0,
                                                          "fit_seconds": 0.1}})
    out = tmp_path / "wc.ptm"
    r = CliRunner().invoke(main, ["export", "wc", "--format", "ptm", "-o", str(out), "--home", str(home)])
    assert r.exit_code == 0, r.output
    ptm = read_ptm(out)
    coef, _ = fit_ptm(diffuse_asset)
    flt = np.clip(np.rint(coef.astype(np.float64) @ _basis([0.3, 0.2, 0.93])), 0, 255)
    assert grey_rms(ptm_render(ptm, [0.3, 0.2, 0.93]), flt) < 1.0


def test_arc_rig_exports_the_minimum_norm_fit(tmp_path):
    from tests.test_web_helpers import arc_dirs

    a = make_asset(H=12, W=16, model="diffuse", rig="arc", M=0, seed=24, dirs=arc_dirs(n=15, step_deg=6))
    export_ptm(a, tmp_path / "arc.ptm")
    ptm = read_ptm(tmp_path / "arc.ptm")
    coef, dirs = fit_ptm(a)
    for k in (0, 4, 7, 10, 14):
        light = dirs[k]
        flt = np.clip(np.rint(coef.astype(np.float64) @ _basis(light)), 0, 255)
        assert grey_rms(ptm_render(ptm, light), flt) < 1.0
        if 4 <= k <= 10:
            # within 25 degrees of the axis the quadratic in lu follows the asset along the arc
            assert grey_rms(ptm_render(ptm, light), render.render_display(a, light.astype(float))) < 4.0


def test_too_few_lights_is_an_input_error(tmp_path):
    from paintlight.errors import InputError

    a = make_asset(H=6, W=6, model="diffuse", M=0)
    a.light_dirs = a.light_dirs[:5]
    with pytest.raises(InputError, match="at least 6 lights"):
        export_ptm(a, tmp_path / "x.ptm")
