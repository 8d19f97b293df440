r"""Light-basis representations: each pixel a smooth function of the light direction, in display values.

Every representation here predicts a pixel's *display* value (the stored photograph value,
sRGB-encoded for 8/16-bit captures, in [0, 1]) at a light direction :math:`l` as

.. math::
    \hat y_p(l) = b(l)^T \big(c_0 + V q_p\big), \qquad c_0 \in \mathbb{R}^{n_b \times C},\;
    V: \mathbb{R}^M \to \mathbb{R}^{n_b \times C},\; q_p \in \mathbb{R}^M,

with a basis :math:`b(l)` of :math:`n_b` functions of the light direction (:class:`LightBasis`),
global tables :math:`c_0` (``mean``) and :math:`V` (``components``) and :math:`M` per-pixel
coefficients :math:`q_p`, stored as 8-bit planes. Three families share this one forward model
(:func:`predict`), the fitter and the renderers:

``ptm``, ``hsh2``, ``hsh3`` (the classic RTI fits, as RTIBuilder and relight make them)
    Per pixel and channel, least squares of the PTM or HSH basis on the stored display values,
    :math:`c_p = B^+ y_p`; every coefficient is a plane (:math:`V = I`, :math:`c_0 = 0`,
    :math:`M = n_b C`): 18, 12 and 27 bytes per pixel at 8 bits.
``rbf`` (relight's PCA + RBF)
    A PCA of the photographs across the painting (features: the :math:`K C` values of a pixel),
    :math:`M = 9` components; a component is known at the captured lights and blended between them
    with relight's normalised Gaussian weights :math:`w_k(l) \propto \exp(-\lVert l - l_k\rVert^2 /
    \sigma^2)`, :math:`\sigma = 0.125`.
``lightpca`` (paintlight's default family)
    Per pixel, a ridge-regularised fit of a smooth basis (HSH of order :math:`n` up to 8, or
    Gaussian kernels centred on the captured lights) with a roughness penalty,

    .. math:: c_p = A y_p, \qquad A = (B^T B + \lambda \bar g R)^{-1} B^T,

    :math:`B` the basis at the K captured lights, :math:`R = \mathrm{diag}((l(l+1) + 1)^2)` for HSH
    degree :math:`l` (identity for kernels), :math:`\bar g = \mathrm{tr}(B^T B) / n_b`; then a PCA of
    the fitted functions across the painting in the norm the fit minimises,
    :math:`\lVert c\rVert_W^2 = c^T (B^T B + \lambda \bar g R) c`, keeping M components. Because
    :math:`c_p` is linear in :math:`y_p`, the PCA follows exactly from the photographs' mean and
    covariance (:class:`paintlight.residual.PCAState`, accumulated tile by tile), and the per-pixel
    coefficients are one matrix product, :math:`q_p = T (y_p - \mu)`.

The light dependence is a function fitted with regularisation (the ridge penalty for ``lightpca``,
the RTI tools' own least squares for the classics), so a light between captured ones is predicted by
that function, never by blending the photographs.

Choosing a representation (:func:`validation_table`) uses only training lights: a share of them is
held out of the fit, the candidates (basis, :math:`\lambda`, M) predict them, and the error in
8-bit grey levels is measured on a pixel sample, with the PCA taken from the whole painting's
statistics restricted to the held-in lights.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from math import factorial, pi, sqrt

import numpy as np

from paintlight.basis import hsh_basis, ptm_basis
from paintlight.errors import InputError

#: relight's default RBF width (unit light vectors; its default "for ~100 images")
RBF_SIGMA = 0.125
#: relight's default number of PCA planes
RBF_COMPONENTS = 9
#: the HSH orders and ridge strengths ``--model auto`` / ``lightpca`` validates
HSH_ORDERS = (3, 4, 6, 8)
RIDGE_LAMBDAS = (1e-4, 3e-4, 1e-3, 3e-3)
#: Gaussian kernel widths, as multiples of the median nearest-neighbour spacing of the lights
KERNEL_WIDTHS = (3.0,)
#: relative tolerance of the parsimony rule: the fewest planes within this of the best RMS
PARSIMONY = 0.01
CLASSIC = ("ptm", "hsh2", "hsh3")


# ----------------------------------------------------------------------------- basis functions


def _hsh_legendre(x: np.ndarray, order: int) -> dict[tuple[int, int], np.ndarray]:
    """Associated Legendre :math:`P_l^m(x)` for ``l < order`` without the Condon-Shortley phase."""
    s = np.sqrt(np.maximum(1.0 - x * x, 0.0))
    P = {(0, 0): np.ones_like(x)}
    for m in range(order):
        if m > 0:
            P[(m, m)] = (2 * m - 1) * s * P[(m - 1, m - 1)]
        if m + 1 < order:
            P[(m + 1, m)] = (2 * m + 1) * x * P[(m, m)]
        for l in range(m + 2, order):
            P[(l, m)] = ((2 * l - 1) * x * P[(l - 1, m)] - (l + m - 1) * P[(l - 2, m)]) / (l - m)
    return P


def hsh_values(L: np.ndarray, order: int) -> np.ndarray:
    r"""Real hemispherical harmonics of degrees ``l < order``: ``(..., order**2)`` float64.

    Notes
    -----
    With :math:`t = \cos\theta = l_z` (clipped to [0, 1]), :math:`x = 2t - 1` and
    :math:`\phi = \operatorname{atan2}(l_y, l_x)` (Gautron et al. 2004),

    .. math::
        H_l^m = \sqrt{2} K_l^m \cos(m\phi) P_l^m(x)\; (m > 0), \quad K_l^0 P_l^0(x)\; (m = 0), \quad
        \sqrt{2} K_l^{|m|} \sin(|m|\phi) P_l^{|m|}(x)\; (m < 0),

    :math:`K_l^m = \sqrt{(2l + 1)(l - m)! / (2\pi (l + m)!)}`, ordered by ``l`` then ``m`` from
    ``-l`` to ``l``, except that orders 2 and 3 use the RTI tools' order and normalisation
    (``paintlight.basis.hsh_basis``), so their coefficients are interchangeable with
    RTIBuilder's and relight's.
    """
    L = np.asarray(L, dtype=np.float64)
    if order in (2, 3):
        return hsh_basis(L, order)
    t = np.clip(L[..., 2], 0.0, 1.0)
    x = 2.0 * t - 1.0
    phi = np.arctan2(L[..., 1], L[..., 0])
    P = _hsh_legendre(x, order)
    out = []
    for l in range(order):
        for m in range(-l, l + 1):
            a = abs(m)
            K = sqrt((2 * l + 1) / (2 * pi) * factorial(l - a) / factorial(l + a))
            if m == 0:
                out.append(K * P[(l, 0)])
            elif m > 0:
                out.append(sqrt(2.0) * K * np.cos(m * phi) * P[(l, m)])
            else:
                out.append(sqrt(2.0) * K * np.sin(a * phi) * P[(l, a)])
    return np.stack(out, axis=-1)


def hsh_degrees(order: int) -> np.ndarray:
    """Degree ``l`` of each function of :func:`hsh_values` (orders 2 and 3 in the RTI tools' order)."""
    if order == 2:
        return np.array([0, 1, 1, 1])
    if order == 3:
        return np.array([0, 1, 1, 1, 2, 2, 2, 2, 2])
    return np.concatenate([np.full(2 * l + 1, l) for l in range(order)])


_VALUES_CACHE: dict = {}
_CACHE_ENTRIES = 512
_CACHE_MAX_LIGHTS = 1024


@dataclass(frozen=True)
class LightBasis:
    """A set of :math:`n_b` functions of the light direction.

    Attributes
    ----------
    kind : {"ptm", "hsh", "kernel", "nrbf"}
        ``ptm``: :math:`(l_x^2, l_y^2, l_x l_y, l_x, l_y, 1)`; ``hsh``: :func:`hsh_values` of
        ``order``; ``kernel``: Gaussians :math:`\\exp(-\\lVert l - l_j\\rVert^2 / (2\\sigma^2))` at
        ``centres``; ``nrbf``: relight's normalised weights
        :math:`\\exp(-\\lVert l - l_j\\rVert^2/\\sigma^2)
        / \\sum_i \\exp(-\\lVert l - l_i\\rVert^2/\\sigma^2)`.
    order : int
        HSH order (functions of degree < order); 0 otherwise.
    sigma : float
        Kernel width (unit light vectors); 0 for ``ptm`` and ``hsh``.
    centres : tuple of (x, y, z)
        Kernel centres (the captured light directions); empty for ``ptm`` and ``hsh``.
    """

    kind: str
    order: int = 0
    sigma: float = 0.0
    centres: tuple = field(default=(), repr=False)

    def __post_init__(self):
        if self.kind not in ("ptm", "hsh", "kernel", "nrbf"):
            raise InputError(f"unknown light basis {self.kind!r}")
        if self.kind == "hsh" and not 2 <= self.order <= 10:
            raise InputError(f"HSH order must be in 2..10, got {self.order}")
        if self.kind in ("kernel", "nrbf") and (not self.centres or not self.sigma > 0):
            raise InputError("a kernel basis needs centres and a positive sigma")

    @property
    def size(self) -> int:
        """:math:`n_b`."""
        if self.kind == "ptm":
            return 6
        if self.kind == "hsh":
            return self.order**2
        return len(self.centres)

    @property
    def label(self) -> str:
        """A short human-readable name (``hsh6``, ``kernel0.21``...)."""
        if self.kind == "hsh":
            return f"hsh{self.order}"
        if self.kind in ("kernel", "nrbf"):
            return f"{self.kind}{self.sigma:.3g}"
        return self.kind

    def values(self, L: np.ndarray) -> np.ndarray:
        """The basis at unit directions ``L`` ``(..., 3)``: ``(..., n_b)`` float64."""
        L = np.asarray(L, dtype=np.float64)
        if L.shape[-1] != 3:
            raise InputError(f"light directions must have 3 components, got shape {L.shape}")
        if L.size <= 3 * _CACHE_MAX_LIGHTS:
            # validation evaluates the same few light sets for every candidate and fold
            key = (self, L.shape, L.tobytes())
            hit = _VALUES_CACHE.get(key)
            if hit is None:
                if len(_VALUES_CACHE) >= _CACHE_ENTRIES:
                    _VALUES_CACHE.clear()
                hit = _VALUES_CACHE[key] = self._values(L)
                hit.flags.writeable = False
            return hit
        return self._values(L)

    def _values(self, L: np.ndarray) -> np.ndarray:
        if self.kind == "ptm":
            return ptm_basis(L)
        if self.kind == "hsh":
            return hsh_values(L, self.order)
        c = np.asarray(self.centres, dtype=np.float64)
        d2 = np.sum(np.square(L[..., None, :] - c), axis=-1)
        if self.kind == "kernel":
            return np.exp(-d2 / (2.0 * self.sigma**2))
        # normalised weights; shift by the nearest centre so that far lights do not underflow to 0/0
        e = np.exp(-(d2 - d2.min(axis=-1, keepdims=True)) / self.sigma**2)
        return e / e.sum(axis=-1, keepdims=True)

    def roughness(self) -> np.ndarray:
        """Ridge weights per function: :math:`(l(l+1) + 1)^2` for HSH degree l, else 1."""
        if self.kind == "hsh":
            deg = hsh_degrees(self.order).astype(np.float64)
            return (deg * (deg + 1.0) + 1.0) ** 2
        return np.ones(self.size)

    def to_dict(self) -> dict:
        """JSON-able description (:meth:`from_dict` inverts it)."""
        return {"kind": self.kind, "order": int(self.order), "sigma": float(self.sigma),
                "centres": [list(map(float, c)) for c in self.centres]}

    @classmethod
    def from_dict(cls, d: dict) -> LightBasis:
        try:
            return cls(str(d["kind"]), int(d.get("order", 0)), float(d.get("sigma", 0.0)),
                       tuple(tuple(float(v) for v in c) for c in d.get("centres", ())))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"bad light basis description {d!r}: {exc}") from None


