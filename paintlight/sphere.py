"""Light directions from a reflective sphere photographed beside the painting.

A glossy black sphere in the frame mirrors the light: in every photograph its specular highlight
sits where the sphere's normal bisects the light and the view. This module finds the sphere (a
dark disc in the photographs), fits its silhouette to a fraction of a pixel, finds
the highlight in each photograph and turns it into a light direction; with two spheres it
triangulates a light *position* (a near light).

Coordinates. Image points are ``(x, y)`` = (column, row) in pixels with pixel centres at integer
coordinates (pixel ``[i, j]`` is at ``x = j, y = i``). Directions are x right, y up, z toward the
camera, as everywhere in paintlight. The camera is taken to be far away (orthographic), so the
sphere's silhouette is a circle of radius ``r`` and the view direction is ``V = (0, 0, 1)``.

The mirror relation. A point ``(x, y)`` on the sphere's image has the unit normal

.. math::

    N = \\left(\\frac{x - c_x}{r}, -\\frac{y - c_y}{r}, \\sqrt{1 - \\rho^2}\\right),
    \\qquad \\rho^2 = \\frac{(x - c_x)^2 + (y - c_y)^2}{r^2}

and the highlight is where ``N = (L + V) / |L + V|``, so ``L = 2 (N . V) N - V``.

Pure numpy/scipy: no files, nothing printed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

__all__ = [
    "Circle",
    "DiscCandidate",
    "Highlight",
    "find_dark_discs",
    "fit_circle",
    "refine_circle",
    "sphere_normals",
    "locate_highlight",
    "mirror_direction",
    "highlight_point_mm",
    "triangulate_lights",
]

VIEW = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Circle:
    """A sphere's silhouette: centre ``(x, y)`` and radius ``r`` in pixels."""

    x: float
    y: float
    r: float

    def shifted(self, dx: float, dy: float) -> Circle:
        return Circle(self.x + dx, self.y + dy, self.r)

    def scaled(self, s: float) -> Circle:
        """The same circle in an image resampled by ``s`` (pixel centres stay on integers:
        a block-averaged pixel ``j`` covers full-resolution centres ``s j .. s j + s - 1``)."""
        return Circle((self.x + 0.5) * s - 0.5, (self.y + 0.5) * s - 0.5, self.r * s)

    def as_list(self) -> list[float]:
        return [round(float(self.x), 3), round(float(self.y), 3), round(float(self.r), 3)]


@dataclass(frozen=True)
class DiscCandidate:
    """A dark, round region found by :func:`find_dark_discs`.

    Attributes
    ----------
    circle : Circle
    touches_edge : bool
        The circle reaches (within a pixel of) the frame edge: part of the silhouette is missing.
    inliers : float
        Fraction of the region's boundary within ``max(1, 0.04 r)`` pixels of the circle.
    arc_deg : float
        Angular extent of the boundary that agrees with the circle (360 for a whole disc).
    contrast : float
        Median just outside the circle minus median inside, in the image's units.
    """

    circle: Circle
    touches_edge: bool
    inliers: float
    arc_deg: float
    contrast: float


