r"""Relighting an asset at any light: the model term plus the interpolated residual term.

.. math::
    I(x, l) = f(\theta(x), l) + \sum_k w_k(l) \Big( \mu_k + \sum_{m < M} c_m(x)\, u_{m,k} \Big)

``f`` is the asset's reflectance model (``paintlight.models.get_model(asset.model).evaluate``,
the one forward model) at the per-pixel light direction; the residual mean ``mu`` and basis
``u`` are known only at the K captured lights, so they are blended with weights
:math:`w_k(l)` from :func:`basis_weights`: one-hot at a captured light (rendering a captured light
gives back fit + residual), smooth in between, fading to zero away from the captured range (the
residual is not extrapolated: far from every captured light the model alone is drawn).

Rendering goes by blocks of rows so memory is bounded by ``chunk_pixels``, not by the painting.
"""

from __future__ import annotations

import numpy as np

from paintlight.asset import Asset, QuantizedPlanes
from paintlight.color import encode, to_uint8
from paintlight.errors import InputError

#: the residual fades to zero over this angle beyond the captured range
DEFAULT_FADE_DEG = 10.0
#: pixels per block when rendering
DEFAULT_CHUNK_PIXELS = 1 << 16
# a light closer than this (radians) to a captured light is that light: weights exactly one-hot
_SNAP_RAD = 1e-6


# ----------------------------------------------------------------------------- weights


