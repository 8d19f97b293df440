"""Residual PCA across a whole painting, as mergeable partial sums.

What the reflectance model cannot explain (cast shadows, interreflection, sub-surface scattering,
gold) is kept as a residual ``r = observed - model`` of shape ``(P, K, C)`` and compressed by
principal component analysis over all pixels of the painting (paper, section 4). Features are the
``F = K * C`` values of one pixel, flattened from ``(K, C)`` in C order (index ``k * C + c``).

The painting is processed in tiles, so PCA is a reduction: each tile contributes a
:class:`PCAState` (count, shifted first moment, shifted Gram matrix), states :meth:`PCAState.merge`
in any order (Dask tree-reduces them; a refitted tile swaps its part), and
:meth:`PCAState.finalize` diagonalises the covariance once. A second pass, :func:`project`, gives
the per-pixel coefficients. For a few hundred features and millions of pixels this is exact, and
one Gram matrix per tile is much cheaper than an incremental SVD.

How many components to keep is decided from the error the user sees: grey levels of the
sRGB-encoded 8-bit image, measured on a uniform sample of pixels (:class:`PixelSample`,
:func:`reconstruction_curve`, :func:`choose_components`).

The tiled pipeline, in outline (``r`` is a tile's ``paintlight.fit.residuals``, ``obs`` its
linear stack, ``idx`` the tile's global pixel indices ``row * W + col``)::

    state, sample = PCAState.empty(K * C), PixelSample.empty(20000)
    # pass 1, per tile (map), then merge in any order (reduce):
    state = state.merge(PCAState.empty(K * C).update(to_features(r)))
    sample = sample.merge(PixelSample.empty(20000).update(idx, observed=obs, residual=r))
    basis = state.finalize(max_components=DEFAULT_MAX_COMPONENTS)
    k = choose_components(basis, target, sample.arrays["observed"], sample.arrays["residual"])
    basis = basis.truncate(k)
    scale, bias = paintlight.quantize.scale_bias_from_bounds(basis.coeff_lo, basis.coeff_hi, bits)
    # pass 2, per tile: quantize(project(to_features(r), basis), bits, scale, bias)
    residual_mean, residual_basis = basis.for_asset(K, C)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from paintlight.color import encode
from paintlight.errors import InputError

#: default ``--target-rms`` (grey levels on the training lights); the evaluation tunes it
DEFAULT_TARGET_RMS = 2.0
#: default cap on residual components (``choose_components``)
DEFAULT_MAX_COMPONENTS = 16

# Rows per BLAS call in ``update`` and ``project``: float32 products summed over at most this many
# rows keep the relative error of each block near float32's epsilon before the float64
# accumulation, and a block (4096 x 130 float32, 2 MB) stays in the core's cache from its
# centring to its product. Blocks of 32768 rows (17 MB each) went through memory, which two
# workers share.
_BLOCK_ROWS = 1 << 12


def _gram(Y: np.ndarray) -> np.ndarray:
    """``Y^T Y`` as float64, the product formed by BLAS in ``Y``'s precision.

    (``syrk``, which forms one triangle, is no faster than this single-threaded; the pipeline's
    workers run BLAS single-threaded, because threads of several workers compete for the cores.)
    """
    return np.dot(Y.T, Y).astype(np.float64)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _check_keys(d, required: set, optional: set, what: str) -> None:
    keys = set(d)
    if not required <= keys or not keys <= required | optional:
        raise InputError(
            f"{what} arrays have keys {sorted(keys)}; expected {sorted(required)}"
            + (f" and optionally {sorted(optional)}" if optional else "")
        )


def to_features(residual: np.ndarray) -> np.ndarray:
    """Residual stack ``(P, K, C)`` as the PCA's feature matrix ``(P, K * C)`` (C order, a view)."""
    r = np.asarray(residual)
    if r.ndim != 3:
        raise InputError(f"residual stack must be (P, K, C), got shape {r.shape}")
    return r.reshape(r.shape[0], r.shape[1] * r.shape[2])


