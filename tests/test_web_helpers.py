"""Hand-built assets for the web viewer and PTM tests, and the bundle's encoding checked in numpy.

The assets have known maps (smooth fields plus per-pixel texture), so a render of the bundle's
decoded planes can be compared with ``paintlight.render`` directly.
"""

from __future__ import annotations

import numpy as np
import pytest

from catalog import bundle
from paintlight.asset import Asset, QuantizedPlanes
from paintlight.color import encode


def publish_via_catalog(home, asset, runner):
    """Write ``asset`` into the catalog at ``home`` as ``oil`` v1 (fit_rms 1.0), then run
    ``catalog publish oil`` with ``runner`` (a click ``CliRunner``); returns the bundle folder."""
    from catalog.api import Catalog
    from catalog.cli import main

    with Catalog(home) as cat:
        cat.write_asset("oil", asset, {"settings": {"model": "paper"}, "settings_hash": "h",
                                       "capture_revision": None,
                                       "metrics": {"fit_rms": 1.0, "bytes_per_pixel": 3.0,
                                                   "fit_seconds": 0.1}})
    r = runner.invoke(main, ["publish", "oil", "--home", str(home)])
    assert r.exit_code == 0, r.output
    return home / "published" / "oil"


def dome_dirs(rings=((15, 6), (35, 10), (55, 14), (72, 12))) -> np.ndarray:
    out = [[0.0, 0.0, 1.0]]
    for j, (polar, n) in enumerate(rings):
        for i in range(n):
            a = 2 * np.pi * (i + 0.5 * j) / n
            t = np.deg2rad(polar)
            out.append([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])
    return np.asarray(out, dtype=np.float32)


def arc_dirs(n=43, step_deg=2.5, axis=(1.0, 0.0)) -> np.ndarray:
    ang = np.deg2rad((np.arange(n) - (n - 1) / 2) * step_deg * 1.4)
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.stack([np.sin(ang) * u[0], np.sin(ang) * u[1], np.cos(ang)], axis=1).astype(np.float32)


