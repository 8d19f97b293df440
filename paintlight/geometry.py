"""Imaging geometry: per-pixel light and view directions (paper eq. 1) and the rig's shape.

Coordinates: the painting lies in the z = 0 plane with its centre at the origin, x to the right,
y up, z toward the camera; lengths in millimetres. Directions are unit vectors pointing from the
surface toward the light (or the camera).
"""

from __future__ import annotations

import numpy as np

from paintlight.errors import InputError

#: xy spread (ratio of the two principal extents of the lights' xy components) under which the
#: lights are taken to lie in one plane through the view axis: an "arc" rig.
ARC_TOLERANCE = 0.05


def _as_index(v, n: int) -> np.ndarray:
    if isinstance(v, slice):
        return np.arange(n)[v]
    if isinstance(v, range):
        return np.asarray(v)
    return np.asarray(v)


def pixel_positions_mm(
    rows, cols, height_px: int, width_px: int, width_mm: float, height_mm: float
) -> np.ndarray:
    """Positions ``P = (X, Y)`` in mm of pixel centres on the painting plane.

    Parameters
    ----------
    rows, cols : int arrays, ranges or slices
        Pixel indices (row 0 at the top). Arrays are broadcast against each other and flattened
        in C order, so ``rows[:, None], cols[None, :]`` gives a tile in row-major order. If either
        is a ``slice`` or ``range`` both are taken as the two axes of a grid (row-major).
    height_px, width_px : int
        Size of the whole image in pixels.
    width_mm, height_mm : float
        Size of the painted area the image covers.

    Returns
    -------
    ndarray, float64, (P, 2)
        ``X = ((col + 0.5) / width_px - 0.5) * width_mm``,
        ``Y = (0.5 - (row + 0.5) / height_px) * height_mm`` (y up, origin at the centre).
    """
    if not (height_px > 0 and width_px > 0):
        raise InputError(f"image size must be positive, got {height_px} x {width_px} pixels")
    if not (np.isfinite(width_mm) and np.isfinite(height_mm) and width_mm > 0 and height_mm > 0):
        raise InputError(f"painting size must be positive millimetres, got {width_mm} x {height_mm}")
    grid = isinstance(rows, (slice, range)) or isinstance(cols, (slice, range))
    r = _as_index(rows, height_px).astype(np.float64)
    c = _as_index(cols, width_px).astype(np.float64)
    if grid:
        r, c = np.meshgrid(r.ravel(), c.ravel(), indexing="ij")
    r, c = np.broadcast_arrays(r, c)
    x = ((c.ravel() + 0.5) / width_px - 0.5) * width_mm
    y = (0.5 - (r.ravel() + 0.5) / height_px) * height_mm
    return np.stack([x, y], axis=-1)


def _normalize(v: np.ndarray, what: str) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if not np.all(np.isfinite(v)) or np.any(n <= 1e-12):
        bad = np.argwhere(~(np.isfinite(n[..., 0]) & (n[..., 0] > 1e-12)))
        raise InputError(f"{what}: zero or non-finite vector at index {bad[0].tolist()}")
    return v / n


def light_directions(lights, light_kind: str, pixel_xy_mm=None) -> np.ndarray:
    """Unit light directions, for distant lights or from light positions (paper eq. 1).

    Parameters
    ----------
    lights : array (K, 3)
        Directions (any length; normalised here) when ``light_kind == "directions"``, or light
        positions ``L_w`` in mm when ``"positions"``.
    light_kind : {"directions", "positions"}
    pixel_xy_mm : array (P, 2), optional
        Pixel positions (from :func:`pixel_positions_mm`). Only used for positions.

    Returns
    -------
    ndarray, float32
        ``(K, 3)`` for directions, or for positions without ``pixel_xy_mm`` (directions from the
        painting's centre); ``(P, K, 3)`` for positions with ``pixel_xy_mm``:

        .. math:: \\mathbf{L} = (\\mathbf{L}_w - \\mathbf{P}) / \\lVert \\mathbf{L}_w - \\mathbf{P} \\rVert,
                  \\quad \\mathbf{P} = (X, Y, 0).
    """
    lw = np.asarray(lights, dtype=np.float64)
    if lw.ndim != 2 or lw.shape[1] != 3 or lw.shape[0] == 0:
        raise InputError(f"lights must be a (K, 3) array, got shape {lw.shape}")
    if light_kind == "directions":
        return _normalize(lw, "light direction").astype(np.float32)
    if light_kind != "positions":
        raise InputError(f"light_kind must be 'directions' or 'positions', got {light_kind!r}")
    if pixel_xy_mm is None:
        return _normalize(lw, "light position (same as the painting's centre)").astype(np.float32)
    return _directions_from_plane(lw, pixel_xy_mm, "light position (on the painting plane)")