def _as_matrix(X: np.ndarray, n_features: int, what: str = "X", keep_integers: bool = False,
               keep_float16: bool = False) -> np.ndarray:
    X = np.asarray(X)
    if X.ndim == 3:
        X = X.reshape(X.shape[0], -1)
    if X.ndim != 2 or X.shape[1] != n_features:
        raise InputError(f"{what} must be (N, {n_features}), got shape {X.shape}")
    kept = (X.dtype in (np.float32, np.float64) or (keep_integers and X.dtype.kind in "ui")
            or (keep_float16 and X.dtype == np.float16))
    return X if kept else X.astype(np.float32)


@dataclass(frozen=True)
class ResidualBasis:
    r"""The residual PCA of a painting: what :meth:`PCAState.finalize` returns.

    Attributes
    ----------
    mean : ndarray, float64, (F,)
        Mean residual over all pixels.
    components : ndarray, float64, (M, F)
        Orthonormal principal directions (rows), by decreasing variance. The sign is fixed so that
        each row's largest-magnitude entry is positive, which makes the result independent of the
        order tiles were merged in.
    variances : ndarray, float64, (M,)
        Variance along each component (population normalisation, divided by ``n``): the mean
        squared coefficient over the painting.
    total_variance : float
        Trace of the covariance (all F directions): ``total_variance - variances[:k].sum()`` is
        the mean squared linear reconstruction error per pixel with k components.
    n : int
        Pixels the basis was computed from.
    coeff_lo, coeff_hi : ndarray, float64, (M,)
        Bounds on every pixel's coefficient along each component: the extremes of
        :math:`u_m \cdot (x - \mu)` over the box of per-feature minima and maxima of the residuals
        (so they hold for every pixel, from the reduction alone). The quantiser's range
        (``paintlight.quantize.scale_bias_from_bounds``): no pixel is clamped.
    """

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    total_variance: float
    n: int
    coeff_lo: np.ndarray
    coeff_hi: np.ndarray

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    @property
    def n_features(self) -> int:
        return int(self.mean.shape[0])

    def truncate(self, k: int) -> ResidualBasis:
        """The first ``k`` components (``0 <= k <= M``)."""
        k = _check_k(k, self.n_components)
        return ResidualBasis(
            self.mean,
            self.components[:k],
            self.variances[:k],
            self.total_variance,
            self.n,
            self.coeff_lo[:k],
            self.coeff_hi[:k],
        )

    def for_asset(self, n_lights: int, channels: int, k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(residual_mean (K, C), residual_basis (k, K, C))`` float32, as ``Asset`` holds them."""
        if n_lights * channels != self.n_features:
            raise InputError(
                f"basis has {self.n_features} features, not n_lights * channels = {n_lights} * {channels}"
            )
        k = self.n_components if k is None else _check_k(k, self.n_components)
        mean = self.mean.reshape(n_lights, channels).astype(np.float32)
        basis = self.components[:k].reshape(k, n_lights, channels).astype(np.float32)
        return mean, basis


def _check_k(k, m: int) -> int:
    k = int(k)
    if not 0 <= k <= m:
        raise InputError(f"number of components must be in 0..{m}, got {k}")
    return k


@dataclass(frozen=True, eq=False)
class PCAState:
    r"""Mergeable partial sums for PCA: count, shifted first moment and shifted Gram matrix.

    Attributes
    ----------
    n : int
        Rows accumulated.
    shift : ndarray, float64, (F,) or None
        Per-feature reference ``a`` subtracted before accumulating, so that the Gram matrix of
        nearly-centred values does not lose the covariance to cancellation. ``None`` until the
        first non-empty update, which adopts that batch's mean.
    s1 : ndarray, float64, (F,)
        :math:`\sum_i (x_i - a)`.
    s2 : ndarray, float64, (F, F)
        :math:`\sum_i (x_i - a)(x_i - a)^T`.
    xmin, xmax : ndarray, float64, (F,)
        Per-feature extremes (``+inf`` / ``-inf`` when empty): they bound the coefficients of
        every pixel (:attr:`ResidualBasis.coeff_lo`) without a further pass.

    Notes
    -----
    Two states with shifts :math:`a` and :math:`b` merge exactly by re-centring the second on
    :math:`a`: with :math:`d = b - a`,

    .. math::
        \sum (x - a) = s_1^{(b)} + n_b d, \qquad
        \sum (x - a)(x - a)^T = s_2^{(b)} + s_1^{(b)} d^T + d\, s_1^{(b)T} + n_b\, d d^T .

    :meth:`finalize` then uses :math:`\mu = a + s_1 / n` and
    :math:`\Sigma = (s_2 - s_1 s_1^T / n) / n`; the result does not depend on the shift or on the
    order of merges beyond float rounding.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(100, 4))
    >>> a = PCAState.empty(4).update(X[:30])
    >>> b = PCAState.empty(4).update(X[30:])
    >>> basis = b.merge(a).finalize()
    >>> bool(np.allclose(basis.variances.sum(), X.var(axis=0).sum()))
    True
    """

    n: int
    shift: np.ndarray | None
    s1: np.ndarray
    s2: np.ndarray
    xmin: np.ndarray
    xmax: np.ndarray

    @classmethod
    def empty(cls, n_features: int, shift: np.ndarray | None = None) -> PCAState:
        """A state with no rows, for ``n_features`` features (optionally with a fixed shift)."""
        F = int(n_features)
        if F < 1:
            raise InputError(f"n_features must be >= 1, got {n_features}")
        if shift is not None:
            shift = np.asarray(shift, dtype=np.float64).reshape(-1)
            if shift.shape != (F,):
                raise InputError(f"shift must have {F} values, got {shift.shape[0]}")
            shift = _frozen(shift)
        return cls(
            0,
            shift,
            _frozen(np.zeros(F)),
            _frozen(np.zeros((F, F))),
            _frozen(np.full(F, np.inf)),
            _frozen(np.full(F, -np.inf)),
        )

    @property
    def n_features(self) -> int:
        return int(self.s1.shape[0])

    def update(self, X: np.ndarray, scale: float = 1.0) -> PCAState:
        r"""A new state with the rows of ``scale * X`` added (``X`` ``(N, F)``, or a stack ``(N, K, C)``).

        Products are formed in float32 (in float64 if ``X`` is float64), in blocks of
        :data:`_BLOCK_ROWS` rows, and summed in float64. Integer ``X`` (the stored samples of a
        photograph) is read as it is: with ``scale`` (one over the clip level) the state holds the
        display values, and no float copy of the samples is made.

        Notes
        -----
        Each block :math:`Y = X_b - \tilde a` (:math:`\tilde a`: :math:`a / s` rounded to the
        block's precision) is extended by a column of ones, so that one product
        :math:`[Y, 1]^T [Y, 1]` gives :math:`\sum y y^T`, :math:`\sum y` and the row count in a
        single pass over the block. With :math:`z = s y` and :math:`d = s \tilde a - a`, the sums
        of :math:`s X - a = z + d` are :math:`\sum z + n d` and
        :math:`\sum z z^T + (\sum z) d^T + d (\sum z)^T + n d d^T`. A NaN or infinity anywhere in
        ``X`` makes a diagonal entry of :math:`\sum y y^T` non-finite, which is checked instead of
        every sample. A new state's shift :math:`a` is the mean of a strided subsample: any value
        near the data keeps the sums well conditioned.
        """
        X = _as_matrix(X, self.n_features, keep_integers=True)
        N, F = X.shape
        if N == 0:
            return self
        s = float(scale)
        if not (np.isfinite(s) and s > 0):
            raise InputError(f"scale must be a positive number, got {scale!r}")
        shift = self.shift
        if shift is None:
            shift = _frozen(X[:: max(1, N // 1024)].mean(axis=0, dtype=np.float64) * s)
        dtype = X.dtype if X.dtype == np.float64 else np.dtype(np.float32)
        a = (shift / s).astype(dtype)
        # the blocks are centred on s * a, the shift rounded to the blocks' precision; the sums
        # about the state's own shift follow exactly from d = s * a - shift (zero for float64 data)
        d = a.astype(np.float64) * s - shift
        block = np.empty((min(N, _BLOCK_ROWS), F + 1), dtype=dtype)
        block[:, F] = 1.0
        G = np.zeros((F + 1, F + 1))
        lo, hi = X[0].copy(), X[0].copy()
        for start in range(0, N, _BLOCK_ROWS):  # blocks of rows (not pixels one by one)
            Xb = X[start : start + _BLOCK_ROWS]
            Y = block[: len(Xb)]
            np.subtract(Xb, a, out=Y[:, :F])
            G += _gram(Y)
            # the block's extremes while it is in cache (a pass over the whole X reads it from memory)
            np.minimum(lo, Xb.min(axis=0), out=lo)
            np.maximum(hi, Xb.max(axis=0), out=hi)
        if not np.all(np.isfinite(np.diagonal(G))):
            raise InputError("residuals contain NaN or infinity")
        z1 = G[:F, F] * s  # sum of z = s X - s a over the rows
        s1 = self.s1 + z1 + N * d
        s2 = self.s2 + G[:F, :F] * (s * s) + np.outer(z1, d) + np.outer(d, z1) + N * np.outer(d, d)
        xmin = np.minimum(self.xmin, lo * s)
        xmax = np.maximum(self.xmax, hi * s)
        return PCAState(self.n + N, shift, _frozen(s1), _frozen(s2), _frozen(xmin), _frozen(xmax))

    def merge(self, other: PCAState) -> PCAState:
        """The state of both row sets (exact; order and grouping do not matter beyond rounding)."""
        if not isinstance(other, PCAState):
            raise InputError(f"can only merge a PCAState, got {type(other).__name__}")
        if other.n_features != self.n_features:
            raise InputError(f"cannot merge PCA states of {self.n_features} and {other.n_features} features")
        # An empty side contributes nothing; the other side's shift is as good as any.
        if other.n == 0:
            return self
        if self.n == 0:
            return other
        a = self.shift
        d = other.shift - a
        s1b = other.s1
        s1 = self.s1 + s1b + other.n * d
        s2 = self.s2 + other.s2 + np.outer(s1b, d) + np.outer(d, s1b) + other.n * np.outer(d, d)
        xmin = _frozen(np.minimum(self.xmin, other.xmin))
        xmax = _frozen(np.maximum(self.xmax, other.xmax))
        return PCAState(self.n + other.n, a, _frozen(s1), _frozen(s2), xmin, xmax)

    _ARRAY_KEYS = ("n", "s1", "s2", "xmin", "xmax")

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The state as a flat dict of arrays (for ``np.savez``; :meth:`from_arrays` inverts it).

        Keys ``n``, ``s1``, ``s2``, ``xmin``, ``xmax``, and ``shift`` unless the shift is None.
        """
        out = {"n": np.asarray(self.n, dtype=np.int64)}
        out.update({k: getattr(self, k) for k in self._ARRAY_KEYS[1:]})
        if self.shift is not None:
            out["shift"] = self.shift
        return out

    @classmethod
    def from_arrays(cls, d) -> PCAState:
        """The state :meth:`to_arrays` gave ``d`` (bit-exact).

        Raises
        ------
        InputError
            ``d`` has other keys or misses one (e.g. written by another version of the code).
        """
        _check_keys(d, set(cls._ARRAY_KEYS), {"shift"}, "PCA state")
        arrays = {k: _frozen(np.asarray(d[k], dtype=np.float64)) for k in cls._ARRAY_KEYS[1:]}
        shift = _frozen(np.asarray(d["shift"], dtype=np.float64)) if "shift" in d else None
        return cls(int(d["n"]), shift, **arrays)

    def finalize(self, max_components: int | None = None) -> ResidualBasis:
        """Diagonalise the covariance: the mean and the leading ``max_components`` components."""
        if self.n < 1:
            raise InputError("cannot compute a residual basis from zero pixels")
        F = self.n_features
        M = F if max_components is None else min(int(max_components), F)
        if M < 0:
            raise InputError(f"max_components must be >= 0, got {max_components}")
        n = float(self.n)
        mean = self.shift + self.s1 / n
        cov = (self.s2 - np.outer(self.s1, self.s1) / n) / n
        cov = 0.5 * (cov + cov.T)
        total = float(max(np.trace(cov), 0.0))
        w, V = np.linalg.eigh(cov)
        order = np.argsort(w)[::-1][:M]
        variances = np.clip(w[order], 0.0, None)
        comps = V[:, order].T.copy()
        # Deterministic sign: largest-magnitude entry positive.
        idx = np.argmax(np.abs(comps), axis=1)
        signs = np.sign(comps[np.arange(M), idx])
        signs[signs == 0] = 1.0
        comps *= signs[:, None]
        # Extremes of u . (x - mu) over the box [xmin, xmax]: each term at whichever end is larger.
        lo_dev, hi_dev = self.xmin - mean, self.xmax - mean
        c_lo = np.minimum(comps * lo_dev, comps * hi_dev).sum(axis=1)
        c_hi = np.maximum(comps * lo_dev, comps * hi_dev).sum(axis=1)
        return ResidualBasis(
            _frozen(mean),
            _frozen(comps),
            _frozen(variances),
            total,
            int(self.n),
            _frozen(c_lo),
            _frozen(c_hi),
        )


def replace_shift(state: PCAState, shift: np.ndarray) -> PCAState:
    """The same rows re-centred on another ``shift`` (exact algebra, see :class:`PCAState`)."""
    shift = _frozen(np.asarray(shift, dtype=np.float64).reshape(state.n_features))
    if state.n == 0 or state.shift is None:
        return PCAState(state.n, shift, state.s1, state.s2, state.xmin, state.xmax)
    d = state.shift - shift
    s1 = state.s1 + state.n * d
    s2 = state.s2 + np.outer(state.s1, d) + np.outer(d, state.s1) + state.n * np.outer(d, d)
    return PCAState(state.n, shift, _frozen(s1), _frozen(s2), state.xmin, state.xmax)


def project(X: np.ndarray, basis: ResidualBasis, k: int | None = None) -> np.ndarray:
    r"""Per-pixel coefficients :math:`c = (x - \mu) U_k^T` of rows ``X`` ``(N, F)``: ``(N, k)`` float32.

    Float16 rows are read as they are: each block of rows is widened to float32 as it is
    centred, so no float32 copy of the whole ``X`` is made (one such copy of a 256 x 256 tile is
    34 MB of fresh memory).
    """
    k = basis.n_components if k is None else _check_k(k, basis.n_components)
    X = _as_matrix(X, basis.n_features, keep_float16=True)
    UT = basis.components[:k].astype(np.float32).T
    mu = basis.mean.astype(np.float32)
    out = np.empty((X.shape[0], k), dtype=np.float32)
    block = np.empty((min(X.shape[0], _BLOCK_ROWS), X.shape[1]), dtype=np.float32)
    for start in range(0, X.shape[0], _BLOCK_ROWS):
        Y = block[: min(_BLOCK_ROWS, X.shape[0] - start)]
        # in float32 whatever X's dtype (its rows are rounded to float32 first)
        np.subtract(X[start : start + len(Y)], mu, out=Y, dtype=np.float32)
        out[start : start + len(Y)] = Y @ UT
    return out


def reconstruct(coeffs: np.ndarray, basis: ResidualBasis) -> np.ndarray:
    r"""Residual rows :math:`\mu + c\, U_k` ``(N, F)`` float32 from coefficients ``(N, k)``."""
    coeffs = np.asarray(coeffs, dtype=np.float32)
    k = coeffs.shape[-1]
    _check_k(k, basis.n_components)
    return basis.mean.astype(np.float32) + coeffs @ basis.components[:k].astype(np.float32)


# ----------------------------------------------------------------------------- pixel sample


def _splitmix64(x: np.ndarray) -> np.ndarray:
    # A bijective integer hash: a pixel's sampling key depends only on its global index, so the
    # sample is the same however the painting is tiled and whatever order tiles arrive in.
    z = x.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@dataclass(frozen=True, eq=False)
class PixelSample:
    """A uniform random sample of pixels, mergeable across tiles (bottom-k sampling).

    Every pixel gets the key ``hash(global index + seed)``; the sample is the ``capacity`` pixels
    with the smallest keys. Keys are unique, so the sample is the same for any tiling and any
    merge order: a uniform sample without replacement of the whole painting.

    Attributes
    ----------
    capacity : int
    seed : int
    index : ndarray, int64, (n,)
        Global pixel indices in the sample (sorted by key).
    keys : ndarray, uint64, (n,)
    arrays : dict of str to ndarray
        Per-pixel data, leading axis n (e.g. ``observed`` and ``residual``, each ``(n, K, C)``).
    """

    capacity: int
    seed: int
    index: np.ndarray
    keys: np.ndarray
    arrays: dict

    @classmethod
    def empty(cls, capacity: int = 20000, seed: int = 0) -> PixelSample:
        if int(capacity) < 1:
            raise InputError(f"sample capacity must be >= 1, got {capacity}")
        return cls(int(capacity), int(seed), np.zeros(0, np.int64), np.zeros(0, np.uint64), {})

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def update(self, index: np.ndarray, **arrays: np.ndarray) -> PixelSample:
        """Offer pixels with global indices ``index`` ``(N,)`` and their data (leading axis N)."""
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        for name, a in arrays.items():
            if np.shape(a)[0] != index.shape[0]:
                raise InputError(
                    f"sample array {name!r} has {np.shape(a)[0]} rows for {index.shape[0]} pixels"
                )
        keys = _splitmix64(index + np.int64(self.seed) * np.int64(0x100000001))
        if keys.shape[0] > self.capacity:
            # Only the batch's own bottom-k can survive: select them before copying any data.
            keep = np.argpartition(keys, self.capacity - 1)[: self.capacity]
            index, keys = index[keep], keys[keep]
            arrays = {k: np.asarray(v)[keep] for k, v in arrays.items()}
        return self._combine(index, keys, {k: np.asarray(v) for k, v in arrays.items()})

    def merge(self, other: PixelSample) -> PixelSample:
        if other.capacity != self.capacity or other.seed != self.seed:
            raise InputError("cannot merge pixel samples with different capacity or seed")
        return self._combine(other.index, other.keys, other.arrays)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The sample as a flat dict of arrays (for ``np.savez``; :meth:`from_arrays` inverts it).

        Keys ``capacity``, ``seed``, ``index``, ``keys``, and ``array.<name>`` per data array.
        """
        out = {
            "capacity": np.asarray(self.capacity, dtype=np.int64),
            "seed": np.asarray(self.seed, dtype=np.int64),
            "index": self.index,
            "keys": self.keys,
        }
        out.update({f"array.{name}": a for name, a in self.arrays.items()})
        return out

    @classmethod
    def from_arrays(cls, d) -> PixelSample:
        """The sample :meth:`to_arrays` gave ``d`` (bit-exact).

        Raises
        ------
        InputError
            ``d`` has other keys, misses one, or a data array's length differs from the index's.
        """
        names = [k for k in d if k.startswith("array.")]
        _check_keys(d, {"capacity", "seed", "index", "keys"}, set(names), "pixel sample")
        index = np.asarray(d["index"], dtype=np.int64)
        arrays = {k[len("array."):]: np.asarray(d[k]) for k in names}
        for name, a in arrays.items():
            if a.shape[:1] != index.shape:
                raise InputError(f"sample array {name!r} has {a.shape[:1]} rows for {index.shape[0]} pixels")
        return cls(int(d["capacity"]), int(d["seed"]), index, np.asarray(d["keys"], dtype=np.uint64), arrays)

    def _combine(self, index, keys, arrays) -> PixelSample:
        if len(self) == 0 and not self.arrays:
            names = set(arrays)
        elif index.shape[0] == 0 and not arrays:
            return self
        else:
            names = set(self.arrays)
            if set(arrays) != names:
                raise InputError(f"sample arrays differ: {sorted(names)} vs {sorted(arrays)}")
        all_keys = np.concatenate([self.keys, keys])
        all_index = np.concatenate([self.index, index])
        order = np.argsort(all_keys, kind="stable")[: self.capacity]
        # each kept row is gathered from its own part: no concatenated copy of the data
        ours = order < len(self)
        merged = {}
        for name in names:
            mine, theirs = self.arrays.get(name), np.asarray(arrays[name])
            if mine is None:
                merged[name] = theirs[order - len(self)]
                continue
            if mine.shape[1:] != theirs.shape[1:]:
                raise InputError(f"sample array {name!r} has rows {mine.shape[1:]} and {theirs.shape[1:]}")
            out = np.empty((order.shape[0],) + mine.shape[1:], dtype=np.result_type(mine, theirs))
            out[ours] = mine[order[ours]]
            out[~ours] = theirs[order[~ours] - len(self)]
            merged[name] = out
        return PixelSample(self.capacity, self.seed, all_index[order], all_keys[order], merged)


# ----------------------------------------------------------------------------- how many components

#: values (rows x features) per block of ``reconstruction_curve``: a block's half-dozen temporaries
#: of 256 kB each stay in a core's cache
_CURVE_BLOCK_VALUES = 1 << 16


def reconstruction_curve(
    basis: ResidualBasis,
    observed: np.ndarray,
    residual: np.ndarray,
    colorspace: str = "srgb",
    max_components: int | None = None,
) -> np.ndarray:
    r"""RMS grey-level error of model + mean + k components, for k = 0..kmax, in one pass.

    Parameters
    ----------
    basis : ResidualBasis
    observed : ndarray, (N, K, C)
        Linear observations of a sample of pixels (e.g. :class:`PixelSample`).
    residual : ndarray, (N, K, C)
        Their residuals as ``paintlight.fit.residuals`` gives them; the model's prediction is
        ``observed - residual`` (which equals the observation where a censored sample's
        residual is 0, so censored samples cost nothing, as in the fit).
    colorspace : str
        ``"srgb"`` or ``"linear"``: the encoding the grey levels are measured in.
    max_components : int, optional
        kmax; default all components of ``basis``.

    Returns
    -------
    ndarray, float64, (kmax + 1,)
        ``curve[k]`` is the RMS over samples, lights and channels of
        ``255 * encode(clip(model + mean + sum_{m<k} c_m u_m, 0, 1)) - 255 * encode(observed)``.

    Notes
    -----
    The residual is linear but grey levels are measured after the sRGB encoding, whose slope
    varies 30-fold between dark and light values, so the linear PCA error
    (``total_variance - sum(variances[:k])``) does not predict grey levels. We evaluate the real
    encoded error on a uniform pixel sample instead: exact for the metric up to sampling error
    (relative standard error about ``1 / sqrt(2 N K C)`` of the squared error for N sample pixels).
    """
    observed = np.asarray(observed, dtype=np.float32)
    residual = np.asarray(residual, dtype=np.float32)
    if observed.shape != residual.shape or observed.ndim != 3:
        raise InputError(f"observed {observed.shape} and residual {residual.shape} must both be (N, K, C)")
    N, K, C = observed.shape
    if K * C != basis.n_features:
        raise InputError(f"sample has K * C = {K * C} features, basis has {basis.n_features}")
    kmax = basis.n_components if max_components is None else min(int(max_components), basis.n_components)
    R = residual.reshape(N, K * C)
    obs = observed.reshape(N, K * C)
    coeffs = project(R, basis, kmax)
    U = basis.components[:kmax].astype(np.float32)
    mean = basis.mean.astype(np.float32)
    sq = np.zeros(kmax + 1)
    # blocks of rows whose temporaries stay in the cache and are reused block after block: on
    # the whole sample (tens of MB) every pass over it was fresh memory in a first call (0.7 s
    # in a run, 0.16 s standalone), and each of the 17 passes went through main memory
    rows = max(1, _CURVE_BLOCK_VALUES // max(1, K * C))
    for start in range(0, N, rows):
        stop = min(N, start + rows)
        target = encode(obs[start:stop], colorspace)
        pred = obs[start:stop] - R[start:stop]
        pred += mean
        for k in range(kmax + 1):  # a loop over components, each step vectorised over the block
            if k > 0:
                pred += coeffs[start:stop, k - 1 : k] * U[k - 1]
            err = encode(pred, colorspace)
            err -= target
            e64 = err.ravel().astype(np.float64)
            sq[k] += float(e64 @ e64)
    return 255.0 * np.sqrt(sq / max(1, N * K * C))


def choose_components(
    basis: ResidualBasis,
    target_rms_grey: float = DEFAULT_TARGET_RMS,
    observed: np.ndarray | None = None,
    residual: np.ndarray | None = None,
    *,
    colorspace: str = "srgb",
    max_components: int = DEFAULT_MAX_COMPONENTS,
    curve: np.ndarray | None = None,
    return_curve: bool = False,
):
    """The smallest number of components whose reproduction error meets ``target_rms_grey``.

    Parameters
    ----------
    basis : ResidualBasis
    target_rms_grey : float
        Target RMS in grey levels (8-bit, encoded), on the training lights.
    observed, residual : ndarray, (N, K, C)
        A pixel sample, as for :func:`reconstruction_curve` (not needed if ``curve`` is given).
    colorspace : str
    max_components : int
        Cap: if no count up to it meets the target, the cap is returned ("as much as we allow").
    curve : ndarray, optional
        A precomputed :func:`reconstruction_curve`.
    return_curve : bool
        Also return the curve (k -> RMS), for Figure 12 style charts.

    Returns
    -------
    k : int
        ``0`` when the model plus the mean residual already meets the target (a watercolour).
    curve : ndarray, float64, (kmax + 1,)
        Only if ``return_curve``.
    """
    if not np.isfinite(target_rms_grey) or target_rms_grey < 0:
        raise InputError(f"target RMS must be a non-negative number of grey levels, got {target_rms_grey}")
    if int(max_components) < 0:
        raise InputError(f"max_components must be >= 0, got {max_components}")
    if curve is None:
        if observed is None or residual is None:
            raise InputError("choose_components needs a pixel sample (observed, residual) or a curve")
        curve = reconstruction_curve(basis, observed, residual, colorspace, max_components)
    curve = np.asarray(curve, dtype=np.float64)
    kmax = min(int(max_components), curve.shape[0] - 1)
    ok = np.nonzero(curve[: kmax + 1] <= target_rms_grey)[0]
    k = int(ok[0]) if ok.size else kmax
    return (k, curve) if return_curve else k


def compress(residual: np.ndarray, n_components: int | None = None) -> tuple[ResidualBasis, np.ndarray]:
    """In-memory residual PCA of a whole stack ``(P, K, C)``: ``(basis, coefficients (P, k))``.

    For paintings that fit in memory (tests, evaluation, the web demo); the pipeline does the
    same in tiles with :class:`PCAState` and :func:`project`.
    """
    X = to_features(residual)
    state = PCAState.empty(X.shape[1])
    for start in range(0, X.shape[0], 1 << 18):  # bounded temporaries for large stacks
        state = state.update(X[start : start + (1 << 18)])
    basis = state.finalize(max_components=n_components)
    return basis, project(X, basis)