def fit_circle(x: np.ndarray, y: np.ndarray, iterations: int = 5) -> tuple[Circle, np.ndarray]:
    """Least-squares circle through points: algebraic start, then geometric Gauss-Newton.

    The algebraic (Kasa) fit solves ``x^2 + y^2 + D x + E y + F = 0`` linearly; the geometric
    refinement minimises ``sum (|p_i - c| - r)^2``, whose minimiser is unbiased for points
    scattered evenly about the true circle.

    Returns
    -------
    circle : Circle
    residuals : ndarray
        Signed distances ``|p_i - c| - r`` of the points from the fitted circle.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if x.size < 3:
        raise ValueError(f"a circle needs at least 3 points, got {x.size}")
    A = np.stack([x, y, np.ones_like(x)], axis=1)
    (D, E, F), *_ = np.linalg.lstsq(A, -(x * x + y * y), rcond=None)
    cx, cy = -D / 2, -E / 2
    r = np.sqrt(max(cx * cx + cy * cy - F, 1e-12))
    for _ in range(iterations):
        dx, dy = x - cx, y - cy
        d = np.maximum(np.hypot(dx, dy), 1e-12)
        res = d - r
        J = np.stack([-dx / d, -dy / d, -np.ones_like(d)], axis=1)
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        cx, cy, r = cx + step[0], cy + step[1], r + step[2]
        if np.max(np.abs(step)) < 1e-6:
            break
    return Circle(float(cx), float(cy), float(r)), np.hypot(x - cx, y - cy) - r


def _robust_circle(x, y, tol) -> tuple[Circle, np.ndarray]:
    """Circle fit that drops points farther than ``tol`` (pixels, or a callable of r) and refits."""
    keep = np.ones(x.size, bool)
    circle, res = fit_circle(x, y)
    for _ in range(4):
        t = tol(circle.r) if callable(tol) else tol
        new = np.abs(res) <= max(t, 3.0 * 1.4826 * np.median(np.abs(res[keep]))) if keep.any() else keep
        new &= np.abs(res) <= 4 * t
        if new.sum() < 3 or np.array_equal(new, keep):
            keep = new if new.sum() >= 3 else keep
            break
        keep = new
        circle, _ = fit_circle(x[keep], y[keep])
        res = np.hypot(x - circle.x, y - circle.y) - circle.r
    return circle, keep


def _arc_extent(angles: np.ndarray, bins: int = 72) -> float:
    """Degrees of the circle covered by points at these angles (in 5-degree bins)."""
    h, _ = np.histogram(np.mod(angles, 2 * np.pi), bins=bins, range=(0, 2 * np.pi))
    return 360.0 * np.count_nonzero(h) / bins


def find_dark_discs(
    image: np.ndarray,
    *,
    min_radius: float,
    max_radius: float | None = None,
    levels: int = 6,
) -> list[DiscCandidate]:
    """Dark round regions in an image: the silhouettes of glossy black spheres.

    Parameters
    ----------
    image : ndarray, (H, W)
        Brightness, best a per-pixel median or upper quartile of several photographs (the
        highlight moves from photograph to photograph, so it leaves the sphere dark).
    min_radius, max_radius : float
        Radius range in pixels (default maximum: half the shorter side).
    levels : int
        Number of darkness thresholds tried, from the 2nd to the 50th percentile of the image.

    Returns
    -------
    list of DiscCandidate
        Best first (most boundary on the circle, then largest contrast); at most one per sphere.

    Notes
    -----
    For each threshold ``t`` the pixels below ``t`` are split into connected regions; regions
    filling less than 45 % of their bounding box are passed over; each remaining region's holes
    are filled (a highlight or a reflection inside the sphere) and a circle is fitted
    robustly to its boundary pixels, ignoring those on the frame edge. A region is a disc when
    at least 60 % of its boundary lies on the circle and that part covers at least 240 degrees
    (a sphere beside a dark area of the painting merges with it, but keeps most of its outline).
    """
    img = np.asarray(image, np.float64)
    H, W = img.shape
    max_radius = float(max_radius or min(H, W) / 2)
    lo, hi = np.percentile(img, [2.0, 50.0])
    found: list[DiscCandidate] = []
    structure = np.ones((3, 3), bool)
    for t in np.linspace(lo, hi, levels + 1)[1:]:
        dark = ndimage.binary_opening(img < t, structure=structure)
        labels, n = ndimage.label(dark)
        if n == 0:
            continue
        areas = np.bincount(labels.ravel())
        boxes = ndimage.find_objects(labels)
        for lab in np.nonzero(areas >= 0.5 * np.pi * min_radius**2)[0]:
            if lab == 0:
                continue
            sl = boxes[lab - 1]
            sl = tuple(
                slice(max(s.start - 1, 0), min(s.stop + 1, n_)) for s, n_ in zip(sl, (H, W), strict=True)
            )
            region = ndimage.binary_fill_holes(labels[sl] == lab)
            # a disc fills pi/4 of its box (a disc cut by the frame about as much); a stroke or a
            # tangle of dark paint far less: not worth a circle fit
            if region.sum() < 0.45 * region.size:
                continue
            edge = region & ~ndimage.binary_erosion(region, structure=structure, border_value=1)
            ry, rx = np.nonzero(edge)
            ry, rx = ry + sl[0].start, rx + sl[1].start
            inner = (rx > 0) & (rx < W - 1) & (ry > 0) & (ry < H - 1)
            rx, ry = rx[inner].astype(float), ry[inner].astype(float)
            if rx.size < 12:
                continue
            circle, keep = _robust_circle(rx, ry, lambda r: max(1.0, 0.04 * r))
            if not (min_radius <= circle.r <= max_radius):
                continue
            frac = float(keep.mean())
            arc = _arc_extent(np.arctan2(ry[keep] - circle.y, rx[keep] - circle.x))
            if frac < 0.6 or arc < 240.0:
                continue
            touches = (
                circle.x - circle.r < 1.0
                or circle.y - circle.r < 1.0
                or circle.x + circle.r > W - 2.0
                or circle.y + circle.r > H - 2.0
            )
            contrast = _disc_contrast(img, circle)
            if contrast <= 0:
                continue
            found.append(DiscCandidate(circle, touches, frac, arc, contrast))
    # one candidate per sphere: keep the best of those whose centres agree
    found.sort(key=lambda c: (-round(c.inliers * c.arc_deg / 360.0, 2), -c.contrast))
    out: list[DiscCandidate] = []
    for c in found:
        if all(np.hypot(c.circle.x - o.circle.x, c.circle.y - o.circle.y) > 0.5 * o.circle.r for o in out):
            out.append(c)
    return out


def _disc_contrast(img: np.ndarray, c: Circle) -> float:
    H, W = img.shape
    y0, y1 = max(int(c.y - 1.3 * c.r), 0), min(int(c.y + 1.3 * c.r) + 2, H)
    x0, x1 = max(int(c.x - 1.3 * c.r), 0), min(int(c.x + 1.3 * c.r) + 2, W)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    d = np.hypot(xx - c.x, yy - c.y) / c.r
    inside, ring = img[y0:y1, x0:x1][d < 0.8], img[y0:y1, x0:x1][(d > 1.1) & (d < 1.3)]
    if inside.size == 0 or ring.size == 0:
        return 0.0
    return float(np.median(ring) - np.median(inside))


def refine_circle(image: np.ndarray, circle: Circle, *, n_rays: int = 720, passes: int = 3) -> Circle:
    """Sub-pixel silhouette: the steepest point of the edge along rays from the centre, then a fit.

    Parameters
    ----------
    image : ndarray, (H, W)
        Brightness around the sphere (e.g. a percentile of the photographs), the sphere dark.
    circle : Circle
        A starting circle within about 10 % of the radius, in ``image``'s pixel coordinates.

    Returns
    -------
    Circle

    Notes
    -----
    Along each of ``n_rays`` rays the brightness is sampled (bilinear) every 0.1 px from
    ``0.85 r`` to ``1.15 r``; the edge is the maximum of the radial derivative, located to a
    fraction of a sample by a parabola through the three samples around it. A blurred step's
    steepest point is its half-way point, so the estimate does not depend on the edge's
    sharpness. Rays whose edge is weak (under a quarter of the median edge strength: the sphere
    against an equally dark background) are dropped, then the circle is fitted robustly. Each
    pass recentres the rays on the last fit.
    """
    img = np.asarray(image, np.float64)
    c = circle
    theta = np.linspace(0.0, 2 * np.pi, n_rays, endpoint=False)
    cos, sin = np.cos(theta), np.sin(theta)
    for _ in range(passes):
        step = 0.1
        s = np.arange(0.85 * c.r, 1.15 * c.r + step, step)
        xs = c.x + cos[:, None] * s[None, :]
        ys = c.y + sin[:, None] * s[None, :]
        prof = ndimage.map_coordinates(img, [ys.ravel(), xs.ravel()], order=1, mode="nearest").reshape(
            xs.shape
        )
        # smooth over ~0.5 px before differentiating: JPEG and sensor noise
        grad = np.gradient(ndimage.gaussian_filter1d(prof, 5.0, axis=1), axis=1)
        i = np.clip(np.argmax(grad, axis=1), 1, s.size - 2)
        rows = np.arange(n_rays)
        g0, g1, g2 = grad[rows, i - 1], grad[rows, i], grad[rows, i + 1]
        denom = g0 - 2 * g1 + g2
        off = np.where(np.abs(denom) > 1e-12, 0.5 * (g0 - g2) / np.where(denom == 0, 1, denom), 0.0)
        rad = s[i] + np.clip(off, -1, 1) * step
        strong = g1 > 0.25 * np.median(g1)
        inside = (
            (xs[:, 0] > 0) & (xs[:, -1] < img.shape[1] - 1) & (ys[:, 0] > 0) & (ys[:, -1] < img.shape[0] - 1)
        )
        ok = strong & inside
        if ok.sum() < 12:
            break
        ex, ey = c.x + cos[ok] * rad[ok], c.y + sin[ok] * rad[ok]
        c, _ = _robust_circle(ex, ey, 0.5)
    return c


def sphere_normals(circle: Circle, shape: tuple[int, int], origin: tuple[int, int] = (0, 0)):
    """Unit normals of the sphere's visible half at every pixel of a window.

    Parameters
    ----------
    circle : Circle
        In full-image coordinates.
    shape : (h, w)
        The window's size.
    origin : (row0, col0)
        The window's top-left pixel in the full image.

    Returns
    -------
    normals : ndarray, float64, (h, w, 3)
        ``N`` of the module docstring (zero outside the silhouette).
    rho : ndarray, float64, (h, w)
        Distance from the centre in radii.
    """
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    u = (xx + origin[1] - circle.x) / circle.r
    v = -(yy + origin[0] - circle.y) / circle.r
    rho2 = u * u + v * v
    nz = np.sqrt(np.clip(1.0 - rho2, 0.0, None))
    n = np.stack([u, v, nz], axis=-1)
    n[rho2 >= 1.0] = 0.0
    return n, np.sqrt(rho2)


def mirror_direction(normal: np.ndarray, view: np.ndarray = VIEW) -> np.ndarray:
    """The light direction a mirror with this normal reflects toward ``view``: ``2 (N.V) N - V``.

    ``normal`` and ``view`` are unit vectors ``(..., 3)``; the result is unit length.
    """
    n = np.asarray(normal, np.float64)
    v = np.broadcast_to(np.asarray(view, np.float64), n.shape)
    L = 2.0 * np.sum(n * v, axis=-1, keepdims=True) * n - v
    return L / np.linalg.norm(L, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Highlight:
    """The specular highlight of one photograph on one sphere.

    Attributes
    ----------
    x, y : float
        Sub-pixel image position (full-image coordinates); NaN when missing.
    normal, direction : tuple of 3 floats
        The sphere's normal there and the light direction ``2 (N.V) N - V`` (NaN when missing).
    confidence : float
        In [0, 1]; see :func:`locate_highlight`.
    status : str
        ``"ok"``, ``"missing"``, ``"doubled"`` or ``"saturated"``.
    detail : str
        Why it is flagged, with the numbers ("" when ok).
    spread : float
        The highlight region's share of the sphere's disc: small for a mirror (a point light's
        image), large for a broad sheen (a flat gilded patch is not a sphere).
    """

    x: float
    y: float
    normal: tuple[float, float, float]
    direction: tuple[float, float, float]
    confidence: float
    status: str
    detail: str = ""
    spread: float = float("nan")

    @property
    def ok(self) -> bool:
        return self.status == "ok"


_NAN3 = (float("nan"),) * 3


def locate_highlight(
    image: np.ndarray,
    circle: Circle,
    origin: tuple[int, int] = (0, 0),
    *,
    saturation: float = 1.0,
    noise: float | None = None,
    max_saturated: float = 0.02,
    min_snr: float = 8.0,
) -> Highlight:
    """Find the specular highlight on a sphere in one photograph, to a fraction of a pixel.

    Parameters
    ----------
    image : ndarray, (h, w)
        Brightness of a window around the sphere (any monotone encoding: raw sRGB values do).
    circle : Circle
        The silhouette in full-image coordinates.
    origin : (row0, col0)
        The window's top-left pixel in the full image.
    saturation : float
        The clip level of ``image``'s values.
    noise : float, optional
        Noise standard deviation; default estimated from the sphere's dark pixels (MAD).
    max_saturated : float
        Largest saturated area, as a fraction of the sphere's disc, before the photograph is
        flagged ``"saturated"`` (a clipped blob that large hides where the peak is).
    min_snr : float
        Peak height above the sphere's background, in noise units, below which the highlight is
        ``"missing"``.

    Returns
    -------
    Highlight

    Notes
    -----
    Inside ``0.97 r`` (the limb is left out: the silhouette's edge is blurred) the background
    ``b`` is the median and the noise ``sigma`` the scaled MAD. The highlight is the connected
    region around the brightest pixel above ``t = b + max(0.25 (p - b), 6 sigma)``, ``p`` the
    peak. Its normal is the weighted mean of the sphere's normals over the region,

    .. math::

        \\hat N \\propto \\sum_i (I_i - t) \\, N_i / N_{z,i}

    where ``1 / N_z`` turns pixel area into solid angle on the sphere of normals. A lobe that is
    symmetric about the mirror normal (Phong, Blinn-Phong, a round flash, or any of them clipped
    at the sensor's level) has its solid-angle mean along that normal, and so does any monotone
    function of it: the estimate is unbiased where a centroid in the image is pulled toward the
    limb, where the sphere's image is foreshortened.

    Flags: ``missing`` when ``p - b < min_snr sigma``; ``doubled`` when another region, apart
    from the first, rises more than half as high; ``saturated`` when the clipped area exceeds
    ``max_saturated`` of the disc. Confidence is
    ``(1 - exp(-snr / 20)) (1 - second / first) / (1 + saturated_fraction / max_saturated)``:
    near 1 for a bright, single, compact highlight.
    """
    img = np.asarray(image, np.float64)
    normals, rho = sphere_normals(circle, img.shape, origin)
    disc = rho < 0.97
    vals = img[disc]
    if vals.size < 16:
        return Highlight(np.nan, np.nan, _NAN3, _NAN3, 0.0, "missing", "the sphere covers too few pixels")
    b = float(np.median(vals))
    sigma = float(noise) if noise is not None else 1.4826 * float(np.median(np.abs(vals - b)))
    sigma = max(sigma, 1e-3 * saturation)
    work = np.where(disc, img, -np.inf)
    peak_idx = np.unravel_index(int(np.argmax(work)), img.shape)
    p = float(img[peak_idx])
    snr = (p - b) / sigma
    if snr < min_snr:
        return Highlight(
            np.nan,
            np.nan,
            _NAN3,
            _NAN3,
            0.0,
            "missing",
            f"no highlight: the brightest point is {snr:.1f} noise levels above the sphere",
        )
    t = b + max(0.25 * (p - b), 6.0 * sigma)
    labels, n = ndimage.label(work > t)
    main = labels == labels[peak_idx]
    # a second highlight: a separate region (beyond JPEG ringing next to the first) rising more
    # than half way to the peak
    near = ndimage.binary_dilation(main, iterations=3)
    second = 0.0
    if n > 1:
        others = (labels > 0) & ~near
        if others.any():
            peaks = ndimage.maximum(work, labels, index=np.unique(labels[others]))
            second = float(np.max(peaks) - b) / (p - b)
    sat = disc & (img >= saturation * (1 - 1e-6))
    sat_frac = float(sat.sum()) / float(disc.sum())
    w = np.where(main, img - t, 0.0) / np.maximum(normals[..., 2], 0.05)
    m = np.einsum("hw,hwc->c", w, normals)
    N = m / np.linalg.norm(m)
    L = mirror_direction(N)
    x = circle.x + circle.r * N[0]
    y = circle.y - circle.r * N[1]
    conf = (1 - np.exp(-snr / 20.0)) * (1 - min(second, 1.0)) / (1 + sat_frac / max_saturated)
    status, detail = "ok", ""
    if second > 0.5:
        status, detail = "doubled", f"two highlights: a second one {100 * second:.0f} % as bright"
    elif sat_frac > max_saturated:
        status = "saturated"
        detail = f"saturated over {100 * sat_frac:.1f} % of the sphere (limit {100 * max_saturated:g} %)"
    return Highlight(
        float(x),
        float(y),
        tuple(float(v) for v in N),
        tuple(float(v) for v in L),
        float(conf),
        status,
        detail,
        float(main.sum()) / float(disc.sum()),
    )


def highlight_point_mm(
    circle: Circle,
    normal,
    height_px: int,
    width_px: int,
    width_mm: float,
    height_mm: float,
    z_mm: float | None = None,
) -> np.ndarray:
    """The 3-D point (mm) on the sphere where the highlight is.

    The sphere's centre is at the painting-plane position of its image centre (the same pixel
    to millimetre mapping as :func:`paintlight.geometry.pixel_positions_mm`) and at height
    ``z_mm`` above the painting plane (default its radius: a sphere resting on the plane).
    The point is ``C + R N`` with ``R`` the radius in mm.
    """
    R = circle.r * width_mm / width_px  # square pixels
    cx = ((circle.x + 0.5) / width_px - 0.5) * width_mm
    cy = (0.5 - (circle.y + 0.5) / height_px) * height_mm
    cz = R if z_mm is None else float(z_mm)
    return np.array([cx, cy, cz]) + R * np.asarray(normal, np.float64)


def triangulate_lights(points: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Near-light positions: the point closest to the rays from two or more spheres.

    Parameters
    ----------
    points : ndarray, (S, K, 3)
        Per sphere and light, the highlight's 3-D point (mm).
    directions : ndarray, (S, K, 3)
        The unit light directions there (toward the light).

    Returns
    -------
    positions : ndarray, (K, 3)
        ``X = argmin sum_s |(I - d_s d_s^T)(X - p_s)|^2``, solved in closed form:
        ``(sum_s P_s) X = sum_s P_s p_s`` with the projectors ``P_s = I - d_s d_s^T``.
    miss : ndarray, (K,)
        Root-mean-square distance of ``X`` from the rays (mm): how well they meet.

    Raises
    ------
    ValueError
        Fewer than two spheres, or rays that are parallel (the light is too far to place).
    """
    p = np.asarray(points, np.float64)
    d = np.asarray(directions, np.float64)
    if p.ndim != 3 or p.shape[0] < 2 or p.shape != d.shape:
        raise ValueError(f"need (S >= 2, K, 3) points and directions, got {p.shape} and {d.shape}")
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    P = np.eye(3)[None, None] - d[..., :, None] * d[..., None, :]  # (S, K, 3, 3)
    A = P.sum(axis=0)
    rhs = np.einsum("skij,skj->ki", P, p)
    cond = np.linalg.cond(A)
    if np.any(~np.isfinite(cond)) or np.any(cond > 1e8):
        raise ValueError("the rays from the spheres are parallel: the light is too far to place")
    X = np.linalg.solve(A, rhs[..., None])[..., 0]
    perp = np.einsum("skij,skj->ski", P, X[None] - p)
    miss = np.sqrt(np.mean(np.sum(perp**2, axis=-1), axis=0))
    return X, miss