def _directions_from_plane(points_mm: np.ndarray, pixel_xy_mm, what: str) -> np.ndarray:
    """Unit vectors ``(P, K, 3)`` float32 from the painting-plane points ``(x, y, 0)`` of the
    pixels ``pixel_xy_mm`` ``(P, 2)`` to ``points_mm`` ``(K, 3)``.

    Computed in float32 from the start: a tile's ``(P, K, 3)`` float64 temporaries and their
    norms cost more than fitting a linear model to it, and millimetre coordinates keep a
    relative precision of about 1e-7 in float32 (1e-7 rad in the direction).
    """
    p = np.asarray(pixel_xy_mm, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise InputError(f"pixel_xy_mm must be (P, 2), got shape {p.shape}")
    pts = points_mm.astype(np.float32)
    p32 = p.astype(np.float32)
    dx = pts[None, :, 0] - p32[:, 0:1]
    dy = pts[None, :, 1] - p32[:, 1:2]
    n2 = dx * dx + dy * dy + np.square(pts[:, 2])
    ok = np.isfinite(n2) & (n2 > np.float32(1e-24))
    if not ok.all():
        raise InputError(f"{what}: zero or non-finite vector at index {np.argwhere(~ok)[0].tolist()}")
    inv = np.float32(1.0) / np.sqrt(n2)
    d = np.empty(n2.shape + (3,), np.float32)
    np.multiply(dx, inv, out=d[..., 0])
    np.multiply(dy, inv, out=d[..., 1])
    np.multiply(pts[:, 2], inv, out=d[..., 2])
    return d


def view_directions(camera_mm, pixel_xy_mm=None) -> np.ndarray:
    """Unit view directions ``V = (C_w - P) / |C_w - P|`` (paper eq. 1).

    Parameters
    ----------
    camera_mm : array (3,) or None
        Camera centre in mm. ``None`` means far away on the z axis: ``V = (0, 0, 1)``.
    pixel_xy_mm : array (P, 2), optional

    Returns
    -------
    ndarray, float32: ``(3,)`` when ``camera_mm`` is None or ``pixel_xy_mm`` is None (from the
    centre), else ``(P, 3)``.
    """
    if camera_mm is None:
        return np.array([0.0, 0.0, 1.0], dtype=np.float32)
    c = np.asarray(camera_mm, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)) or c[2] <= 0:
        raise InputError(
            f"camera_mm must be [x, y, z] with z > 0 (in front of the painting), got {camera_mm}"
        )
    if pixel_xy_mm is None:
        return _normalize(c, "camera position").astype(np.float32)
    return _directions_from_plane(c[None, :], pixel_xy_mm, "camera position")[:, 0, :]


def arc_axis(light_dirs) -> np.ndarray:
    """Unit in-plane axis ``u = (ux, uy)`` of the lights' xy components (principal direction).

    For an arc rig the lights lie in the plane spanned by ``(ux, uy, 0)`` and the z axis; the
    paper's orientation angle ``xi`` tilts the normal within that plane:
    ``N = (sin(xi) ux, sin(xi) uy, cos(xi))``. The sign is fixed so that ``ux >= 0`` (``uy > 0``
    when ``ux == 0``).
    """
    d = np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3)
    xy = d[:, :2]
    s = xy.T @ xy
    w, v = np.linalg.eigh(s)
    u = v[:, np.argmax(w)]
    if u[0] < -1e-12 or (abs(u[0]) <= 1e-12 and u[1] < 0):
        u = -u
    if not np.all(np.isfinite(u)) or np.linalg.norm(u) < 0.5:
        u = np.array([1.0, 0.0])
    return u / np.linalg.norm(u)


def rig_kind(light_dirs) -> str:
    """``"arc"`` if all lights lie in one plane with the pixel (the paper's arc), else ``"dome"``.

    The test: the unit directions ``(K, 3)`` span only a plane through the origin, i.e. the ratio
    of the smallest to the largest singular value of the direction matrix is below
    :data:`ARC_TOLERANCE`. For per-pixel directions ``(P, K, 3)`` every pixel must pass (an arc of
    light positions seen from a pixel off the arc's plane is still a plane of directions, tilted
    through that pixel, so tiles anywhere on the painting agree).
    """
    d = np.asarray(light_dirs)
    if d.ndim == 2:
        d = d[None]
    if d.ndim != 3 or d.shape[-1] != 3:
        raise InputError(f"light directions must be (K, 3) or (P, K, 3), got shape {d.shape}")
    if d.shape[1] < 3:
        return "arc"
    # a few pixels suffice (the corners and the centre of a tile are the extremes); picked before
    # the conversion to float64, which of a whole tile's directions took longer than the test
    if d.shape[0] > 5:
        d = d[np.unique(np.linspace(0, d.shape[0] - 1, 5).astype(int))]
    d = d.astype(np.float64)
    s = np.linalg.svd(d, compute_uv=False)  # (P', 3)
    ratio = s[:, 2] / np.maximum(s[:, 0], 1e-300)
    return "arc" if np.all(ratio < ARC_TOLERANCE) else "dome"