def make_asset(
    H=48,
    W=64,
    *,
    model="paper",
    rig="dome",
    C=3,
    M=4,
    coeff_bits=8,
    colorspace="srgb",
    light_kind="directions",
    camera=False,
    seed=0,
    dirs=None,
) -> Asset:
    """A synthetic asset with every feature the viewer must reproduce."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    u, v = xx / max(W - 1, 1), yy / max(H - 1, 1)
    if dirs is None:
        dirs = dome_dirs() if rig == "dome" else arc_dirs()
    K = dirs.shape[0]
    params: dict[str, np.ndarray] = {}
    if model in ("paper", "diffuse", "auto"):
        base = np.stack([0.15 + 0.6 * u, 0.1 + 0.5 * v, 0.4 - 0.3 * u * v], axis=-1)[..., :C]
        kd = np.clip(base + 0.08 * rng.standard_normal((H, W, C)), 0.005, 0.95).astype(np.float32)
        if C == 1:
            kd = kd[..., :1]
        ks = np.clip(0.25 + 0.2 * rng.standard_normal((H, W, C)), 0, 0.8).astype(np.float32)
        tilt = np.deg2rad(25) * np.sqrt(rng.random((H, W)))
        az = 2 * np.pi * rng.random((H, W))
        if rig == "arc":
            az = np.where(rng.random((H, W)) < 0.5, 0.0, np.pi)
        normal = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], -1)
        shin = (5 + 120 * rng.random((H, W))).astype(np.float32)
        lobe = rng.integers(0, 3, (H, W)).astype(np.uint8)
        # as real fits have: a few sharp lobes with a huge specular colour whose peak falls
        # between the lights (a linear 16-bit scale set by these would erase every other ks)
        sharp = rng.random((H, W)) < 0.01
        ks[sharp] = 5e4  # below float16 max: catalog.store keeps maps as float16
        shin[sharp] = 500.0
        if model == "diffuse":
            ks[:] = 0
            lobe[:] = 0
        params = {"kd": kd, "ks": ks * (lobe > 0)[..., None], "normal": normal.astype(np.float32),
                  "shininess": shin, "lobe": lobe}
    else:
        J = {"ptm": 6, "hsh2": 4, "hsh3": 9}[model]
        coef = 0.05 * rng.standard_normal((H, W, J, C)).astype(np.float32)
        coef[..., -1 if model == "ptm" else 0, :] += 0.5 if model == "ptm" else 1.2
        params = {"coef": coef}
    mean = (0.01 * rng.standard_normal((K, C))).astype(np.float32)
    basis = (0.05 * rng.standard_normal((M, K, C))).astype(np.float32)
    coeffs = None
    if M:
        c = rng.standard_normal((H, W, M)).astype(np.float32) * (0.6 ** np.arange(M))
        if coeff_bits:
            full = 2**coeff_bits - 1
            lo, hi = c.min(axis=(0, 1)), c.max(axis=(0, 1))
            scale = ((hi - lo) / full).astype(np.float32)
            q = np.rint((c - lo) / scale).astype(np.uint8 if coeff_bits == 8 else np.uint16)
            coeffs = QuantizedPlanes(q=q, scale=scale, bias=lo.astype(np.float32))
        else:
            coeffs = c
    positions = None
    width_mm = height_mm = None
    if light_kind == "positions":
        positions = (dirs * 600.0).astype(np.float32)
        width_mm, height_mm = 400.0, 300.0
    elif camera:
        width_mm, height_mm = 400.0, 300.0
    return Asset(
        model=model, params=params, light_dirs=dirs, light_kind=light_kind,
        light_positions_mm=positions, rig=rig, width_mm=width_mm, height_mm=height_mm,
        camera_mm=np.array([10.0, -5.0, 900.0], np.float32) if camera else None,
        colorspace=colorspace, residual_mean=mean if M else np.zeros((0, C), np.float32),
        residual_basis=basis if M else np.zeros((0, K, C), np.float32), coeffs=coeffs,
        metadata={"title": f"Test {model} {rig}", "artist": "Nobody", "year": 2026},
    )


def grey_rms(a_u8: np.ndarray, b_u8: np.ndarray) -> float:
    d = a_u8.astype(np.float64) - b_u8.astype(np.float64)
    return float(np.sqrt(np.mean(d * d)))


# ----------------------------------------------------------------------------- encoding tests


@pytest.mark.parametrize("transfer,bits", [("linear", 8), ("linear", 16), ("srgb", 8), ("srgb", 16)])
def test_channel_roundtrip_is_within_half_a_step(transfer, bits):
    rng = np.random.default_rng(1)
    v = rng.random((40, 30, 1)).astype(np.float32) * 0.8 + 0.1
    ch = bundle.Channel("x", "x", (), bits, transfer, 0.9, 0.0 if transfer == "srgb" else 0.1)
    ch.bytes = tuple(range(bits // 8))
    back = bundle.decode_bytes(bundle.encode_bytes(v, [ch]), [ch])
    full = 2**bits - 1
    if transfer == "linear":
        step = ch.scale / full
        assert np.max(np.abs(back - v)) <= 0.5 * step * 1.001
    else:
        # half a step in the sRGB-encoded domain
        t = encode(v / ch.scale, "srgb")
        tb = encode(back / ch.scale, "srgb")
        assert np.max(np.abs(tb - t)) <= 0.5 / full + 1e-6
    # and not exact: the quantisation is real (a test that cannot fail would be useless)
    assert np.max(np.abs(back - v)) > 0


def test_residual_coefficients_are_stored_losslessly():
    a = make_asset(M=5, coeff_bits=16)
    chans = bundle.plan_channels(a)
    res = [c for c in chans if c.param == "res"]
    assert [c.bits for c in res] == [16] * 5
    vals = bundle._level0_values(a, chans)
    back = bundle.decode_bytes(bundle.encode_bytes(vals, chans), chans)
    idx = [chans.index(c) for c in res]
    np.testing.assert_allclose(back[..., idx], a.coefficient_array(), rtol=0, atol=2e-6)


@pytest.mark.parametrize("kw", [dict(), dict(rig="arc", light_kind="positions"), dict(model="ptm"),
                                dict(model="hsh3"), dict(colorspace="linear", C=1)])
def test_bundle_quantisation_costs_under_half_a_grey_level(kw, tmp_path):
    """Rendering the decoded level-0 planes with paintlight.render vs the original asset."""
    render = pytest.importorskip("paintlight.render")
    a = make_asset(**kw)
    d = decoded_asset(a, tmp_path / "b")
    worst = 0.0
    for light in ([0.3, 0.2, 0.93], [-0.5, 0.1, 0.86], [0.0, 0.0, 1.0]):
        L = np.asarray(light) * (600 if a.light_kind == "positions" else 1)
        worst = max(worst, grey_rms(render.render_display(a, L), render.render_display(d, L)))
    assert worst < 0.5, worst


def test_pyramid_levels_halve_until_one_tile():
    assert bundle.level_shapes(1000, 3000, 512) == [(1000, 3000), (500, 1500), (250, 750), (125, 375)]
    assert bundle.level_shapes(100, 50, 512) == [(100, 50)]
    v = np.arange(5 * 3, dtype=np.float32).reshape(5, 3, 1)
    r = bundle._reduce2(v)
    assert r.shape == (3, 2, 1)
    # odd sizes: the last row / column is repeated, so its mean is itself
    assert r[2, 1, 0] == v[4, 2, 0]
    assert r[0, 0, 0] == np.mean(v[:2, :2, 0])


def read_level(out, man, lvl) -> np.ndarray:
    """Reassemble one level's byte planes from the bundle's tile scripts."""
    import base64
    import io
    import re

    from PIL import Image

    info, T, L = man["levels"][lvl], man["tile"], man["n_layers"]
    planes = np.zeros((info["height"], info["width"], L * 3), np.uint8)
    for r in range(info["rows"]):
        for c in range(info["cols"]):
            text = (out / "tiles" / str(lvl) / f"{r}_{c}.js").read_text()
            pattern = r'paintlightTile\("(\d+)/(\d+)_(\d+)","data:image/png;base64,([A-Za-z0-9+/=]+)"\);\n'
            m = re.fullmatch(pattern, text)
            assert m and m.group(1, 2, 3) == (str(lvl), str(r), str(c))
            img = np.asarray(Image.open(io.BytesIO(base64.b64decode(m.group(4)))).convert("RGB"))
            h = img.shape[0] // L
            tile = img.reshape(L, h, img.shape[1], 3).transpose(1, 2, 0, 3).reshape(h, img.shape[1], L * 3)
            planes[r * T:r * T + h, c * T:c * T + img.shape[1]] = tile
    return planes[..., : man["n_bytes"]]


def decoded_asset(asset: Asset, out, precision: str = "standard") -> Asset:
    """A copy of ``asset`` whose maps are what the browser decodes from a written bundle's level 0.

    The bundle is written into ``out`` (``bundle.write_bundle``) and its tile scripts read back
    (:func:`read_level`), so rendering the copy with ``paintlight.render`` shows the cost of the
    bundle's quantisation alone, on the bytes the viewer receives.
    """
    from dataclasses import replace

    man = bundle.write_bundle(asset, out, asset_id="decoded", precision=precision)
    chans = bundle.plan_channels(asset, precision)
    vals = bundle.decode_bytes(read_level(out, man, 0), chans)
    params = {k: np.array(v, dtype=np.float32) for k, v in asset.params.items()}
    for i, ch in enumerate(chans):
        if ch.param in ("res", "planes"):  # stored integers, published exactly
            continue
        params[ch.param][(slice(None), slice(None), *ch.index)] = vals[..., i]
    if "planes" in asset.params:
        params["planes"] = np.array(asset.params["planes"])
    if "normal" in params and bundle.asset_family(asset) == "paper":
        n = params["normal"]
        n[..., 2] = np.sqrt(np.maximum(0.0, 1.0 - n[..., 0] ** 2 - n[..., 1] ** 2))
    if "lobe" in params:
        params["lobe"] = params["lobe"].astype(asset.params["lobe"].dtype)
    coeffs = asset.coeffs
    if asset.n_components and not isinstance(asset.coeffs, QuantizedPlanes):
        ri = [i for i, c in enumerate(chans) if c.param == "res"]
        coeffs = vals[..., ri]
    return replace(asset, params=params, coeffs=coeffs)


def test_streamed_pyramid_equals_the_whole_map_pyramid(tmp_path):
    """Tiles are written band by band; every level must equal the reduction of the whole map,
    on sizes that no tile divides (odd rows and columns at every level)."""
    a = make_asset(H=37, W=53, M=3, seed=5)
    out = tmp_path / "b"
    man = bundle.write_bundle(a, out, asset_id="b", tile=16)
    chans = bundle.plan_channels(a)
    assert [(lv["height"], lv["width"]) for lv in man["levels"]] == [(37, 53), (19, 27), (10, 14)]
    values = bundle._level0_values(a, chans)
    for lvl in range(len(man["levels"])):
        if lvl:
            values = bundle._next_level(values, chans)
        np.testing.assert_array_equal(read_level(out, man, lvl), bundle.encode_bytes(values, chans))
