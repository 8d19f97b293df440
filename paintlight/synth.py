"""Synthetic multi-light captures of paintings with known ground truth.

Three kinds, each deterministic given its seed:

* :func:`make_oil`: impasto brush strokes, colourful paint, varnish of varying gloss with matte
  patches; lit from an arc of 43 lights 2.5 degrees apart in the x-z plane, given as positions in
  millimetres (the paper's rig).
* :func:`make_watercolour`: washes on textured paper, no specular at all, low relief; lit from a
  small dome of light positions.
* :func:`make_dome`: a tempera panel with a gilded region (coloured, strong specular); lit from
  unit directions on four rings.

The physical model (:func:`render_truth`) is the one every test and benchmark compares against:

.. math::

    I_k(x) = v_k(x) \\left[ k_d(x) \\max(N \\cdot L_k, 0)
             + k_s(x) \\max(N \\cdot H_k, 0)^{n(x)} [N \\cdot L_k > 0] \\right] + \\epsilon,
    \\qquad H_k = \\frac{L_k + V}{\\lVert L_k + V \\rVert}

clipped at 1 (the sensor's saturation), where :math:`v_k` is the cast-shadow visibility of the
height field and :math:`\\epsilon` Gaussian noise. ``truth["kd"]`` and ``truth["ks"]`` include the
exposure, so ``render_truth(truth, lights)`` reproduces the noiseless, unclipped images exactly.

Coordinates: x right, y up, z toward the camera; the painting lies in z = 0 with its centre at the
origin; pixel (row, col) is at ``x = ((col + 0.5) / W - 0.5) * width_mm``,
``y = (0.5 - (row + 0.5) / H) * height_mm`` (as ``paintlight.geometry.pixel_positions_mm``). Pixels
are square: ``height_mm = width_mm * H / W``. Point lights have no distance fall-off.

Pure numpy/scipy: no files, nothing printed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import RectBivariateSpline
from scipy.ndimage import gaussian_filter

__all__ = [
    "SynthCapture",
    "make_oil",
    "make_watercolour",
    "make_dome",
    "make_collection",
    "render_truth",
    "arc_positions",
    "dome_directions",
    "dome_positions",
    "render_sphere",
    "make_sphere_capture",
    "large_params",
    "render_window",
]


@dataclass
class SynthCapture:
    """One synthetic capture and its ground truth.

    Attributes
    ----------
    id : str
        Folder name in a collection: ``"oil"``, ``"watercolour"``, ``"dome"``.
    images : ndarray, float32, (K, H, W, 3)
        Linear intensity in [0, 1], clipped at 1.0 (saturated).
    lights : ndarray, float64, (K, 3)
        Unit directions, or positions in mm (``light_kind``).
    light_kind : str
        ``"directions"`` or ``"positions"``.
    width_mm, height_mm : float
    camera_mm : tuple or None
        None: camera far away on the z axis (V = (0, 0, 1)).
    metadata : dict
        ``title``, ``artist``, ``year``, ``medium``.
    truth : dict of str to ndarray
        ``kd`` (H, W, 3), ``ks`` (H, W, 3), ``shininess`` (H, W), ``normal`` (H, W, 3) unit,
        ``height`` (H, W) mm, ``shadowed`` (K, H, W) bool (cast shadows), ``saturated``
        (K, H, W, 3) bool, ``pixel_mm`` () and ``exposure`` () scalars.
    file_format : str
        How ``workflow synth`` writes it: ``"png8"``, ``"tiff16"``, ``"jpeg"`` or ``"exr"``.
    """

    id: str
    images: np.ndarray
    lights: np.ndarray
    light_kind: str
    width_mm: float
    height_mm: float
    camera_mm: tuple | None
    metadata: dict
    truth: dict[str, np.ndarray] = field(repr=False)
    file_format: str = "png8"

    @property
    def n_lights(self) -> int:
        return int(self.lights.shape[0])

    def light_dirs_nominal(self) -> np.ndarray:
        """Unit directions ``(K, 3)`` from the painting's centre."""
        return (self.lights / np.linalg.norm(self.lights, axis=1, keepdims=True)).astype(np.float32)


# ------------------------------------------------------------------------------------------- lights


def arc_positions(n_lights: int = 43, spread_deg: float = 52.5, radius_mm: float = 1000.0) -> np.ndarray:
    """Light positions on an arc in the x-z plane, ``n_lights`` evenly from -spread to +spread.

    The default is the paper's rig: 43 lights 2.5 degrees apart, +-52.5 degrees from the axis.
    Returns ``(K, 3)`` mm: ``(R sin a, 0, R cos a)``.
    """
    a = np.deg2rad(np.linspace(-spread_deg, spread_deg, int(n_lights)))
    return np.stack([radius_mm * np.sin(a), np.zeros_like(a), radius_mm * np.cos(a)], axis=1)


def dome_directions(n_lights: int = 48, spread_deg: float = 75.0, n_rings: int = 4) -> np.ndarray:
    """Unit directions on ``n_rings`` rings of a dome, from elevation ``90 - spread_deg`` to 75 deg.

    Lights per ring are proportional to the ring's circumference (cos elevation); successive rings
    are rotated by half a step so that no two rings share an azimuth.
    """
    top = max(75.0, 90.0 - spread_deg)
    elev = (
        np.deg2rad(np.linspace(90.0 - spread_deg, top, n_rings))
        if n_rings > 1
        else np.deg2rad([90.0 - spread_deg])
    )
    w = np.cos(elev)
    raw = w / w.sum() * n_lights
    counts = np.floor(raw).astype(int)
    for i in np.argsort(raw - counts)[::-1][: int(n_lights - counts.sum())]:
        counts[i] += 1
    dirs = []
    for i, (e, c) in enumerate(zip(elev, counts, strict=True)):
        if c == 0:
            continue
        az = 2 * np.pi * (np.arange(c) + 0.5 * (i % 2)) / c
        dirs.append(np.stack([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.full(c, np.sin(e))], axis=1))
    return np.concatenate(dirs, axis=0)


def dome_positions(n_lights=36, spread_deg=65.0, radius_mm=900.0, n_rings=3) -> np.ndarray:
    """Light positions (mm) on a dome of radius ``radius_mm`` centred on the painting."""
    return radius_mm * dome_directions(n_lights, spread_deg, n_rings)


# --------------------------------------------------------------------------------- random fields


def _rng(seed: int, *tag: int) -> np.random.Generator:
    # One independent stream per component: changing one component's draws never shifts another's.
    return np.random.default_rng([int(seed), *tag])