def median_spacing(L: np.ndarray) -> float:
    """Median distance from each light direction to its nearest neighbour (unit vectors)."""
    L = np.asarray(L, dtype=np.float64)
    d = np.linalg.norm(L[:, None] - L[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(np.median(d.min(axis=1)))


def kernel_basis(L: np.ndarray, width: float) -> LightBasis:
    """Gaussian kernels at the lights ``L``, ``sigma = width x`` :func:`median_spacing`."""
    L = np.asarray(L, dtype=np.float64)
    return LightBasis("kernel", sigma=float(width) * median_spacing(L),
                      centres=tuple(tuple(map(float, v)) for v in L))


# ----------------------------------------------------------------------------- fit operators


def _regulariser(basis: LightBasis, B: np.ndarray, lam: float) -> np.ndarray:
    G = B.T @ B
    return G + lam * (np.trace(G) / basis.size) * np.diag(basis.roughness())


def fit_operator(basis: LightBasis, L: np.ndarray, lam: float) -> np.ndarray:
    r"""The linear map :math:`A` ``(n_b, K)`` from a pixel's values at lights ``L`` to coefficients.

    ``lam = 0`` is plain least squares (the pseudo-inverse, as the RTI tools fit); otherwise
    :math:`A = (B^T B + \lambda \bar g R)^{-1} B^T` (module docstring).
    """
    B = basis.values(L)
    if lam <= 0:
        return np.linalg.pinv(B)
    return np.linalg.solve(_regulariser(basis, B, lam), B.T)


def _kron_channels(A: np.ndarray, C: int) -> np.ndarray:
    # features are flattened (index, channel) in C order: (A (x) I_C) maps k*C + c to b*C + c;
    # written as C diagonal blocks (np.kron(A, np.eye(C)), the same matrix, took ten times as long)
    n, K = A.shape
    out = np.zeros((n, C, K, C), dtype=np.result_type(A, np.float64))
    for c in range(C):  # channels, not pixels
        out[:, c, :, c] = A
    return out.reshape(n * C, K * C)


# ----------------------------------------------------------------------------- the representation


@dataclass(frozen=True)
class Representation:
    """The global part of a light-basis asset (what a renderer needs besides the per-pixel planes).

    Attributes
    ----------
    family : str
        ``"ptm"``, ``"hsh2"``, ``"hsh3"``, ``"rbf"`` or ``"lightpca"``.
    basis : LightBasis
    mean : ndarray, float32, (n_b, C)
        :math:`c_0`.
    components : ndarray, float32, (M, n_b, C)
        :math:`V`, one coefficient-space component per plane.
    ridge : float
        The :math:`\\lambda` it was fitted with (0 for least squares).
    """

    family: str
    basis: LightBasis
    mean: np.ndarray
    components: np.ndarray
    ridge: float = 0.0

    @property
    def n_planes(self) -> int:
        return int(self.components.shape[0])

    @property
    def channels(self) -> int:
        return int(self.mean.shape[1])

    def at(self, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mean image value ``(N, C)`` and the plane weights ``(M, N, C)`` at directions ``L`` (N, 3)."""
        b = self.basis.values(np.asarray(L, dtype=np.float64).reshape(-1, 3))  # (N, n_b)
        mean_at = b @ self.mean.astype(np.float64)
        comps_at = np.einsum("nb,mbc->mnc", b, self.components.astype(np.float64))
        return mean_at.astype(np.float32), comps_at.astype(np.float32)

    def truncate(self, m: int) -> Representation:
        return Representation(self.family, self.basis, self.mean, self.components[:m], self.ridge)

    def describe(self) -> dict:
        """JSON-able description of the non-array part (stored in the asset's attrs)."""
        return {"family": self.family, "basis": self.basis.to_dict(), "ridge": float(self.ridge)}


#: pixels an :class:`Encoder` widens and multiplies at a time: 4096 x 129 float32 values (2 MB)
#: stay in cache between the widening and the product
ENCODE_BLOCK_ROWS = 4096


@dataclass(frozen=True)
class Encoder:
    """The per-pixel half of a fit: :math:`q_p = T (y_p - \\mu)` (used by the pipeline, not stored).

    Attributes
    ----------
    offset : ndarray, float32, (K * C,)
    projection : ndarray, float32, (M, K * C)
    """

    offset: np.ndarray
    projection: np.ndarray

    def encode(self, Y: np.ndarray, scale: float = 1.0) -> np.ndarray:
        r"""Coefficients ``(P, M)`` float32 of display values ``scale * Y`` (``Y`` ``(P, K, C)`` or flat).

        Computed as :math:`s (T Y_p) - T \mu`, one product per block of :data:`ENCODE_BLOCK_ROWS`
        pixels, with no centred (or, for integer samples with their scale, display-valued) copy
        of them. Integer samples are widened to float32 a block at a time into one buffer that
        stays in the core's cache: the float32 copy of a whole 256 x 256 tile (34 MB) made the
        product read it back from memory, and took 17-19 ms of a tile's encoding against
        8-9 ms blocked (two workers share the memory bandwidth that the copy used).
        """
        Y = np.asarray(Y)
        Y = Y.reshape(Y.shape[0], -1)
        P, F = Y.shape
        TT = np.ascontiguousarray(self.projection.T, dtype=np.float32)  # (F, M)
        q = np.empty((P, TT.shape[1]), dtype=np.float32)
        widen = Y.dtype != np.float32
        block = np.empty((min(P, ENCODE_BLOCK_ROWS), F), dtype=np.float32) if widen else None
        for start in range(0, P, ENCODE_BLOCK_ROWS):  # blocks of pixels (not pixels one by one)
            stop = min(P, start + ENCODE_BLOCK_ROWS)
            if widen:
                rows = block[: stop - start]
                np.copyto(rows, Y[start:stop], casting="unsafe")
            else:
                rows = Y[start:stop]
            np.matmul(rows, TT, out=q[start:stop])
        if scale != 1.0:
            q *= np.float32(scale)
        q -= self.projection @ self.offset
        return q

    def truncate(self, m: int) -> Encoder:
        return Encoder(self.offset, self.projection[:m])


def predict(rep: Representation, q: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Display values ``(P, N, C)`` float32 (unclipped) of coefficients ``q`` (P, M) at directions ``L``.

    The one forward model of every light-basis representation: :math:`b(l)^T (c_0 + V q)`.
    """
    q = np.asarray(q, dtype=np.float32)
    mean_at, comps_at = rep.at(L)
    M = rep.n_planes
    if q.shape[-1] != M:
        raise InputError(f"coefficients have {q.shape[-1]} planes, the representation {M}")
    N, C = mean_at.shape
    out = q @ comps_at.reshape(M, N * C) if M else np.zeros((q.shape[0], N * C), np.float32)
    return (out.reshape(-1, N, C) + mean_at[None]).astype(np.float32, copy=False)


def moments(state) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(F,)`` and covariance ``(F, F)`` (float64) of a :class:`paintlight.residual.PCAState`."""
    if state.n < 1:
        raise InputError("no pixels to fit")
    n = float(state.n)
    mean = state.shift + state.s1 / n
    cov = (state.s2 - np.outer(state.s1, state.s1) / n) / n
    return mean, 0.5 * (cov + cov.T)


def _sym_sqrt(W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, U = np.linalg.eigh(0.5 * (W + W.T))
    w = np.maximum(w, 1e-12 * max(float(w.max()), 1e-300))
    return (U * np.sqrt(w)) @ U.T, (U / np.sqrt(w)) @ U.T


def _top_eigvecs(S: np.ndarray, m: int) -> np.ndarray:
    w, U = np.linalg.eigh(0.5 * (S + S.T))
    return _signed(U[:, np.argsort(w)[::-1][:m]])


def _signed(U: np.ndarray) -> np.ndarray:
    """``U`` with a deterministic sign per column: its largest-magnitude entry positive."""
    idx = np.argmax(np.abs(U), axis=0)
    s = np.sign(U[idx, np.arange(U.shape[1])])
    s[s == 0] = 1.0
    return U * s


def _top_eigvecs_of_product(M: np.ndarray, cov: np.ndarray, C: int, m: int) -> np.ndarray:
    r"""The top ``m`` eigenvectors of :math:`P \Sigma P^T`, :math:`P = M \otimes I_C` (``M`` ``(n, K)``).

    With more basis functions than lights (``n > K``) the matrix has rank at most :math:`K C`:
    with :math:`M = Q R` (thin QR), :math:`P \Sigma P^T = (Q \otimes I)\,[(R \otimes I) \Sigma
    (R \otimes I)^T]\,(Q \otimes I)^T`, so its eigenvectors are :math:`(Q \otimes I) W` for those
    :math:`W` of the :math:`K C \times K C` bracket (HSH order 8, 64 functions, on 36 lights: an
    eigenproblem of 108 rather than 192, a third of the time).
    """
    n, K = M.shape
    if n <= K or m > K * C:
        P = _kron_channels(M, C)
        return _top_eigvecs(P @ cov @ P.T, m)
    Q, R = np.linalg.qr(M)
    Rc = _kron_channels(R, C)
    return _signed(_kron_channels(Q, C) @ _top_eigvecs(Rc @ cov @ Rc.T, m))


def build(family: str, mean: np.ndarray, cov: np.ndarray, L: np.ndarray, C: int, *,
          basis: LightBasis | None = None, ridge: float = 0.0,
          n_planes: int | None = None) -> tuple[Representation, Encoder]:
    """Fit a representation from the photographs' statistics.

    Parameters
    ----------
    family : {"ptm", "hsh2", "hsh3", "rbf", "lightpca"}
    mean, cov : ndarray
        Mean ``(K * C,)`` and covariance ``(K * C, K * C)`` of the display values of every pixel
        (:func:`moments`), features ``k * C + c``.
    L : ndarray (K, 3)
        Unit light directions of the K photographs.
    C : int
        Channels.
    basis, ridge
        For ``lightpca``: the basis and :math:`\\lambda`.
    n_planes : int, optional
        Planes to keep (``rbf``: default 9; ``lightpca``: required). The classics keep all
        :math:`n_b C`.

    Returns
    -------
    (Representation, Encoder)
    """
    L = np.asarray(L, dtype=np.float64)
    K = L.shape[0]
    F = K * C
    mean = np.asarray(mean, dtype=np.float64).reshape(F)
    cov = np.asarray(cov, dtype=np.float64).reshape(F, F)
    if family in CLASSIC:
        basis = LightBasis("ptm") if family == "ptm" else LightBasis("hsh", order=int(family[-1]))
        if K < basis.size:
            raise InputError(f"{family} needs at least {basis.size} lights, the capture has {K}")
        A = _kron_channels(fit_operator(basis, L, 0.0), C)  # (n_b C, K C)
        nbc = basis.size * C
        comps = np.eye(nbc).reshape(nbc, basis.size, C)
        rep = Representation(family, basis, np.zeros((basis.size, C), np.float32), comps.astype(np.float32))
        return rep, Encoder(np.zeros(F, np.float32), A.astype(np.float32))
    if family == "rbf":
        m = min(RBF_COMPONENTS if n_planes is None else int(n_planes), F)
        U = _top_eigvecs(cov, m)  # (F, m): components at the captured lights
        basis = LightBasis("nrbf", sigma=RBF_SIGMA, centres=tuple(tuple(map(float, v)) for v in L))
        comps = U.T.reshape(m, K, C)
        rep = Representation("rbf", basis, mean.reshape(K, C).astype(np.float32), comps.astype(np.float32))
        return rep, Encoder(mean.astype(np.float32), U.T.astype(np.float32))
    if family != "lightpca":
        raise InputError(f"unknown light-basis family {family!r}")
    if basis is None or n_planes is None:
        raise InputError("lightpca needs a basis and a number of planes")
    B = basis.values(L)
    Wb = _regulariser(basis, B, max(float(ridge), 1e-9))
    A = np.linalg.solve(Wb, B.T)  # (n_b, K)
    Rb, Rbinv = _sym_sqrt(Wb)  # sqrt(Wb (x) I_C) = sqrt(Wb) (x) I_C
    # PCA of R c = R A y: covariance P cov P^T with P = (sqrt(Wb) (x) I_C)(A (x) I_C) =
    # (sqrt(Wb) A) (x) I_C, formed from one small product before the Kronecker factor
    RA = Rb @ A  # (n_b, K)
    m = min(int(n_planes), basis.size * C)
    U = _top_eigvecs_of_product(RA, cov, C, m)  # (n_b C, m)
    T = U.T @ _kron_channels(RA, C)  # (m, K C)
    V = _kron_channels(Rbinv, C) @ U  # (n_b C, m)
    c0 = A @ mean.reshape(K, C)  # (n_b, C): (A (x) I_C) mean
    comps = V.T.reshape(m, basis.size, C)
    rep = Representation("lightpca", basis, c0.astype(np.float32), comps.astype(np.float32), float(ridge))
    return rep, Encoder(mean.astype(np.float32), T.astype(np.float32))


# ----------------------------------------------------------------------------- validation


@dataclass(frozen=True)
class Candidate:
    """One configuration ``auto`` can choose: a family, its basis and ridge (planes chosen separately)."""

    family: str
    basis: LightBasis | None = None
    ridge: float = 0.0

    @property
    def label(self) -> str:
        if self.family == "lightpca":
            return f"lightpca/{self.basis.label}/lambda={self.ridge:g}"
        return self.family


def candidates(L: np.ndarray, *, orders=HSH_ORDERS, lambdas=RIDGE_LAMBDAS,
               widths=KERNEL_WIDTHS) -> list[Candidate]:
    """The ``lightpca`` configurations validated for lights ``L`` (HSH orders x ridges, kernels x ridges).

    HSH orders whose basis has more than twice as many functions as there are lights are left out
    (the ridge would be all that defines them).
    """
    L = np.asarray(L, dtype=np.float64)
    out = []
    for n in orders:
        if n * n <= 2 * len(L):
            out += [Candidate("lightpca", LightBasis("hsh", order=n), lam) for lam in lambdas]
    for w in widths:
        kb = kernel_basis(L, w)
        out += [Candidate("lightpca", kb, lam) for lam in lambdas]
    return out


def interior_lights(L: np.ndarray) -> np.ndarray:
    """Boolean mask: lights inside the (spherical) convex hull of the other lights.

    Holding out a light on the edge of the captured range scores extrapolation, not the
    interpolation between captured lights that relighting mostly asks for, and would make
    validation prefer whatever extrapolates most timidly. The gnomonic projection
    :math:`(l_x / l_z, l_y / l_z)` maps great circles to lines, so a light is inside the spherical
    hull of the others exactly when its projection is inside the planar hull of theirs; lights on
    one arc project onto a line, where "inside" means strictly between the ends.
    """
    L = np.asarray(L, dtype=np.float64)
    K = len(L)
    g = L[:, :2] / np.maximum(L[:, 2:3], 1e-6)
    inside = np.zeros(K, bool)
    centred = g - g.mean(axis=0)
    _, sv, vt = np.linalg.svd(centred, full_matrices=False)
    if K < 4 or sv[-1] <= 1e-9 * max(sv[0], 1e-300):
        t = centred @ vt[0]
        for j in range(K):
            others = np.delete(t, j)
            inside[j] = others.min() < t[j] < others.max()
        return inside
    # a point is outside the hull of the others exactly when it is a vertex of the hull of all
    inside[:] = True
    inside[hull_vertices(g)] = False
    return inside


def hull_vertices(points: np.ndarray) -> np.ndarray:
    r"""Indices of the vertices of the convex hull of planar ``points`` (K, 2), in ascending order.

    Andrew's monotone chain over the distinct points sorted by :math:`(x, y)`: the lower and the
    upper chain each keep a point only while the path turns counter-clockwise there,
    :math:`(b - a) \times (c - b) > 10^{-12} \, |b - a| \, |c - b|` (a relative tolerance: a light
    near the horizon projects a million times farther out than the others). A point on an edge
    between two others is not a vertex, as in Qhull (``scipy.spatial.ConvexHull``), whose vertices
    this matches on every rig the tests know; of repeated points the first is the vertex (Qhull
    takes one of them, which one depending on its order of work). The points are lights, a few
    dozen to a few hundred: the loop over them takes under a millisecond (2.6 ms for 200), where
    importing ``scipy.spatial`` took 0.4 s of CPU in every run's main process, beside its workers.
    """
    g = np.asarray(points, dtype=np.float64)
    # sorted by (x, y), each distinct point once, with the index of its first occurrence
    p, first = np.unique(g, axis=0, return_index=True)

    def turns_left(a, b, c) -> bool:
        u, v = b - a, c - b
        return u[0] * v[1] - u[1] * v[0] > 1e-12 * np.hypot(*u) * np.hypot(*v)

    def chain(indices) -> list[int]:
        kept: list[int] = []
        for i in indices:
            while len(kept) >= 2 and not turns_left(p[kept[-2]], p[kept[-1]], p[i]):
                kept.pop()
            kept.append(i)
        return kept

    lower, upper = chain(range(len(p))), chain(range(len(p) - 1, -1, -1))
    return np.sort(first[np.unique(lower[:-1] + upper[:-1])])


def inner_folds(L: np.ndarray, n_folds: int = 6) -> list[tuple[np.ndarray, np.ndarray]]:
    """Held-in / held-out light indices for validation: ``n_folds``-fold cross-validation.

    The interior lights (:func:`interior_lights`), in the capture's own order (domes list lights
    ring by ring, so each fold samples every ring), are dealt round-robin into ``n_folds`` folds;
    each fold is fitted on all other lights. Every interior light is held out exactly once, so one
    badly predicted photograph weighs the same in every candidate's score. With too few interior
    lights every light is a candidate.
    """
    L = np.asarray(L, dtype=np.float64)
    K = len(L)
    pool = np.flatnonzero(interior_lights(L))
    if len(pool) < n_folds:
        pool = np.arange(K)
    folds = []
    for f in range(min(n_folds, len(pool))):
        out = pool[f::n_folds]
        if len(out) and K - len(out) >= 4:
            folds.append((np.setdiff1d(np.arange(K), out), out))
    return folds


def _sub_moments(mean, cov, idx, C):
    f = (np.asarray(idx)[:, None] * C + np.arange(C)).ravel()
    return mean[f], cov[np.ix_(f, f)]


def _grey_sq(pred_disp: np.ndarray, obs_disp: np.ndarray) -> np.ndarray:
    """Mean squared 8-bit error per light ``(N,)`` of ``(S, N, C)`` display values."""
    d = 255.0 * (np.clip(pred_disp, 0.0, 1.0) - obs_disp)
    return np.mean(np.square(d, dtype=np.float64), axis=(0, 2))


def _cumulative_errors(rep: Representation, q: np.ndarray, obs: np.ndarray, L: np.ndarray) -> np.ndarray:
    r"""Mean squared 8-bit error per light for the first 1..M planes: ``(M, N)``, in one pass.

    With :math:`r^0 = y - b(l)^T c_0` and plane images :math:`g_m = b(l)^T V_m`, the error of the
    first :math:`k` planes is

    .. math:: E_k = \lVert r^0\rVert^2 - 2 \sum_{m \le k} \langle r^0, q_m g_m\rangle
              + \sum_{m, m' \le k} \langle q_m, q_{m'}\rangle \langle g_m, g_{m'}\rangle,

    so every k costs a prefix sum of small matrices instead of a pass over the pixels. Predictions
    are not clipped to [0, 1] here (clipping only lowers the error: the estimate errs high).
    """
    mean_at, comps_at = rep.at(L)  # (N, C), (M, N, C)
    S, N, C = obs.shape
    r0 = (obs - mean_at[None]).astype(np.float64)
    q = q.astype(np.float64)
    g = comps_at.astype(np.float64)
    flat = r0.reshape(S, N * C)
    # each column's sum of squares over the pixels, then over the channels: a reduction over
    # axes (0, 2) of the (S, N, C) array strides across it and took ten times as long
    base = np.einsum("ij,ij->j", flat, flat).reshape(N, C).sum(axis=1)  # (N,)
    Z = (q.T @ flat).reshape(-1, N, C)  # (M, N, C)
    lin = (Z * g).sum(axis=2)  # (M, N)
    Q = q.T @ q  # (M, M)
    G = np.einsum("mnc,knc->nmk", g, g)  # (N, M, M)
    quad = Q[None] * G  # (N, M, M)
    M = g.shape[0]
    # sum over the leading k x k block for every k: row and column prefix sums
    block = np.cumsum(np.cumsum(quad, axis=1), axis=2)[:, np.arange(M), np.arange(M)]  # (N, M)
    E = base[None] - 2.0 * np.cumsum(lin, axis=0) + block.T
    return np.maximum(E, 0.0) * (255.0**2) / (S * C)


def validation_table(cands: list[Candidate], mean: np.ndarray, cov: np.ndarray, sample: np.ndarray,
                     L: np.ndarray, C: int, max_planes: int, *, folds=None) -> list[dict]:
    r"""Held-out error (8-bit grey levels) of every candidate at every plane count up to ``max_planes``.

    Parameters
    ----------
    cands : list of Candidate
    mean, cov : ndarray
        Statistics of the display values of the whole painting over all K lights.
    sample : ndarray (S, K, C)
        Display values of a uniform pixel sample.
    L : ndarray (K, 3)
    C : int
    max_planes : int
        The byte budget at 8 bits per plane.
    folds : list, optional
        :func:`inner_folds` by default.

    Returns
    -------
    list of dict
        One row per candidate: ``candidate``; ``planes`` (plane counts: 1..m for ``lightpca``, the
        fixed count for the classics and ``rbf``); ``mse`` ``(len(planes), n_heldout)``, the mean
        squared error of each held-out light; ``rms`` (pooled over lights) and ``typical``
        (:math:`\sqrt{\exp \overline{\log \mathrm{MSE}_k}}`, the error of a typical held-out light),
        one per plane count.

    Notes
    -----
    Candidates are ranked by ``typical``: a pooled mean is ruled by the one or two photographs a
    fold leaves in a hole of the light pattern (the zenith light of a dome, say), and would rank
    candidates by how they extrapolate into that hole rather than by how they predict lights between
    captured ones.
    """
    rows = validation_rows(cands, mean, cov, sample, L, C, max_planes, folds=folds)
    return [r for r in rows if r is not None]


def validation_rows(cands: list[Candidate], mean: np.ndarray, cov: np.ndarray, sample: np.ndarray,
                    L: np.ndarray, C: int, max_planes: int, *, folds=None,
                    threads: int | None = None) -> list[dict | None]:
    """:func:`validation_table`'s row of each candidate, in order, None where a candidate cannot be built.

    A row depends on its candidate and the shared inputs alone, so the rows of a list split in
    parts and computed apart (in other processes, say) are the rows of the whole list.
    ``threads``: how many threads share the candidates out (default: one a CPU, at most one a
    candidate).
    """
    L = np.asarray(L, dtype=np.float64)
    folds = inner_folds(L) if folds is None else folds
    sample = np.asarray(sample, dtype=np.float32)
    fold_moments = [_sub_moments(mean, cov, tr, C) for tr, _ in folds]
    # the held-in and held-out columns of the sample, cut once for every candidate
    # (np.take: the fancy index sample[:, tr] copied the same values five times as slowly)
    fold_samples = [(np.take(sample, tr, axis=1), np.take(sample, te, axis=1)) for tr, te in folds]
    def row_of(cand: Candidate) -> dict | None:
        per_fold = []
        for (tr, te), (mu, cv), (held_in, obs) in zip(folds, fold_moments, fold_samples, strict=True):
            try:
                if cand.family == "lightpca":
                    basis = cand.basis
                    if basis.kind == "kernel":  # kernels sit on the held-in lights only
                        basis = LightBasis("kernel", sigma=basis.sigma,
                                           centres=tuple(tuple(map(float, v)) for v in L[tr]))
                    m = min(max_planes, basis.size * C)
                    rep, enc = build("lightpca", mu, cv, L[tr], C, basis=basis, ridge=cand.ridge, n_planes=m)
                else:
                    rep, enc = build(cand.family, mu, cv, L[tr], C)
            except (InputError, np.linalg.LinAlgError):
                return None
            q = enc.encode(held_in)
            if cand.family == "lightpca":
                errs = _cumulative_errors(rep, q, obs, L[te])
            else:
                errs = [_grey_sq(predict(rep, q, L[te]), obs)]
            per_fold.append(np.asarray(errs))  # (n_planes, n_te)
        if not per_fold:
            return None
        n = min(len(e) for e in per_fold)
        mse = np.concatenate([e[:n] for e in per_fold], axis=1)  # (n, all held-out lights)
        planes = list(range(1, n + 1)) if cand.family == "lightpca" else [rep.n_planes]
        return {
            "candidate": cand,
            "planes": planes,
            "mse": mse,
            "rms": [float(v) for v in np.sqrt(mse.mean(axis=1))],
            "typical": [float(v) for v in np.sqrt(np.exp(np.log(np.maximum(mse, 1e-12)).mean(axis=1)))],
        }

    # the candidates are independent and their arithmetic is numpy's, which lets go of the GIL:
    # threads share them out (each row is computed as it would be alone; the order is the list's)
    n_threads = max(1, min(len(cands), os.cpu_count() or 1) if threads is None else int(threads))
    if n_threads == 1:
        return [row_of(c) for c in cands]
    with ThreadPoolExecutor(max_workers=n_threads, thread_name_prefix="validation") as pool:
        return list(pool.map(row_of, cands))


def choose(table: list[dict], max_planes: int, target_rms: float | None = None) -> dict:
    """The chosen candidate and plane count from :func:`validation_table` rows, within ``max_planes``.

    With ``target_rms``: the fewest planes whose validation RMS is at most the target (ties: the
    lower RMS); if none reaches it, the lowest RMS (``reached`` False). Without: the lowest RMS,
    then the fewest planes within :data:`PARSIMONY` of it (the model no more than the scene needs).

    Returns
    -------
    dict
        ``candidate``, ``planes``, ``heldout_rms`` (the validation estimate), ``reached``
        (target met, or None without a target), ``best_rms``.
    """
    options = []
    for row in table:
        for m, r in zip(row["planes"], row["typical"], strict=True):
            if m <= max_planes and np.isfinite(r):
                options.append((m, r, row["candidate"]))
    if not options:
        raise InputError(f"no representation fits in {max_planes} bytes per pixel")
    best = min(r for _, r, _ in options)
    if target_rms is not None:
        meeting = [o for o in options if o[1] <= target_rms]
        if meeting:
            m, r, c = min(meeting, key=lambda o: (o[0], o[1]))
            return {"candidate": c, "planes": m, "heldout_rms": r, "reached": True, "best_rms": best}
        m, r, c = min(options, key=lambda o: (o[1], o[0]))
        return {"candidate": c, "planes": m, "heldout_rms": r, "reached": False, "best_rms": best}
    near = [o for o in options if o[1] <= best * (1.0 + PARSIMONY)]
    m, r, c = min(near, key=lambda o: (o[0], o[1]))
    return {"candidate": c, "planes": m, "heldout_rms": r, "reached": None, "best_rms": best}


# ----------------------------------------------------------------------------- the renderer's model


class LightBasisModel:
    """A light-basis asset as a model the renderer evaluates: 8-bit planes in, linear light out.

    ``evaluate({"planes": q (P, M)}, L)`` dequantises ``q * scale + bias``, predicts the display
    values with :func:`predict` and decodes them to linear light for ``colorspace``, so that
    ``paintlight.render`` composes and encodes it like any reflectance model. The function's
    argument is the light's nominal direction (from the painting's centre), as in the fit: RTI
    tools fit a pixel against the directions the ``.lp`` file gives, and so does this family.

    Parameters
    ----------
    rep : Representation
    scale, bias : ndarray (M,)
        Plane dequantisation.
    colorspace : str
    """

    nominal_lights = True

    def __init__(self, rep: Representation, scale: np.ndarray, bias: np.ndarray, colorspace: str):
        self.rep = rep
        self.name = rep.family
        self.scale = np.asarray(scale, dtype=np.float32).reshape(-1)
        self.bias = np.asarray(bias, dtype=np.float32).reshape(-1)
        if self.scale.shape != (rep.n_planes,) or self.bias.shape != (rep.n_planes,):
            raise InputError(f"plane scale and bias must have {rep.n_planes} values")
        self.colorspace = colorspace

    def param_shapes(self, channels: int) -> dict[str, tuple[int, ...]]:
        return {"planes": (self.rep.n_planes,)}

    def coefficients(self, planes: np.ndarray) -> np.ndarray:
        """Float coefficients ``(P, M)`` of stored planes."""
        return np.asarray(planes, dtype=np.float32) * self.scale + self.bias

    def evaluate_display(self, params: dict, L: np.ndarray) -> np.ndarray:
        """Display values ``(P, N, C)`` (unclipped) at nominal directions ``L`` (N, 3)."""
        L = np.asarray(L, dtype=np.float64)
        if L.ndim == 3:  # per-pixel directions were passed: the family is a function of the nominal one
            L = L[0]
        return predict(self.rep, self.coefficients(params["planes"]), L)

    def evaluate(self, params: dict, L: np.ndarray, V=None) -> np.ndarray:
        from paintlight.color import decode

        disp = np.clip(self.evaluate_display(params, L), 0.0, 1.0)
        return decode(disp, self.colorspace).astype(np.float32, copy=False)


def representation_from_meta(light_model: dict, mean: np.ndarray, components: np.ndarray) -> Representation:
    """The :class:`Representation` an asset stores (``light_model`` attrs plus its two arrays)."""
    try:
        return Representation(str(light_model["family"]), LightBasis.from_dict(light_model["basis"]),
                              np.asarray(mean, np.float32), np.asarray(components, np.float32),
                              float(light_model.get("ridge", 0.0)))
    except (KeyError, TypeError) as exc:
        raise InputError(f"bad light model description: {exc}") from None


def surface_maps(model: LightBasisModel, planes: np.ndarray, L: np.ndarray,
                 L_pixel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Normal ``(P, 3)`` and diffuse albedo ``(P, C)`` maps of light-basis pixels (``paintlight.maps``).

    Lambertian photometric stereo on the representation's own linear predictions at the captured
    lights' nominal directions ``L`` (K, 3): the maps follow from the stored asset alone. For lights
    given as positions, ``L_pixel`` (P, K, 3) are the same lights' directions as each pixel sees them
    (paper eq. 1): the prediction is indexed by the nominal direction, the surface is lit from these.
    """
    from paintlight.maps import photometric_stereo

    L = np.asarray(L, dtype=np.float64).reshape(-1, 3)
    planes = np.asarray(planes)
    P = planes.shape[0]
    normals, albedos = [], []
    # pixels in blocks: the per-pixel systems hold float64 (P, K, C) stacks, bounded by the block
    for p0 in range(0, max(P, 1), SURFACE_BLOCK):
        p1 = min(P, p0 + SURFACE_BLOCK)
        lin = model.evaluate({"planes": planes[p0:p1]}, L)
        n, a = photometric_stereo(lin, L if L_pixel is None else L_pixel[p0:p1])
        normals.append(n)
        albedos.append(a)
    return np.concatenate(normals), np.concatenate(albedos)


#: pixels per block of :func:`surface_maps`
SURFACE_BLOCK = 1 << 15