def _unit(v, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if not np.all(np.isfinite(v)) or np.any(n <= 1e-12):
        raise InputError(f"{what} must be finite non-zero 3-vectors, got {np.asarray(v).tolist()}")
    return v / n


def _smooth_fade(delta: np.ndarray, fade_rad: float) -> np.ndarray:
    # C1 smoothstep from 1 (on the captured range) to 0 (fade_rad beyond it).
    if fade_rad <= 0:
        return (delta <= 1e-12).astype(np.float64)
    t = np.clip(delta / fade_rad, 0.0, 1.0)
    return 1.0 - t * t * (3.0 - 2.0 * t)


def _snap(weights: np.ndarray, l: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    cosang = np.clip(l @ dirs.T, -1.0, 1.0)  # (N, K)
    near = np.arccos(cosang) < _SNAP_RAD
    hit = near.any(axis=1)
    if hit.any():
        j = np.argmax(cosang[hit], axis=1)
        weights[hit] = 0.0
        weights[np.nonzero(hit)[0], j] = 1.0
    return weights


def _arc_weights(l, dirs, method, fade_rad):
    from paintlight.geometry import arc_axis

    u = arc_axis(dirs)
    e1 = np.array([u[0], u[1], 0.0])
    z = np.array([0.0, 0.0, 1.0])
    theta_k = np.arctan2(dirs @ e1, dirs @ z)
    theta = np.arctan2(l @ e1, l @ z)
    # Distinct arc angles; repeated captures at one angle share its weight equally.
    key = np.round(theta_k, 9)
    nodes, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    tc = np.clip(theta, nodes[0], nodes[-1])
    # Nearest point of the captured arc segment to each light, and the angle to it.
    p = np.cos(tc)[:, None] * z + np.sin(tc)[:, None] * e1
    delta = np.arccos(np.clip(np.sum(l * p, axis=1), -1.0, 1.0))
    G = nodes.shape[0]
    wg = np.zeros((l.shape[0], G))
    if G == 1:
        wg[:, 0] = 1.0
    elif method == "cubic" and G >= 4:
        from scipy.interpolate import CubicSpline

        # The interpolating spline of the unit vectors: weights sum to 1 (constants are
        # reproduced) and are one-hot at the nodes; smoother than linear, may be slightly negative.
        wg = CubicSpline(nodes, np.eye(G), axis=0, bc_type="not-a-knot")(tc)
    else:
        i = np.clip(np.searchsorted(nodes, tc, side="right") - 1, 0, G - 2)
        t = (tc - nodes[i]) / (nodes[i + 1] - nodes[i])
        rows = np.arange(l.shape[0])
        wg[rows, i] = 1.0 - t
        wg[rows, i + 1] += t
    w = wg[:, inverse] / counts[inverse]
    return w, delta


def _equidistant(d: np.ndarray) -> np.ndarray:
    # Azimuthal equidistant projection about the view axis: distance from the origin is the angle
    # from z, so triangles over the dome are not squashed near the horizon.
    r = np.hypot(d[:, 0], d[:, 1])
    polar = np.arctan2(r, d[:, 2])
    scale = np.where(r > 1e-12, polar / np.maximum(r, 1e-300), 1.0)
    return d[:, :2] * scale[:, None]


def _unproject(q: np.ndarray) -> np.ndarray:
    polar = np.hypot(q[:, 0], q[:, 1])
    s = np.where(polar > 1e-12, np.sin(polar) / np.maximum(polar, 1e-300), 1.0)
    return np.column_stack([q[:, 0] * s, q[:, 1] * s, np.cos(polar)])


def _dome_weights(l, dirs, fade_rad):
    from scipy.spatial import Delaunay, QhullError

    qk = _equidistant(dirs)
    try:
        tri = Delaunay(qk)
    except QhullError:
        return None  # collinear in projection: an arc after all
    q = _equidistant(l)
    N, K = l.shape[0], dirs.shape[0]
    w = np.zeros((N, K))
    delta = np.zeros(N)
    simplex = tri.find_simplex(q)
    inside = simplex >= 0
    if inside.any():
        s = simplex[inside]
        T = tri.transform[s]  # (n, 3, 2): barycentric affine map per simplex
        b = np.einsum("nij,nj->ni", T[:, :2, :], q[inside] - T[:, 2, :])
        bary = np.column_stack([b, 1.0 - b.sum(axis=1)])
        rows = np.nonzero(inside)[0]
        for j in range(3):  # the three vertices of each triangle
            np.add.at(w, (rows, tri.simplices[s, j]), bary[:, j])
    out = ~inside
    if out.any():
        # Outside the hull: the weights of the nearest hull point, faded by the angle to it.
        edges = tri.convex_hull  # (E, 2) vertex indices
        a, bq = qk[edges[:, 0]], qk[edges[:, 1]]
        qo = q[out]
        ab = bq - a
        t = np.einsum("ned,ed->ne", qo[:, None, :] - a[None], ab) / np.maximum(
            np.sum(ab * ab, axis=1), 1e-300
        )
        t = np.clip(t, 0.0, 1.0)
        foot = a[None] + t[..., None] * ab[None]
        e = np.argmin(np.sum((qo[:, None, :] - foot) ** 2, axis=2), axis=1)
        rows = np.nonzero(out)[0]
        te = t[np.arange(rows.size), e]
        w[rows, edges[e, 0]] += 1.0 - te
        w[rows, edges[e, 1]] += te
        near = _unproject(foot[np.arange(rows.size), e])
        delta[rows] = np.arccos(np.clip(np.sum(l[out] * near, axis=1), -1.0, 1.0))
    return w, delta


def basis_weights(
    light_dir,
    captured_dirs,
    rig: str,
    *,
    method: str = "linear",
    fade_deg: float = DEFAULT_FADE_DEG,
) -> np.ndarray:
    r"""Interpolation weights of the K captured lights for rendering at ``light_dir``.

    Parameters
    ----------
    light_dir : array (3,) or (N, 3)
        Unit (or any non-zero) light direction(s), seen from the painting's centre.
    captured_dirs : array (K, 3)
        The captured lights' nominal directions (``asset.light_dirs``).
    rig : {"arc", "dome"}
        ``"arc"``: interpolate in the arc angle (1-D); ``"dome"``: barycentric on a Delaunay
        triangulation of the lights in an azimuthal equidistant projection about the view axis.
    method : {"linear", "cubic"}
        Arc only: linear between neighbours (convex weights, the default) or the interpolating
        cubic spline (C1, weights may dip slightly below 0).
    fade_deg : float
        The weights fall smoothly (C1 smoothstep) to 0 between the captured range and this many
        degrees beyond it.

    Returns
    -------
    ndarray, float64, (K,) or (N, K)
        Exactly one-hot at a captured light (within 1e-6 rad). Inside the captured range they sum
        to 1; outside they sum to the fade factor

        .. math:: s(\delta) = 1 - 3t^2 + 2t^3, \quad t = \min(\delta / \delta_f, 1),

        where :math:`\delta` is the angle from the light to the nearest point of the captured
        range (the arc segment; the dome's triangulated cap) and :math:`\delta_f` is ``fade_deg``.
        For an arc, a light off the arc's plane is outside the range by its angle to the plane.
    """
    dirs = _unit(captured_dirs, "captured light directions")
    if dirs.ndim != 2 or dirs.shape[1] != 3 or dirs.shape[0] == 0:
        raise InputError(f"captured directions must be (K, 3), got shape {np.shape(captured_dirs)}")
    single = np.ndim(light_dir) == 1
    l = _unit(np.atleast_2d(light_dir), "light direction")
    if l.shape[1] != 3:
        raise InputError(f"light direction must be a 3-vector, got shape {np.shape(light_dir)}")
    if rig not in ("arc", "dome"):
        raise InputError(f"rig must be 'arc' or 'dome', got {rig!r}")
    if method not in ("linear", "cubic"):
        raise InputError(f"interpolation method must be 'linear' or 'cubic', got {method!r}")
    if not (np.isfinite(fade_deg) and fade_deg >= 0):
        raise InputError(f"fade angle must be >= 0 degrees, got {fade_deg}")
    fade = np.deg2rad(fade_deg)
    res = None
    if rig == "dome" and dirs.shape[0] >= 3:
        res = _dome_weights(l, dirs, fade)
    if res is None:
        res = _arc_weights(l, dirs, method, fade)
    w, delta = res
    w = w * _smooth_fade(delta, fade)[:, None]
    w = _snap(w, l, dirs)
    return w[0] if single else w


# ----------------------------------------------------------------------------- rendering


def _axis_index(v, n: int, what: str):
    if v is None:
        return slice(0, n)
    if isinstance(v, range):
        v = slice(v.start, v.stop, v.step)
    if isinstance(v, slice):
        start, stop, step = v.indices(n)
        if step != 1:
            return np.arange(start, stop, step)
        return slice(start, stop)
    idx = np.asarray(v, dtype=np.int64).reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise InputError(f"{what} index out of range 0..{n - 1}")
    return idx


def _length(ix, n: int) -> int:
    return ix.stop - ix.start if isinstance(ix, slice) else int(ix.size)


def _sub(ix, a: int, b: int):
    return slice(ix.start + a, ix.start + b) if isinstance(ix, slice) else ix[a:b]


def _block(arr, rs, cs):
    # Index a 2-D-leading array by a row and a column selector (slices or index arrays).
    if isinstance(rs, slice) and isinstance(cs, slice):
        return arr[rs, cs]
    r = np.arange(rs.start, rs.stop) if isinstance(rs, slice) else rs
    c = np.arange(cs.start, cs.stop) if isinstance(cs, slice) else cs
    return arr[np.ix_(r, c)]


def _coeff_block(asset: Asset, rs, cs, k: int) -> np.ndarray | None:
    if k == 0 or asset.coeffs is None:
        return None
    c = asset.coeffs
    if isinstance(c, QuantizedPlanes):
        q = _block(c.q, rs, cs)[..., :k]
        out = q.astype(np.float32) * c.scale[:k].astype(np.float32) + c.bias[:k].astype(np.float32)
    else:
        out = np.asarray(_block(c, rs, cs)[..., :k], dtype=np.float32)
    return out.reshape(-1, k)


def _check_residual(asset: Asset, k: int, H: int, W: int) -> None:
    # The residual arrays must agree with each other and with the lights, or the render is silently
    # wrong: say which array disagrees.
    K = np.shape(asset.light_dirs)[0]
    mean = np.shape(asset.residual_mean)
    if len(mean) != 2 or mean[0] != K:
        raise InputError(f"residual_mean has shape {mean}, expected ({K}, C) for {K} lights")
    if k == 0:
        return
    basis = np.shape(asset.residual_basis)
    if basis[1:] != mean:
        raise InputError(f"residual_basis has shape {basis}, expected (M, {K}, {mean[1]})")
    c = asset.coeffs.q if isinstance(asset.coeffs, QuantizedPlanes) else asset.coeffs
    if c is None or np.shape(c)[:2] != (H, W) or np.shape(c)[2] < k:
        raise InputError(
            f"coefficient planes have shape {None if c is None else np.shape(c)}, expected ({H}, {W}, >= {k})"
        )


def model_for(asset: Asset):
    """The model that evaluates ``asset``'s parameter maps: a reflectance model by name, or the
    asset's own light-basis representation (``paintlight.lightbasis.LightBasisModel``)."""
    if asset.light_model is not None:
        from paintlight.lightbasis import LightBasisModel, representation_from_meta

        rep = representation_from_meta(asset.light_model, asset.light_mean, asset.light_components)
        return LightBasisModel(rep, asset.light_model["scale"], asset.light_model["bias"], asset.colorspace)
    from paintlight.models import get_model

    return get_model(asset.model)


class _Prepared:
    """What every block of a render needs: the model, the lights and the residual at them."""

    def __init__(self, asset: Asset, lights: np.ndarray, components, model, fade_deg, method):
        if model is None:
            model = model_for(asset)
        self.asset = asset
        self.model = model
        lights = np.asarray(lights, dtype=np.float64)
        if lights.ndim != 2 or lights.shape[1] != 3 or not np.all(np.isfinite(lights)):
            raise InputError(f"light must be finite [x, y, z] values, got {lights.tolist()}")
        self.lights = lights
        self.positions = asset.light_kind == "positions"
        if asset.light_kind not in ("positions", "directions"):
            raise InputError(
                f"asset light_kind must be 'directions' or 'positions', got {asset.light_kind!r}"
            )
        if self.positions and (asset.width_mm is None or asset.height_mm is None):
            raise InputError("an asset with light positions needs width_mm and height_mm to render")
        if self.positions and np.any(lights[:, 2] <= 0):
            raise InputError(
                f"light positions must be in front of the painting (z > 0), got {lights.tolist()}"
            )
        # Nominal directions (from the painting's centre, the origin) index the residual basis.
        nominal = _unit(lights, "light")
        M = asset.n_components
        self.k = M if components is None else int(components)
        if not 0 <= self.k <= M:
            raise InputError(f"components must be in 0..{M}, got {components}")
        self.weights = None
        H, W = asset.shape
        if asset.residual_mean is not None and np.size(asset.residual_mean) > 0:
            _check_residual(asset, self.k, H, W)
            dirs = np.asarray(asset.light_dirs, dtype=np.float64)
            w = basis_weights(nominal, dirs, asset.rig, method=method, fade_deg=fade_deg)  # (N, K)
            if np.any(w != 0):
                self.weights = w.astype(np.float32)
                self.mean_at = self.weights @ np.asarray(asset.residual_mean, np.float32)  # (N, C)
                if self.k > 0:
                    basis = np.asarray(asset.residual_basis, np.float32)[: self.k]  # (k, K, C)
                    self.basis_at = np.einsum("nk,mkc->mnc", self.weights, basis)  # (k, N, C)
        self.H, self.W = H, W
        self.needs_xy = not getattr(model, "nominal_lights", False) and (self.positions or (
            asset.camera_mm is not None and asset.width_mm is not None and asset.height_mm is not None
        ))
        self.unit_lights = nominal.astype(np.float32)

    def geometry(self, rs, cs):
        from paintlight import geometry

        a = self.asset
        if not self.needs_xy:
            V = None if a.camera_mm is None else geometry.view_directions(a.camera_mm)
            return self.unit_lights, V
        r = np.arange(rs.start, rs.stop) if isinstance(rs, slice) else rs
        c = np.arange(cs.start, cs.stop) if isinstance(cs, slice) else cs
        xy = geometry.pixel_positions_mm(r[:, None], c[None, :], self.H, self.W, a.width_mm, a.height_mm)
        per_pixel = self.positions and not getattr(self.model, "nominal_lights", False)
        L = geometry.light_directions(self.lights, "positions", xy) if per_pixel else self.unit_lights
        V = None if a.camera_mm is None else geometry.view_directions(a.camera_mm, xy)
        return L, V

    def model_term(self, rs, cs) -> np.ndarray:
        params = {}
        for name, arr in self.asset.params.items():
            b = np.asarray(_block(arr, rs, cs))
            params[name] = b.reshape((-1,) + b.shape[2:])
        L, V = self.geometry(rs, cs)
        out = np.asarray(self.model.evaluate(params, L, V), dtype=np.float32)
        return out  # (p, N, C)


def _iter_blocks(prep: _Prepared, rows, cols, chunk_pixels: int):
    H, W = prep.H, prep.W
    rs_all = _axis_index(rows, H, "row")
    cs_all = _axis_index(cols, W, "column")
    h, w = _length(rs_all, H), _length(cs_all, W)
    if chunk_pixels < 1:
        raise InputError(f"chunk_pixels must be >= 1, got {chunk_pixels}")
    step = max(1, int(chunk_pixels) // max(w, 1))
    for a in range(0, h, step):  # blocks of whole rows
        b = min(h, a + step)
        yield a, b, _sub(rs_all, a, b), cs_all, h, w


def relight(
    asset: Asset,
    light,
    *,
    rows=None,
    cols=None,
    components: int | None = None,
    model=None,
    fade_deg: float = DEFAULT_FADE_DEG,
    method: str = "linear",
    chunk_pixels: int = DEFAULT_CHUNK_PIXELS,
) -> np.ndarray:
    """Render ``asset`` under one light: ``(h, w, C)`` float32 linear, clipped to [0, 1].

    Parameters
    ----------
    asset : Asset
    light : array (3,)
        A direction (``asset.light_kind == "directions"``) or a position in mm (``"positions"``),
        in the capture's own convention, as ``catalog render --light`` takes it.
    rows, cols : slice, range or int array, optional
        The window to render (default: the whole painting).
    components : int, optional
        Residual components to use (default all M; 0 keeps only the mean residual).
    model : paintlight.models.base.Model, optional
        The model instance (default ``get_model(asset.model)``).
    fade_deg, method
        Passed to :func:`basis_weights`.
    chunk_pixels : int
        Pixels per block: bounds memory.

    Notes
    -----
    At a captured light the weights are one-hot, so the render is exactly the fit plus the
    reconstructed residual for that photograph (with all components and float coefficients, the
    photograph itself up to float rounding and clipping).
    """
    light = np.asarray(light, dtype=np.float64).reshape(-1)
    if light.shape != (3,):
        raise InputError(f"light must be three numbers x,y,z, got {light.tolist()}")
    prep = _Prepared(asset, light[None], components, model, fade_deg, method)
    out = None
    for a, b, rs, cs, h, w in _iter_blocks(prep, rows, cols, chunk_pixels):
        img = prep.model_term(rs, cs)[:, 0, :]  # (p, C)
        if prep.weights is not None:
            img = img + prep.mean_at[0]
            coeffs = _coeff_block(asset, rs, cs, prep.k)
            if coeffs is not None:
                # (C, k) @ (k, p): the long axis last is the shape BLAS is fast at; (p, k) @ (k, C)
                # with C = 3 leaves it a three-column output.
                img = img + (prep.basis_at[:, 0, :].T @ coeffs.T).T
        if out is None:
            out = np.empty((h, w, img.shape[-1]), dtype=np.float32)
        np.clip(img, 0.0, 1.0, out=img)
        out[a:b] = img.reshape(b - a, w, -1)
    if out is None:  # an empty window: ask the model for one pixel to learn C
        rs, cs = _axis_index(rows, prep.H, "row"), _axis_index(cols, prep.W, "column")
        C = prep.model_term(slice(0, 1), slice(0, 1)).shape[-1]
        out = np.zeros((_length(rs, prep.H), _length(cs, prep.W), C), np.float32)
    return out


def render_display(asset: Asset, light, **kwargs) -> np.ndarray:
    """:func:`relight`, encoded for ``asset.colorspace``: ``(h, w, C)`` uint8."""
    return to_uint8(encode(relight(asset, light, **kwargs), asset.colorspace))


def component_curve(
    asset: Asset,
    lights,
    observed,
    *,
    colorspace: str | None = None,
    max_components: int | None = None,
    model=None,
    fade_deg: float = DEFAULT_FADE_DEG,
    method: str = "linear",
    chunk_pixels: int = DEFAULT_CHUNK_PIXELS,
) -> dict:
    """RMS (grey levels) of renders at ``lights`` against photographs, for every component count.

    One pass over the painting gives the curve of the paper's Figure 12, at any lights (held-out
    lights for the shared protocol, or the training lights).

    Parameters
    ----------
    asset : Asset
    lights : array (N, 3)
        In the capture's convention (directions or positions in mm).
    observed : array (H, W, N, C) or (P, N, C)
        The linear photographs at those lights, pixels in row-major order.
    colorspace : str, optional
        Default ``asset.colorspace``.
    max_components : int, optional
        Default all M components of the asset.

    Returns
    -------
    dict
        ``model_only``: RMS of the model term alone (no residual at all);
        ``rms``: list, ``rms[k]`` for model + mean residual + k components, k = 0..kmax;
        ``per_light``: (kmax + 1, N) list of RMS per light; ``n_samples``.
        The RMS follows ``paintlight.metrics.rms_grey``.
    """
    colorspace = asset.colorspace if colorspace is None else colorspace
    lights = np.asarray(lights, dtype=np.float64)
    if lights.ndim != 2 or lights.shape[1] != 3:
        raise InputError(f"lights must be (N, 3), got shape {lights.shape}")
    N = lights.shape[0]
    H, W = asset.shape
    obs = np.asarray(observed)
    if obs.ndim == 4:
        obs = obs.reshape(H * W, obs.shape[2], obs.shape[3]) if obs.shape[:2] == (H, W) else None
    if obs is None or obs.ndim != 3 or obs.shape[0] != H * W or obs.shape[1] != N:
        raise InputError(f"observed must be (H, W, N, C) or (H*W, N, C) with H, W, N = {H}, {W}, {N}")
    prep = _Prepared(asset, lights, max_components, model, fade_deg, method)
    k = prep.k
    sq = np.zeros((k + 1, N))
    sq_model = np.zeros(N)
    count = 0
    for _a, _b, rs, cs, _h, _w in _iter_blocks(prep, None, None, chunk_pixels):
        r0 = rs.start
        p_slice = slice(r0 * W, (r0 + (rs.stop - rs.start)) * W)
        target = 255.0 * encode(np.asarray(obs[p_slice], dtype=np.float32), colorspace)
        pred = prep.model_term(rs, cs)  # (p, N, C)
        sq_model += np.sum(
            np.square(255.0 * encode(pred, colorspace) - target, dtype=np.float64), axis=(0, 2)
        )
        count += pred.shape[0] * pred.shape[2]
        if prep.weights is None:
            continue  # no residual at these lights: every count renders the model alone
        pred = pred + prep.mean_at[None]
        coeffs = _coeff_block(asset, rs, cs, k)
        for m in range(k + 1):  # loop over components; each step vectorised over the block
            if m > 0:
                pred += coeffs[:, m - 1, None, None] * prep.basis_at[m - 1][None]
            d = 255.0 * encode(pred, colorspace) - target
            sq[m] += np.sum(np.square(d, dtype=np.float64), axis=(0, 2))
    if prep.weights is None:
        sq[:] = sq_model[None]
    # count is pixels x channels per light
    per_light = np.sqrt(sq / count)
    return {
        "model_only": float(np.sqrt(sq_model.sum() / (count * N))),
        "rms": [float(v) for v in np.sqrt(sq.sum(axis=1) / (count * N))],
        "per_light": per_light.tolist(),
        "n_samples": int(count * N),  # pixels x channels x lights
    }