def _lowfreq(rng, H: int, W: int, cells: int = 6) -> np.ndarray:
    """Smooth random field in [0, 1] (rank-normalised), features about ``W / cells`` wide.

    Drawn on a coarse grid and interpolated with a bicubic spline, so the picture is the same at
    any resolution and costs O(H W).
    """
    gx = cells + 4
    gy = max(4, int(round(cells * H / W)) + 4)
    g = rng.standard_normal((gy, gx))
    spline = RectBivariateSpline(np.linspace(0, 1, gy), np.linspace(0, 1, gx), g, kx=3, ky=3)
    # Evaluate on the grid's interior (0.15-0.85): the spline's edges are less random.
    f = spline((np.arange(H) + 0.5) / H * 0.7 + 0.15, (np.arange(W) + 0.5) / W * 0.7 + 0.15)
    lo, hi = np.percentile(f, [1, 99])
    return np.clip((f - lo) / max(hi - lo, 1e-12), 0, 1).astype(np.float32)


def _voronoi_labels(rng, H: int, W: int, n_cells: int) -> np.ndarray:
    """Integer patch labels (H, W) of a Voronoi partition with ``n_cells`` random sites."""
    from scipy.spatial import cKDTree

    s = max(1, max(H, W) // 512)  # label at reduced resolution for big images, then upsample
    h, w = -(-H // s), -(-W // s)
    sites = rng.random((n_cells, 2)) * [h, w]
    yy, xx = np.mgrid[0:h, 0:w]
    _, lab = cKDTree(sites).query(np.stack([yy.ravel() + 0.5, xx.ravel() + 0.5], axis=1))
    lab = lab.reshape(h, w)
    return np.repeat(np.repeat(lab, s, axis=0), s, axis=1)[:H, :W]


def _patches(rng, H, W, n_cells, palette) -> np.ndarray:
    """Colour patches (H, W, 3): each Voronoi cell painted one palette colour, brightness jittered."""
    colours = palette[rng.integers(len(palette), size=n_cells)] * rng.uniform(0.8, 1.2, (n_cells, 1))
    return colours.astype(np.float32)[_voronoi_labels(rng, H, W, n_cells)]


def _strokes(rng, H, W, n, *, length, width, amp, palette=None, kd=None, curl=0.3, bristle=0.25):
    """Add ``n`` brush strokes to a height field (and their paint to ``kd`` if given).

    Each stroke is an elongated bump along a random direction ``theta``: in stroke coordinates
    (u along, v across, bent by ``curl``),

    .. math:: h = a \\, e^{-(u/l)^4} e^{-(v/w)^2} \\left(1 + b \\cos(2 \\pi v / 0.6 w)\\right)
              (1.2 - 0.4 u / l)

    a flat-topped ridge with bristle grooves, thicker where the brush landed. Strokes are summed
    (paint on paint). Only the stroke's bounding box is computed (a loop over strokes, never over
    pixels). ``length``, ``width`` are fractions of the image width ranges ``(lo, hi)``; ``amp``
    is in mm.
    """
    h = np.zeros((H, W), np.float32)
    for _ in range(n):
        cy, cx = rng.random() * H, rng.random() * W
        th = rng.random() * np.pi
        l = max(rng.uniform(*length) * W, 2.0)
        w = max(rng.uniform(*width) * W, 1.0)
        a = rng.uniform(*amp)
        bend = rng.uniform(-curl, curl)
        colour = palette[rng.integers(len(palette))] * rng.uniform(0.8, 1.15) if palette is not None else None
        R = l * 1.3 + 3 * w
        r0, r1 = int(max(0, cy - R)), int(min(H, cy + R + 1))
        c0, c1 = int(max(0, cx - R)), int(min(W, cx + R + 1))
        if r1 <= r0 or c1 <= c0:
            continue
        yy = (np.arange(r0, r1) + 0.5 - cy)[:, None]
        xx = (np.arange(c0, c1) + 0.5 - cx)[None, :]
        u = xx * np.cos(th) + yy * np.sin(th)
        v = -xx * np.sin(th) + yy * np.cos(th) - bend * u * u / l
        env = np.exp(-((u / l) ** 4)) * np.exp(-((v / w) ** 2))
        prof = env * (1 + bristle * np.cos(2 * np.pi * v / (0.6 * w))) * np.clip(1.2 - 0.4 * u / l, 0.4, 1.6)
        h[r0:r1, c0:c1] += (a * prof).astype(np.float32)
        if kd is not None:
            alpha = (0.85 * np.clip(env, 0, 1))[..., None]
            kd[r0:r1, c0:c1] = kd[r0:r1, c0:c1] * (1 - alpha) + np.clip(colour, 0, 1) * alpha
    return h


def _normals(height_mm: np.ndarray, pixel_mm: float) -> np.ndarray:
    """Unit normals of the height field: ``N = (-dh/dx, -dh/dy, 1) / |.|`` with y up."""
    dh_drow, dh_dcol = np.gradient(height_mm.astype(np.float64), pixel_mm)
    # rows go down the image while y goes up: dh/dy = -dh/drow.
    n = np.stack([-dh_dcol, dh_drow, np.ones_like(dh_dcol)], axis=-1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def _gild(rng, kd, ks, shin, frac, H, W):
    """Gold leaf over a fraction ``frac`` of the area: almost no diffuse, strong gold specular."""
    if frac <= 0:
        return np.zeros((H, W), bool)
    f = _lowfreq(rng, H, W, cells=4)
    mask = f >= np.quantile(f, 1 - frac)
    gold = np.array([0.95, 0.72, 0.32], np.float32)
    kd[mask] = 0.03 * gold
    ks[mask] = 0.85 * gold
    shin[mask] = 40.0 + 60.0 * _lowfreq(rng, H, W, cells=10)[mask]
    return mask


# ---------------------------------------------------------------------------------------- render


def _pixel_xy(H: int, W: int, pixel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    x = ((np.arange(W) + 0.5) / W - 0.5) * (W * pixel_mm)
    y = (0.5 - (np.arange(H) + 0.5) / H) * (H * pixel_mm)
    return x[None, :], y[:, None]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _light_field(light, light_kind, H, W, pixel_mm) -> np.ndarray:
    """Per-pixel unit light direction ``(H, W, 3)`` (paper eq. 1 for positions)."""
    light = np.asarray(light, np.float64)
    if light_kind == "directions":
        return np.broadcast_to(_unit(light).astype(np.float32), (H, W, 3))
    x, y = _pixel_xy(H, W, pixel_mm)
    d = np.stack(np.broadcast_arrays(light[0] - x, light[1] - y, np.full((1, 1), light[2])), axis=-1)
    return _unit(d).astype(np.float32)


def _cast_shadow(height_mm: np.ndarray, pixel_mm: float, L: np.ndarray, n_steps: int = 32) -> np.ndarray:
    """Cast-shadow mask ``(H, W)`` bool of a height field under one light (per-pixel ``L``).

    Horizon test: march from every pixel toward the light along the light's image-plane
    direction (taken at the centre). At horizontal distance ``t`` the ray to the light has risen
    ``t tan(e)``, with ``tan(e) = L_z / |L_xy|`` per pixel; the pixel is shadowed if some sample
    ``h(x + t d) > h(x) + t tan(e)``. Steps are whole-pixel offsets, so each step is one shifted
    copy of the height field (vectorised; a loop over at most ``n_steps`` steps). The march stops
    at the distance ``(max h - min h) / tan(e_min)`` beyond which nothing can occlude.
    """
    H, W = height_mm.shape
    c = L[H // 2, W // 2]
    m = float(np.hypot(c[0], c[1]))
    relief = float(height_mm.max() - height_mm.min())
    if m < 1e-6 or relief <= 0:
        return np.zeros((H, W), bool)
    dcol, drow = c[0] / m, -c[1] / m
    tan_e = L[..., 2] / np.maximum(np.hypot(L[..., 0], L[..., 1]), 1e-9)
    reach = min(relief / (max(float(tan_e.min()), 1e-3) * pixel_mm), float(max(H, W)))
    if reach < 0.5:
        return np.zeros((H, W), bool)
    offsets = []
    for s in np.linspace(1.0, max(reach, 1.0), int(min(n_steps, np.ceil(reach)))):
        o = (int(round(s * drow)), int(round(s * dcol)))
        if o != (0, 0) and o not in offsets:
            offsets.append(o)
    shadow = np.zeros((H, W), bool)
    eps = 1e-5 * relief
    for dr, dc in offsets:
        occ = np.full((H, W), -np.inf, np.float32)
        rs, rd = (slice(dr, H), slice(0, H - dr)) if dr >= 0 else (slice(0, H + dr), slice(-dr, H))
        cs, cd = (slice(dc, W), slice(0, W - dc)) if dc >= 0 else (slice(0, W + dc), slice(-dc, W))
        occ[rd, cd] = height_mm[rs, cs]
        dist = np.hypot(dr, dc) * pixel_mm
        shadow |= occ > height_mm + dist * tan_e + eps
    return shadow


def render_truth(
    truth, lights, V=None, shadows=True, light_kind="directions", camera_mm=None, return_shadow=False
):
    """The physical ground-truth renderer: noiseless, unclipped linear images.

    Parameters
    ----------
    truth : dict
        At least ``kd``, ``ks`` (H, W, 3), ``shininess``, ``height`` (H, W), ``normal``
        (H, W, 3) and ``pixel_mm`` (scalar).
    lights : array_like, (K, 3)
        Unit directions (``light_kind="directions"``) or positions in mm (``"positions"``).
    V : array_like (3,), optional
        Distant view direction; default (0, 0, 1). Ignored when ``camera_mm`` is given.
    shadows : bool
        Apply cast shadows from the height field.
    camera_mm : array_like (3,), optional
        A camera at a finite position: per-pixel view directions.
    return_shadow : bool
        Also return the cast-shadow masks.

    Returns
    -------
    images : ndarray, float32, (K, H, W, 3)
    shadowed : ndarray, bool, (K, H, W)
        Only with ``return_shadow=True``.

    Notes
    -----
    :math:`I = v [k_d\\, d(N, L, V) + k_s\\, s(N, L, V)]` with cast-shadow visibility :math:`v`;
    :func:`_shade` gives the diffuse term :math:`d` and the specular lobe :math:`s` for the
    truth's ``specular`` (``"blinn"`` or ``"ggx"``) and ``diffuse_roughness``.
    """
    N = truth["normal"]
    hgt, px = truth["height"], float(truth["pixel_mm"])
    H, W = hgt.shape
    lights = np.asarray(lights, np.float64).reshape(-1, 3)
    if camera_mm is not None:
        x, y = _pixel_xy(H, W, px)
        cam = np.asarray(camera_mm, np.float64)
        Vf = _unit(np.stack(np.broadcast_arrays(cam[0] - x, cam[1] - y, np.full((1, 1), cam[2])), axis=-1))
    else:
        Vf = _unit(np.asarray((0, 0, 1) if V is None else V, np.float64))
    Vf = np.asarray(Vf, np.float32)
    out = np.empty((len(lights), H, W, 3), np.float32)
    shad = np.zeros((len(lights), H, W), bool)
    for k, light in enumerate(lights):
        L = _light_field(light, light_kind, H, W, px)
        img = _shade(truth, N, L, Vf)
        if shadows:
            shad[k] = _cast_shadow(hgt, px, L)
            img[shad[k]] = 0.0
        out[k] = img
    return (out, shad) if return_shadow else out


def _shade(truth: dict, N: np.ndarray, L: np.ndarray, V: np.ndarray) -> np.ndarray:
    r"""One light's noiseless image ``(H, W, 3)`` before shadows: diffuse plus specular.

    Notes
    -----
    With :math:`H = (L + V) / \lVert L + V\rVert`:

    - ``specular = "blinn"`` (default): :math:`s = \max(N \cdot H, 0)^n [N \cdot L > 0]`, the
      lobe paintlight's paper model fits.
    - ``specular = "ggx"``: a microfacet lobe that is *not* the fitted model: the GGX distribution
      with :math:`\alpha = \sqrt{2 / (n + 2)}` (the Blinn-Phong equivalent width), Smith
      shadowing-masking :math:`G_1(x) = 2x / (x + \sqrt{\alpha^2 + (1 - \alpha^2) x^2})` and
      Schlick's Fresnel with :math:`F_0 = 0.04`,
      :math:`s = \frac{D(N \cdot H)}{D(1)} G_1(N \cdot L) G_1(N \cdot V) \frac{F(L \cdot H)}{F_0}
      \frac{1}{4 N \cdot V}`, so that :math:`k_s` is about the lobe's peak at normal incidence and the
      tails are long and brighten at grazing angles.
    - ``diffuse_roughness`` :math:`\sigma > 0` (radians): Oren-Nayar diffuse,
      :math:`d = N \cdot L\, (A + B \max(0, \cos(\phi_i - \phi_r)) \sin a \tan b)`,
      :math:`A = 1 - 0.5\sigma^2 / (\sigma^2 + 0.33)`, :math:`B = 0.45 \sigma^2 / (\sigma^2 + 0.09)`,
      :math:`a = \max(\theta_i, \theta_r)`, :math:`b = \min(\theta_i, \theta_r)`; Lambert
      (:math:`d = \max(N \cdot L, 0)`) when 0.
    """
    kd, ks, n = truth["kd"], truth["ks"], truth["shininess"]
    V = np.broadcast_to(V, N.shape)
    ndl = np.einsum("hwc,hwc->hw", N, L)
    ndv = np.clip(np.einsum("hwc,hwc->hw", N, V), 1e-3, 1.0)
    Hv = _unit(L + V)
    ndh = np.maximum(np.einsum("hwc,hwc->hw", N, Hv), 0.0)
    lit = ndl > 0
    if str(truth.get("specular", "blinn")) == "ggx":
        a2 = 2.0 / (n + 2.0)
        denom = ndh * ndh * (a2 - 1.0) + 1.0
        d_rel = (a2 * a2) / np.maximum(denom * denom, 1e-12)
        x = np.clip(ndl, 1e-4, 1.0)

        def g1(c):
            return 2.0 * c / (c + np.sqrt(a2 + (1.0 - a2) * c * c))

        ldh = np.clip(np.einsum("hwc,hwc->hw", L, Hv), 0.0, 1.0)
        f_rel = (0.04 + 0.96 * (1.0 - ldh) ** 5) / 0.04
        lobe = d_rel * g1(x) * g1(ndv) * f_rel / (4.0 * ndv)
        # a floor at grazing Fresnel: the lobe stays a lobe, not a glare over the whole painting
        lobe = np.where(lit, np.minimum(lobe, 4.0), 0.0)
    else:
        lobe = np.where(lit, ndh**n, 0.0)
    sigma = float(truth.get("diffuse_roughness", 0.0))
    if sigma > 0:
        s2 = sigma * sigma
        A = 1.0 - 0.5 * s2 / (s2 + 0.33)
        B = 0.45 * s2 / (s2 + 0.09)
        ti = np.arccos(np.clip(ndl, -1.0, 1.0))
        tr = np.arccos(ndv)
        pl = L - N * ndl[..., None]
        pv = V - N * ndv[..., None]
        cphi = np.einsum("hwc,hwc->hw", pl, pv) / np.maximum(
            np.linalg.norm(pl, axis=-1) * np.linalg.norm(pv, axis=-1), 1e-9)
        a, b = np.maximum(ti, tr), np.minimum(ti, tr)
        diffuse = np.maximum(ndl, 0.0) * (A + B * np.maximum(cphi, 0.0) * np.sin(a) * np.tan(b))
    else:
        diffuse = np.maximum(ndl, 0.0)
    return (kd * diffuse[..., None] + ks * lobe.astype(np.float32)[..., None]).astype(np.float32)


def _truth(kd, ks, shin, hgt, px: float) -> dict:
    """The truth maps of a Blinn-Phong painting with height field ``hgt`` (mm) at ``px`` mm/pixel."""
    return {
        "kd": kd,
        "ks": ks,
        "shininess": shin,
        "normal": _normals(hgt, px),
        "height": hgt,
        "pixel_mm": np.float64(px),
    }


def _finish(
    cid,
    seed,
    clean,
    shad,
    truth,
    lights,
    light_kind,
    width_mm,
    height_mm,
    *,
    saturate_fraction,
    exposure,
    noise,
    metadata,
    file_format,
) -> SynthCapture:
    """Calibrate the exposure, add noise, clip, and fold the exposure into the truth."""
    # Exposure: the level that saturates ``saturate_fraction`` of the samples (highlights), or
    # for a no-highlight capture, puts the brightest sample at 0.92 (nothing saturates).
    flat = clean.reshape(-1)
    step = max(1, flat.size // 2_000_000)
    sample = flat[::step]
    if saturate_fraction > 0:
        level = float(np.quantile(sample, 1.0 - saturate_fraction))
        base = 1.0 / max(level, 1e-6)
    else:
        base = 0.92 / max(float(sample.max()), 1e-6)
    gain = base * float(exposure)
    images = clean * np.float32(gain)
    if noise > 0:
        images += _rng(seed, 99).normal(0.0, noise, images.shape).astype(np.float32)
    np.clip(images, 0.0, 1.0, out=images)
    truth = dict(truth)
    truth["kd"] = (truth["kd"] * gain).astype(np.float32)
    truth["ks"] = (truth["ks"] * gain).astype(np.float32)
    truth["shadowed"] = shad
    truth["saturated"] = images >= 1.0
    truth["exposure"] = np.float64(gain)
    return SynthCapture(
        id=cid,
        images=images,
        lights=np.asarray(lights, np.float64),
        light_kind=light_kind,
        width_mm=float(width_mm),
        height_mm=float(height_mm),
        camera_mm=None,
        metadata=metadata,
        truth=truth,
        file_format=file_format,
    )


@dataclass(frozen=True)
class _Knobs:
    """The knobs every painting of :func:`make_oil`, :func:`make_watercolour`, :func:`make_dome` takes.

    One definition of their names and of the defaults they share; ``n_lights``, ``spread_deg``
    and ``metallic`` default per painting (:func:`_knobs`). Meanings: :func:`make_oil`.
    """

    n_lights: int
    spread_deg: float
    metallic: float
    noise: float = 0.003
    relief: float = 1.0
    exposure: float = 1.0
    specular: str = "blinn"
    diffuse_roughness: float = 0.0


def _knobs(maker: str, given: dict, **defaults) -> _Knobs:
    """The knobs passed to ``maker`` over the painting's ``defaults``; TypeError names an unknown one."""
    names = _Knobs.__dataclass_fields__
    for name in given:
        if name not in names:
            raise TypeError(f"{maker}() got an unexpected keyword argument {name!r}")
    return _Knobs(**{**defaults, **given})


def _lit_painting(
    cid, seed, knobs: _Knobs, kd, ks, shin, hgt, px, lights, light_kind, width_mm, *, gild_tag, title,
    medium, saturate_fraction, file_format,
) -> SynthCapture:
    """Gild, light and finish a painting's maps as capture ``cid``: the end every painting shares.

    ``kd``, ``ks`` (H, W, 3), ``shin`` (H, W) and the height field ``hgt`` (mm, at ``px`` mm per
    pixel) are the painting before gilding: :func:`_gild` covers ``knobs.metallic`` of it in gold
    leaf (its random field drawn from ``_rng(seed, gild_tag)``), in place. The truth (``kd``
    clipped to [0, 1]) is rendered at ``lights`` with cast shadows, ``knobs``' specular lobe and
    diffuse roughness, then finished by :func:`_finish` (exposure, noise, clipping).
    """
    H, W = hgt.shape
    _gild(_rng(seed, gild_tag), kd, ks, shin, knobs.metallic, H, W)
    truth = _truth(np.clip(kd, 0, 1), ks, shin, hgt, px)
    truth.update(specular=str(knobs.specular), diffuse_roughness=float(knobs.diffuse_roughness))
    clean, shad = render_truth(truth, lights, light_kind=light_kind, return_shadow=True)
    meta = {"title": title, "artist": "paintlight.synth", "year": 2026, "medium": medium}
    return _finish(
        cid, seed, clean, shad, truth, lights, light_kind, width_mm, H * px, metadata=meta,
        saturate_fraction=saturate_fraction, exposure=knobs.exposure, noise=knobs.noise,
        file_format=file_format,
    )


_OIL_PALETTE = np.array(
    [
        [0.05, 0.08, 0.38],  # ultramarine
        [0.62, 0.08, 0.04],  # vermilion
        [0.55, 0.36, 0.09],  # yellow ochre
        [0.05, 0.30, 0.20],  # viridian
        [0.82, 0.80, 0.74],  # lead white
        [0.18, 0.09, 0.04],  # burnt umber
        [0.78, 0.62, 0.30],  # naples yellow
        [0.60, 0.22, 0.30],  # rose madder
    ],
    np.float32,
)


def _check_size(width, height):
    if int(width) < 4 or int(height) < 4:
        raise ValueError(f"synthetic captures need at least 4 x 4 pixels, got {width} x {height}")
    return int(width), int(height)


def make_oil(width=384, height=288, seed=0, **knobs) -> SynthCapture:
    """An oil painting with impasto, lit from the paper's arc (positions in mm).

    The painting is 400 mm wide (height from the aspect ratio); the 43 lights lie on an arc of
    radius 1000 mm in the x-z plane, 2.5 degrees apart (``spread_deg`` = 52.5 either side).
    Colourful Voronoi patches overpainted by 300 strokes; varnish gloss (``ks``) varies smoothly
    with matte patches (``ks = 0``) over about 30 % of the area; shininess 20-200. The exposure
    is set so that about 2 % of the samples (the highlights) saturate, times ``exposure``.

    Parameters
    ----------
    width, height : int
        Pixels.
    seed : int
    **knobs
        Keyword only; the defaults shared by the three paintings are :class:`_Knobs`' (noise
        0.003, relief 1, exposure 1, specular ``"blinn"``, diffuse_roughness 0), and this one's
        are n_lights 43, spread_deg 52.5, metallic 0. An unknown name raises TypeError.
    noise : float
        Standard deviation of the Gaussian noise, linear units.
    relief : float
        Scales the height field (1.0: strokes 0.7-1.4 mm, piling up to ~3 mm; more relief, more cast shadow).
    exposure : float
        Multiplies the calibrated exposure (> 1 saturates more).
    n_lights, spread_deg : int, float
        The arc: number of lights, and the largest angle from the view axis.
    metallic : float
        Fraction of the area covered with gold leaf (coloured specular, no diffuse).
    specular : {"blinn", "ggx"}
        The specular lobe of the ground truth (:func:`_shade`): ``"ggx"`` renders a microfacet
        lobe that no paintlight model fits, for tests of which representation predicts better.
    diffuse_roughness : float
        Oren-Nayar roughness in radians (0: Lambert), also a reflectance no model here assumes.
    """
    k = _knobs("make_oil", knobs, n_lights=43, spread_deg=52.5, metallic=0.0)
    W, H = _check_size(width, height)
    width_mm = 400.0
    px = width_mm / W
    kd = (
        _patches(_rng(seed, 1), H, W, 24, _OIL_PALETTE)
        * (0.75 + 0.5 * _lowfreq(_rng(seed, 2), H, W, 5))[..., None]
    )
    kd = kd.astype(np.float32)
    amp = (0.5 * 0.0035 * width_mm, 1.0 * 0.0035 * width_mm)  # 0.7-1.4 mm per stroke
    hgt = _strokes(
        _rng(seed, 3),
        H,
        W,
        300,
        length=(0.03, 0.09),
        width=(0.006, 0.015),
        amp=amp,
        palette=_OIL_PALETTE,
        kd=kd,
    )
    # Paint piles up, but a thick layer levels out: soft ceiling at 3 mm, then the relief knob.
    hgt = (k.relief * 3.0 * np.tanh(hgt / 3.0)).astype(np.float32)
    hgt += (k.relief * 0.02 * 0.0025 * width_mm) * gaussian_filter(
        _rng(seed, 4).standard_normal((H, W)), 0.8
    ).astype(np.float32)
    gloss = _lowfreq(_rng(seed, 5), H, W, 6)
    ksg = np.where(gloss < 0.3, 0.0, 0.05 + 0.25 * (gloss - 0.3) / 0.7).astype(np.float32)
    ks = np.repeat(ksg[..., None], 3, axis=-1)
    shin = (20.0 + 180.0 * _lowfreq(_rng(seed, 6), H, W, 4)).astype(np.float32)
    lights = arc_positions(k.n_lights, k.spread_deg, 1000.0)
    return _lit_painting(
        "oil", seed, k, kd, ks, shin, hgt, px, lights, "positions", width_mm, gild_tag=7,
        title="Synthetic oil study with impasto", medium="oil", saturate_fraction=0.02, file_format="png8",
    )


def make_watercolour(width=384, height=288, seed=0, **knobs) -> SynthCapture:
    """A watercolour: transparent washes on cold-pressed paper; no specular (``ks = 0``).

    The paper is 300 mm wide; the relief is the paper's tooth (fine texture) and cockling (slow
    waves), a few tenths of a millimetre. Colour is subtractive: ``kd = paper * exp(-sum c_i d_i)``
    over five washes with soft edges. Lights: positions on a 900 mm dome (three rings).
    Nothing saturates at the default exposure. Knobs as :func:`make_oil` (here n_lights 36,
    spread_deg 65, metallic 0).
    """
    k = _knobs("make_watercolour", knobs, n_lights=36, spread_deg=65.0, metallic=0.0)
    W, H = _check_size(width, height)
    width_mm = 300.0
    px = width_mm / W
    paper = np.array([0.86, 0.84, 0.78], np.float32)
    absorb = np.zeros((H, W, 3), np.float32)
    pig = np.array(
        [[0.2, 0.9, 1.6], [1.5, 0.6, 0.2], [0.3, 1.2, 0.3], [0.2, 0.5, 1.0], [0.9, 1.2, 1.5]], np.float32
    )
    for i, c in enumerate(pig):
        f = _lowfreq(_rng(seed, 10 + i), H, W, 4)
        d = np.clip((f - 0.55) / 0.2, 0, 1)
        absorb += (0.6 * d * (0.5 + 0.5 * f))[..., None] * c
    kd = (paper * np.exp(-absorb)).astype(np.float32)
    tooth = gaussian_filter(_rng(seed, 20).standard_normal((H, W)), 1.0)
    tooth /= max(float(tooth.std()), 1e-12)
    # Tooth: slopes about 0.1 whatever the pixel size; cockling: 0.4 mm waves across the sheet.
    hgt = k.relief * (0.1 * px * tooth + 0.4 * _lowfreq(_rng(seed, 21), H, W, 3))
    hgt = hgt.astype(np.float32)
    ks = np.zeros((H, W, 3), np.float32)
    shin = np.ones((H, W), np.float32)
    lights = dome_positions(k.n_lights, k.spread_deg, 900.0, n_rings=3)
    return _lit_painting(
        "watercolour", seed, k, kd, ks, shin, hgt, px, lights, "positions", width_mm, gild_tag=22,
        title="Synthetic watercolour washes", medium="watercolour",
        saturate_fraction=0.0 if k.metallic <= 0 else 0.01, file_format="jpeg",
    )


def make_dome(width=384, height=288, seed=0, **knobs) -> SynthCapture:
    """A tempera panel with gold leaf, lit from a dome: unit directions on four rings.

    The panel is 500 mm wide. Egg tempera is laid in short hatching strokes of low relief with a
    satin sheen (``ks`` 0.03-0.1, shininess 10-40); ``metallic`` (default 15 %) of the area is
    gilded (``kd`` ~ 0, gold ``ks`` 0.85, shininess 40-100). Lights: 48 directions on rings at
    elevations 15, 35, 55 and 75 degrees. About 1.5 % of samples saturate. Knobs as
    :func:`make_oil` (here n_lights 48, spread_deg 75, metallic 0.15).
    """
    k = _knobs("make_dome", knobs, n_lights=48, spread_deg=75.0, metallic=0.15)
    W, H = _check_size(width, height)
    width_mm = 500.0
    px = width_mm / W
    kd = (
        _patches(_rng(seed, 30), H, W, 16, _OIL_PALETTE)
        * (0.8 + 0.4 * _lowfreq(_rng(seed, 31), H, W, 5))[..., None]
    )
    kd = kd.astype(np.float32)
    amp = (0.3 * k.relief * 0.002 * width_mm, 0.6 * k.relief * 0.002 * width_mm)
    hgt = _strokes(
        _rng(seed, 32),
        H,
        W,
        700,
        length=(0.015, 0.04),
        width=(0.004, 0.008),
        amp=amp,
        palette=_OIL_PALETTE,
        kd=kd,
        curl=0.1,
        bristle=0.1,
    )
    ksg = (0.03 + 0.07 * _lowfreq(_rng(seed, 33), H, W, 5)).astype(np.float32)
    ks = np.repeat(ksg[..., None], 3, axis=-1)
    shin = (10.0 + 30.0 * _lowfreq(_rng(seed, 34), H, W, 4)).astype(np.float32)
    lights = dome_directions(k.n_lights, k.spread_deg, 4)
    return _lit_painting(
        "dome", seed, k, kd, ks, shin, hgt, px, lights, "directions", width_mm, gild_tag=35,
        title="Synthetic gilded tempera panel", medium="tempera", saturate_fraction=0.015,
        file_format="tiff16",
    )


def make_collection(width=384, height=288, seed=0) -> list[SynthCapture]:
    """The sample collection: ``[make_oil, make_watercolour, make_dome]`` at one size and seed."""
    return [
        make_oil(width, height, seed),
        make_watercolour(width, height, seed),
        make_dome(width, height, seed),
    ]


# ------------------------------------------------------------------------------ calibration spheres


def render_sphere(
    lights,
    light_kind: str,
    circle: tuple[float, float, float],
    image_hw: tuple[int, int],
    *,
    kd: float,
    ks: float,
    shininess: float,
    width_mm: float | None = None,
    supersample: int = 4,
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """A sphere seen by a distant camera, lit by each light: shading and coverage of its window.

    Parameters
    ----------
    lights : array_like, (K, 3)
        Unit directions, or positions in mm (``light_kind="positions"``: then ``width_mm``).
    circle : (x, y, r)
        The silhouette in pixels (pixel centres at integer coordinates, x = column).
    image_hw : (H, W)
        The whole image's size (the window is clipped to it).
    kd, ks, shininess : float
        Grey Lambert albedo, Blinn-Phong strength and exponent, in the image's final units.
    width_mm : float, optional
        The width the image covers; for positions the sphere's centre is at the painting-plane
        point under its image centre and at its radius above the plane (resting on it).
    supersample : int
        Sub-pixel samples per axis: the silhouette and the highlight are area-averaged.

    Returns
    -------
    shading : ndarray, float32, (K, h, w)
        The sphere's radiance averaged over each pixel's inside part (0 where no sample is inside).
    coverage : ndarray, float32, (h, w)
        Fraction of each pixel the sphere covers.
    origin : (row0, col0)
        The window's top-left pixel.

    Notes
    -----
    ``I = kd max(N.L, 0) + ks max(N.H, 0)^n [N.L > 0]``, ``H = (L + V) / |L + V|``,
    ``V = (0, 0, 1)``, with the normal ``N`` of :mod:`paintlight.sphere`. No inter-reflection,
    no shadow of the sphere on the painting.
    """
    H, W = image_hw
    cx, cy, r = (float(v) for v in circle)
    r0, r1 = max(int(np.floor(cy - r)) - 1, 0), min(int(np.ceil(cy + r)) + 2, H)
    c0, c1 = max(int(np.floor(cx - r)) - 1, 0), min(int(np.ceil(cx + r)) + 2, W)
    s = int(supersample)
    sub = (np.arange(s) + 0.5) / s - 0.5
    yy = (np.arange(r0, r1)[:, None] + sub[None, :]).ravel()
    xx = (np.arange(c0, c1)[:, None] + sub[None, :]).ravel()
    u = (xx[None, :] - cx) / r
    v = -(yy[:, None] - cy) / r
    u, v = np.broadcast_arrays(u, v)
    rho2 = u * u + v * v
    inside = rho2 < 1.0
    h, w = r1 - r0, c1 - c0
    # which output pixel each inside sample falls in
    pix = np.arange(h)[:, None, None, None] * w + np.arange(w)[None, None, :, None]
    pix = np.broadcast_to(pix, (h, s, w, s)).reshape(h * s, w * s)[inside]
    counts = np.bincount(pix, minlength=h * w).astype(np.float64)
    cover = (counts / (s * s)).reshape(h, w).astype(np.float32)
    N = np.stack([u[inside], v[inside], np.sqrt(1 - rho2[inside])], axis=-1)
    lights = np.asarray(lights, np.float64).reshape(-1, 3)
    shading = np.zeros((len(lights), h, w), np.float32)
    if light_kind == "positions":
        if width_mm is None:
            raise ValueError("lights as positions need width_mm")
        px = float(width_mm) / W
        centre = np.array([((cx + 0.5) / W - 0.5) * width_mm, (0.5 - (cy + 0.5) / H) * (H * px), r * px])
        P = centre + (r * px) * N
    V = np.array([0.0, 0.0, 1.0])
    for k, light in enumerate(lights):
        if light_kind == "positions":
            L = _unit(light - P)
            ndl = np.einsum("ic,ic->i", N, L)
            ndh = np.maximum(np.einsum("ic,ic->i", N, _unit(L + V)), 0.0)
        else:
            Lk = _unit(np.asarray(light, np.float64))
            ndl = N @ Lk
            ndh = np.maximum(N @ _unit(Lk + V), 0.0)
        val = kd * np.maximum(ndl, 0) + ks * np.where(ndl > 0, ndh**shininess, 0.0)
        shading[k] = (np.bincount(pix, weights=val, minlength=h * w) / np.maximum(counts, 1)).reshape(h, w)
    return shading, cover, (r0, c0)


def make_sphere_capture(
    width=480,
    height=360,
    seed=0,
    *,
    sphere_px=150.0,
    light_kind="directions",
    n_spheres=None,
    matte=True,
    noise=0.003,
    n_lights=36,
    spread_deg=70.0,
    sphere_ks=4.0,
    sphere_shininess=600.0,
) -> SynthCapture:
    """A handheld-flash capture: the tempera panel with calibration spheres in its corners.

    A glossy black sphere (``kd`` 0.015, Blinn-Phong ``ks`` ``sphere_ks``, exponent
    ``sphere_shininess``: the core of its highlight saturates, as a flash's does) sits in the
    top-left corner, a second one in the top-right when ``n_spheres`` is 2 (the default for
    ``light_kind="positions"``: a near light needs two), and a matte white one (``kd`` 0.75,
    0.6 times as wide) in the bottom-left when ``matte``. ``sphere_px`` is the glossy spheres' diameter.

    Lights: ``n_lights`` dome directions (:func:`dome_directions`, elevations from
    ``90 - spread_deg``), or positions on a 900 mm dome centred on the panel.

    ``truth`` adds ``spheres`` (S, 3) ``(x, y, r)`` of the glossy spheres, ``matte_sphere`` (3,)
    (NaN without one) and ``sphere_mask`` (H, W) bool: every pixel a sphere touches, dilated by
    two pixels. The painting's truth maps are unchanged (under the spheres they describe the
    hidden painting). Written as JPEG by ``workflow synth``, as handheld captures are.
    """
    W, H = _check_size(width, height)
    n_spheres = (2 if light_kind == "positions" else 1) if n_spheres is None else int(n_spheres)
    base = make_dome(W, H, seed, noise=0.0, n_lights=n_lights, spread_deg=spread_deg)
    truth = dict(base.truth)
    if light_kind == "positions":
        lights = dome_positions(n_lights, spread_deg, 900.0, 4)
    elif light_kind == "directions":
        lights = base.lights
    else:
        raise ValueError(f"light_kind must be 'directions' or 'positions', got {light_kind!r}")
    clean, shad = render_truth(truth, lights, light_kind=light_kind, return_shadow=True)
    r = float(sphere_px) / 2.0
    margin = 0.15 * r + 6.0
    if 2 * (2 * r + margin) > min(W, H) + 2 * r:
        raise ValueError(f"spheres of {sphere_px} px do not fit in {W} x {H}")
    rng = _rng(seed, 60)
    glossy = [(margin + r + rng.uniform(0, 3), margin + r + rng.uniform(0, 3), r)]
    if n_spheres >= 2:
        glossy.append((W - 1 - margin - r - rng.uniform(0, 3), margin + r + rng.uniform(0, 3), r))
    if n_spheres > 2:
        raise ValueError("at most two glossy spheres")
    spheres = [(c, dict(kd=0.015, ks=float(sphere_ks), shininess=float(sphere_shininess))) for c in glossy]
    matte_c = (margin + 0.6 * r, H - 1 - margin - 0.6 * r, 0.6 * r)
    if matte:
        if np.hypot(matte_c[0] - glossy[0][0], matte_c[1] - glossy[0][1]) < 1.6 * r + 4:
            raise ValueError(f"the matte sphere does not fit below the glossy one in {W} x {H}")
        spheres.append((matte_c, dict(kd=0.75, ks=0.0, shininess=1.0)))
    mask = np.zeros((H, W), bool)
    for circle, mat in spheres:
        shading, cover, (r0, c0) = render_sphere(
            lights, light_kind, circle, (H, W), width_mm=base.width_mm, **mat
        )
        h, w = cover.shape
        win = clean[:, r0 : r0 + h, c0 : c0 + w, :]
        win *= (1.0 - cover)[None, :, :, None]
        win += (cover[None] * shading)[..., None]
        mask[r0 : r0 + h, c0 : c0 + w] |= cover > 0
    mask = _dilate(mask, 2)
    images = clean
    if noise > 0:
        images += _rng(seed, 61).normal(0.0, noise, images.shape).astype(np.float32)
    np.clip(images, 0.0, 1.0, out=images)
    truth["saturated"] = images >= 1.0
    truth["shadowed"] = shad
    truth["spheres"] = np.array(glossy, np.float64)
    truth["matte_sphere"] = np.array(matte_c if matte else (np.nan,) * 3, np.float64)
    truth["sphere_mask"] = mask
    meta = dict(base.metadata, title="Synthetic tempera panel with calibration spheres")
    return SynthCapture(
        id="spheres",
        images=images,
        lights=np.asarray(lights, np.float64),
        light_kind=light_kind,
        width_mm=base.width_mm,
        height_mm=base.height_mm,
        camera_mm=None,
        metadata=meta,
        truth=truth,
        file_format="jpeg",
    )


def _dilate(mask: np.ndarray, pixels: int) -> np.ndarray:
    """``mask`` grown by ``pixels`` (square neighbourhood)."""
    from scipy.ndimage import binary_dilation

    return binary_dilation(mask, iterations=int(pixels))
# ------------------------------------------------------------------------------ any size, by window
#: feature scale of :func:`large_params` in pixels: brush ridges repeat about every 2 pi * 40 px
LARGE_SCALE_PX = 40.0
#: pixels per patch of one paint colour in :func:`large_params`
LARGE_PATCH_PX = 320


def _large_height(rows: np.ndarray, cols: np.ndarray, seed: int) -> np.ndarray:
    # A height field (in units of the relief) that is a closed-form function of the pixel position:
    # wavy ridges whose direction drifts, like dragged brush strokes, plus a finer texture.
    ph = 0.7 * seed
    X, Y = cols / LARGE_SCALE_PX, rows / LARGE_SCALE_PX
    ridges = np.sin(X + 0.9 * np.sin(0.21 * Y + ph) + 0.3 * Y) * np.cos(0.17 * X - 0.5 * Y + ph)
    texture = 0.25 * np.sin(3.1 * X + 1.7 * ph) * np.sin(2.7 * Y - ph)
    return ridges + texture


def _hash01(a: np.ndarray, b: np.ndarray, seed: int, salt: int) -> np.ndarray:
    # a deterministic value in [0, 1) per integer cell (a, b): the same in every tile
    h = (a.astype(np.uint64) * np.uint64(73856093)) ^ (b.astype(np.uint64) * np.uint64(19349663))
    h ^= np.uint64((seed * 83492791 + salt * 2654435761) & 0xFFFFFFFF)
    h = (h ^ (h >> np.uint64(13))) * np.uint64(1274126177)
    return ((h >> np.uint64(8)) & np.uint64(0xFFFF)).astype(np.float64) / 65536.0


def large_params(r0: int, r1: int, c0: int, c1: int, seed: int = 0, relief: float = 0.6) -> dict:
    r"""Ground truth of pixels ``[r0:r1, c0:c1]`` of a synthetic painting of any size.

    Every value is a closed-form function of the global pixel position (and ``seed``), so a
    painting of 100 megapixels is generated window by window, in any tiling, with the same pixels,
    and its truth can be recomputed for any window instead of being stored.

    Parameters
    ----------
    r0, r1, c0, c1 : int
        The window (rows ``r0:r1``, columns ``c0:c1``).
    seed : int
    relief : float
        Height scale: the normal is :math:`N \propto (-\text{relief}\,\partial_x h,\;
        \text{relief}\,\partial_{row} h,\; 1)` (rows grow downwards, y upwards), with the
        derivatives of the height field :math:`h` taken by central differences of the closed form.

    Returns
    -------
    dict
        ``kd`` (h, w, 3) in [0.04, 0.75], ``ks`` (h, w, 3) grey in [0.02, 0.35], ``shininess``
        (h, w) in [10, 120], ``normal`` (h, w, 3) unit, all float32. Colours change by patches of
        ``LARGE_PATCH_PX`` pixels (one paint each, from a hash of the patch), gloss by patch too.
    """
    rows = np.arange(r0, r1, dtype=np.float64)[:, None] + 0.5
    cols = np.arange(c0, c1, dtype=np.float64)[None, :] + 0.5
    rows, cols = np.broadcast_arrays(rows, cols)
    dx = _large_height(rows, cols + 0.5, seed) - _large_height(rows, cols - 0.5, seed)
    dr = _large_height(rows + 0.5, cols, seed) - _large_height(rows - 0.5, cols, seed)
    n = np.stack([-relief * dx, relief * dr, np.ones_like(dx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    pa = np.floor(rows / LARGE_PATCH_PX).astype(np.int64)
    pb = np.floor(cols / LARGE_PATCH_PX).astype(np.int64)
    hue = [_hash01(pa, pb, seed, s) for s in range(3)]
    shade = 0.85 + 0.15 * np.sin(cols / 97.0 + rows / 131.0)
    kd = np.stack([0.04 + 0.71 * h * shade for h in hue], axis=-1)
    gloss = _hash01(pa, pb, seed, 7)
    ks = np.repeat((0.02 + 0.33 * gloss)[..., None], 3, axis=-1)
    shin = 10.0 + 110.0 * _hash01(pa, pb, seed, 11)
    return {
        "kd": kd.astype(np.float32),
        "ks": ks.astype(np.float32),
        "shininess": shin.astype(np.float32),
        "normal": n.astype(np.float32),
    }


def render_window(params: dict, lights: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    r"""Render :func:`large_params` maps under unit directions ``lights (K, 3)``, seen from far away.

    .. math:: I_k = \min\big(e\,[k_d \max(N \cdot L_k, 0) + k_s \max(N \cdot H_k, 0)^n
              [N \cdot L_k > 0]],\ 1\big), \qquad H_k = \frac{L_k + V}{\lVert L_k + V \rVert},
              \ V = (0, 0, 1)

    (the model of :func:`render_truth`, without cast shadows or noise: each window is rendered on
    its own). Returns ``(K, h, w, 3)`` float32, clipped at 1 (saturated).
    """
    L = _unit(np.asarray(lights, dtype=np.float64)).astype(np.float32)
    half = L + np.array([0.0, 0.0, 1.0], np.float32)
    # a light straight behind the painting has no half vector; it lights nothing (N.L <= 0) anyway
    Hv = half / np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-12)
    N = params["normal"]
    ndl = np.einsum("hwc,kc->khw", N, L)
    ndh = np.maximum(np.einsum("hwc,kc->khw", N, Hv), 0.0)
    lobe = np.where(ndl > 0, ndh ** params["shininess"][None], 0.0)
    img = params["kd"][None] * np.maximum(ndl, 0.0)[..., None] + params["ks"][None] * lobe[..., None]
    return np.minimum(np.float32(exposure) * img, 1.0).astype(np.float32)
