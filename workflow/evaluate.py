"""Held-out evaluation of every method: accuracy, bytes per pixel, fit time, stress sweeps.

The protocol (DESIGN.md "Evaluation protocol", docs/architecture.md "Conventions everywhere"):
for each capture, hold out every 6th light starting at index 2
(``paintlight.metrics.holdout_split``), fit each method on the other lights, build the in-memory
:class:`paintlight.asset.Asset` exactly as the pipeline would store it (parameter maps, residual
basis, quantised coefficients), render the held-out directions with ``paintlight.render.relight``
(the same forward model as every other render; no second copy of the maths here), and score the
renders against the photographs with ``paintlight.metrics``.

Methods are named as ``--model`` names them: ``ptm``, ``hsh2``, ``hsh3``, ``diffuse``, ``paper``,
``auto``; a method with residual components kept is ``<model>+k<M>`` (e.g. ``paper+k8``). Each
model is evaluated with 0, a fixed few (4) and the selected number of components
(``paintlight.residual.choose_components`` with its default target).

Everything here is in memory and numpy; captures come either from ``paintlight.synth`` or from a
collection folder (read through ``workflow.capture``). The command lives in
``workflow.cmd_evaluate``; the record in the repository is written by ``bench.evaluation_record``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from paintlight.errors import FitError, InputError, PaintlightError

SCHEMA_VERSION = 1

#: every model the evaluation knows, in the order it reports them
MODELS = ("ptm", "hsh2", "hsh3", "diffuse", "paper", "auto")
#: the models RTI tools have shipped for twenty years; the yardstick for the paper's model
CLASSIC = ("ptm", "hsh2", "hsh3")
#: residual component settings evaluated by default: none, a fixed few, the selected count
DEFAULT_COMPONENTS = (0, 4, "sel")
#: components scanned for the Figure 12 curve (capped at the number of residual features)
FIG12_COMPONENTS = (0, 1, 2, 3, 4, 6, 8, 10, 13, 16, 20, 24)
#: quantisation of the residual coefficient planes, as ``workflow run`` stores them by default
DEFAULT_COEFF_BITS = 8

#: the columns of results.csv (and the keys of every entry of results.json["results"])
RESULT_FIELDS = (
    "capture",  # capture id (folder name, or synthetic id)
    "source",  # "synthetic" or "real"
    "method",  # --model name, with "+k<M>" when residual components are kept
    "model",  # the --model name alone
    "components",  # residual components kept (M)
    "selected",  # True when M was chosen by choose_components (default target)
    "heldout_rms",  # RMS grey levels on the held-out lights (8-bit, encoded)
    "heldout_psnr",  # dB, 20 log10(255 / heldout_rms)
    "heldout_ssim",  # mean SSIM over the held-out light images
    "train_rms",  # RMS grey levels on the training lights (what a fit reports)
    "bytes_per_pixel",  # parameter maps at stored precision + quantised coefficients
    "fit_seconds",  # model fit + residual PCA + projection + quantisation
    "fit_seconds_per_mp",  # fit_seconds per megapixel of the capture (wall clock)
    "fit_cpu_seconds_per_mp",  # the same in CPU seconds of this process (all its threads)
    "pixels",  # pixels fitted (after any subsampling)
    "n_train",  # lights fitted
    "n_test",  # lights held out
    "nonconverged_frac",  # fraction of pixels the fitter flagged not converged
    "nonfinite_frac",  # fraction of rendered held-out samples that were not finite
    "lobe_frac",  # fraction of pixels keeping the specular lobe (paper family), else null
    "error",  # why the method could not be fitted (null when it was)
)

STRESS_FIELDS = (
    "sweep",  # saturation | shadows | noise | lights | spread | metallic
    "knob",  # the paintlight.synth knob the sweep turns
    "value",  # the knob's value
    "x",  # what the chart's x axis shows (e.g. the measured saturated fraction)
    "x_label",
    "method",
    "model",
    "components",
    "heldout_psnr",
    "heldout_rms",
    "clean_psnr",  # the same method on the clean capture
    "psnr_drop_db",  # clean_psnr - heldout_psnr
    "nonfinite_frac",
    "nonconverged_frac",
    "saturated_frac",  # fraction of samples at the clip level in the capture
    "shadowed_frac",  # fraction of samples in cast shadow (synthetic truth)
    "tested_on",  # "own" held-out lights, or the "clean" capture's (noise, lights, spread sweeps)
    "failed",  # fit error, nonfinite > 0, nonconverged > clean + FAIL_NONCONVERGED, drop > FAIL_DROP_DB
)
FAIL_DROP_DB = 3.0
FAIL_NONCONVERGED = 0.05


# --------------------------------------------------------------------------------------------
# captures
# --------------------------------------------------------------------------------------------


@dataclass
class EvalCapture:
    """One capture, in memory, in the kernel's working space.

    Attributes
    ----------
    id : str
    images : ndarray, float32, (K, H, W, C)
        Linear intensity, 1.0 = the sensor's clip level.
    saturated : ndarray, bool, (K, H, W, C)
        True where the raw value reached the capture's saturation level.
    lights : ndarray, (K, 3)
        Unit directions or positions in mm (``light_kind``).
    light_kind : str
    width_mm, height_mm : float or None
    camera_mm : ndarray or None
    colorspace : str
        How the photographs are encoded (metrics are computed in that encoding).
    metadata : dict
    source : str
        ``"synthetic"`` or ``"real"``.
    note : str
        Anything done to the capture before evaluation (e.g. pixel subsampling).
    """

    id: str
    images: np.ndarray
    saturated: np.ndarray
    lights: np.ndarray
    light_kind: str = "directions"
    width_mm: float | None = None
    height_mm: float | None = None
    camera_mm: np.ndarray | None = None
    colorspace: str = "srgb"
    metadata: dict = field(default_factory=dict)
    source: str = "real"
    note: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.images.shape[1]), int(self.images.shape[2])

    @property
    def n_lights(self) -> int:
        return int(self.images.shape[0])

    def subsample(self, max_pixels: int | None) -> EvalCapture:
        """Keep every s-th row and column so that at most ``max_pixels`` remain.

        Striding (not averaging) keeps every kept sample exactly as photographed, saturation
        included; the physical extent (``width_mm``, ``height_mm``) is unchanged, so per-pixel
        light directions stay right.
        """
        H, W = self.shape
        stride = sample_stride(H, W, max_pixels)
        if stride is None:
            return self
        s, o = stride
        images = np.ascontiguousarray(self.images[:, o::s, o::s])
        sat = np.ascontiguousarray(self.saturated[:, o::s, o::s])
        note = (self.note + "; " if self.note else "") + sample_note(H, W, s)
        return EvalCapture(
            self.id,
            images,
            sat,
            self.lights,
            self.light_kind,
            self.width_mm,
            self.height_mm,
            self.camera_mm,
            self.colorspace,
            dict(self.metadata),
            self.source,
            note,
        )


def sample_stride(H: int, W: int, max_pixels: int | None) -> tuple[int, int] | None:
    """``(s, o)``: keep rows and columns ``o, o + s, ...`` so at most ``max_pixels`` remain.

    ``s = ceil(sqrt(H W / max_pixels))`` and ``o = s // 2`` (the middle of each s x s block); None
    when the capture is small enough to keep whole.
    """
    if not max_pixels or H * W <= max_pixels:
        return None
    s = int(math.ceil(math.sqrt(H * W / max_pixels)))
    return s, s // 2


def sample_note(H: int, W: int, s: int) -> str:
    """The statement of the pixel sample that goes into the capture's note and the results."""
    o = s // 2
    h, w = len(range(o, H, s)), len(range(o, W, s))
    return f"rows and columns subsampled with stride {s} ({W} x {H} -> {w} x {h} px)"


def from_synth(sc, colorspace: str | None = None) -> EvalCapture:
    """An :class:`EvalCapture` from a ``paintlight.synth.SynthCapture``.

    The synthetic images are already linear float in [0, 1], clipped at 1.0; samples at 1.0 are
    the saturated ones. Scores are computed in the encoding the capture is written in on disk
    (sRGB for 8/16-bit files, linear for EXR), as they would be for the files.
    """
    images = np.asarray(sc.images, dtype=np.float32)
    if "saturated" in getattr(sc, "truth", {}):
        sat = np.asarray(sc.truth["saturated"], dtype=bool)
        if sat.shape != images.shape:
            sat = images >= 1.0
    else:
        sat = images >= 1.0
    if colorspace is None:
        colorspace = "linear" if getattr(sc, "file_format", "png8") == "exr" else "srgb"
    return _capture_of(sc, images, sat, colorspace, "synthetic")


def _capture_of(src, images: np.ndarray, saturated: np.ndarray, colorspace: str, source: str) -> EvalCapture:
    """An :class:`EvalCapture` of these images with ``src``'s id, lights, geometry and metadata.

    ``src`` is a ``paintlight.synth.SynthCapture`` or a ``workflow.capture.CaptureSpec`` (both
    have ``id``, ``lights``, ``light_kind``, ``width_mm``, ``height_mm``, ``camera_mm``,
    ``metadata``).
    """
    cam = None if src.camera_mm is None else np.asarray(src.camera_mm, dtype=np.float64)
    return EvalCapture(
        id=src.id,
        images=images,
        saturated=saturated,
        lights=np.asarray(src.lights, dtype=np.float64),
        light_kind=src.light_kind,
        width_mm=src.width_mm,
        height_mm=src.height_mm,
        camera_mm=cam,
        colorspace=colorspace,
        metadata=dict(src.metadata or {}),
        source=source,
    )


def load_folder(
    folder: Path, source: str = "real", *, drop_below_horizon: bool = False, max_pixels: int | None = None
) -> EvalCapture:
    """Read one capture folder (``.lp`` + images, optional ``capture.toml``) into memory.

    With ``max_pixels``, a larger capture is read as the pixel sample :meth:`EvalCapture.subsample`
    would keep (every s-th row and column, :func:`sample_stride`), and only the sample is ever
    held: TIFF files are read band by band (``workflow.imageio.iter_bands``), other formats one
    decoded image at a time. The capture's note states the sample.

    Validation is ``workflow.capture.validate_capture`` and decoding ``workflow.imageio.read_image``
    (the code ``workflow ingest`` runs), so a bad folder fails here with the message it would fail
    with there. Values are normalised so that the capture's ``saturation`` level is 1.0 and
    linearised with ``paintlight.color.decode``; samples at or above ``saturation`` are flagged
    saturated. ``drop_below_horizon`` leaves out lights with z <= 0, as ``workflow ingest
    --drop-below-horizon`` does.
    """
    from paintlight.color import decode
    from workflow import capture as wcap
    from workflow import imageio

    spec = wcap.validate_capture(Path(folder), drop_below_horizon=drop_below_horizon)
    H, W = spec.height, spec.width
    stride = sample_stride(H, W, max_pixels)
    s, o = stride or (1, 0)
    rows, cols = range(o, H, s), range(o, W, s)
    images = np.empty((spec.n_lights, len(rows), len(cols), spec.channels), np.float32)
    sat = np.empty(images.shape, bool)
    level = float(spec.saturation)

    def keep(i: int, r0: int, band: np.ndarray) -> None:
        # the sampled rows of a band that starts at row r0, sampled columns
        first = r0 + (-(r0 - o) % s) if r0 > o else o
        sel = band[first - r0::s, o::s]
        if sel.shape[0]:
            out = slice((first - o) // s, (first - o) // s + sel.shape[0])
            a = sel[..., None] if sel.ndim == 2 else sel
            sat[i, out] = a >= level
            images[i, out] = decode(np.minimum(a.astype(np.float32) / level, 1.0), spec.colorspace)

    for i, path in enumerate(spec.image_paths):  # one image (or band) at a time
        if stride is None:
            keep(i, 0, imageio.read_image(path)[0])
        else:
            band_rows = s * max(1, 256 // s)
            for r0, band in imageio.iter_bands(path, band_rows):
                keep(i, r0, band)
    cap = _capture_of(spec, images, sat, spec.colorspace, source)
    if spec.dropped_lights:
        cap.note = "left out below the horizon: " + ", ".join(spec.dropped_lights)
    if stride is not None:
        cap.note = (cap.note + "; " if cap.note else "") + sample_note(H, W, s)
    return cap


def load_collection(
    collection: Path, source: str = "real", only: Sequence[str] | None = None, max_pixels: int | None = None
) -> list:
    """Every capture of a collection (``workflow.capture.discover_collection``), in name order.

    ``max_pixels``: each larger capture is read as its stated pixel sample (:func:`load_folder`).

    A folder that looks like a capture but is not (images, no ``.lp``) is an error here, as in
    ``workflow ingest``.
    """
    from workflow import capture as wcap

    folders, problems = wcap.discover_collection(collection)
    if problems:
        raise problems[0]
    if only:
        folders = [p for p in folders if p.name in set(only)]
        if not folders:
            raise InputError(
                f"none of the captures {', '.join(only)} is in the collection", path=str(collection)
            )
    return [load_folder(p, source=source, max_pixels=max_pixels) for p in folders]


# --------------------------------------------------------------------------------------------
# methods
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MethodSpec:
    """A model and a residual-components rule: a fixed count, or ``None`` for "selected"."""

    model: str
    components: int | None

    @property
    def label(self) -> str:
        if self.components is None:
            return f"{self.model}+sel"
        return self.model if self.components == 0 else f"{self.model}+k{self.components}"


def method_name(model: str, components: int) -> str:
    """``paper`` for no residual, ``paper+k8`` with eight components."""
    return model if components == 0 else f"{model}+k{components}"


def parse_methods(
    methods: Iterable[str] | None = None, components: Iterable[int | str] = DEFAULT_COMPONENTS
) -> list[MethodSpec]:
    """Method specs from ``--methods`` words.

    A bare model name (``paper``) expands to every setting in ``components``; ``paper+k4`` is
    four components exactly; ``paper+sel`` the selected count. Comma-separated lists are split.
    """
    words: list[str] = []
    for m in methods or MODELS:
        words.extend(w.strip() for w in str(m).split(",") if w.strip())
    comps: list[int | None] = []
    for c in components:
        c = str(c).strip()
        comps.append(None if c in ("sel", "selected", "auto") else int(c))
    specs: list[MethodSpec] = []
    for w in words:
        base, _, suffix = w.partition("+")
        if base not in MODELS:
            raise InputError(
                f"unknown method {w!r}: models are {', '.join(MODELS)} (optionally +k<M> or +sel)"
            )
        if not suffix:
            new = [MethodSpec(base, c) for c in comps]
        elif suffix in ("sel", "selected"):
            new = [MethodSpec(base, None)]
        elif suffix.startswith("k") and suffix[1:].isdigit():
            new = [MethodSpec(base, int(suffix[1:]))]
        else:
            raise InputError(f"bad method {w!r}: use <model>, <model>+k<M> or <model>+sel")
        specs.extend(s for s in new if s not in specs)
    return specs


# --------------------------------------------------------------------------------------------
# storage: bytes per pixel and the precision an asset is stored at
# --------------------------------------------------------------------------------------------


def bytes_per_pixel(params: dict[str, np.ndarray], n_components: int, coeff_bits: int | None) -> float:
    """Bytes per pixel of an asset as the catalog stores it (``catalog.store``'s definition).

    The uncompressed per-pixel arrays at their stored dtypes: each parameter map (``(H, W,
    *trailing)``) at ``catalog.store.storage_dtype`` times its trailing size, plus ``n_components``
    coefficient planes at ``coeff_bits``; the per-painting residual basis and mean are not counted
    (they do not grow with the image). Computed by ``catalog.store.planned_bytes_per_pixel``, the
    function the catalog records, so the two never disagree.
    """
    from catalog import store

    shapes = {k: tuple(np.shape(v)[2:]) for k, v in params.items()}
    dtypes = {k: np.asarray(v).dtype for k, v in params.items()}
    return float(store.planned_bytes_per_pixel(shapes, int(n_components), coeff_bits, dtypes))


def at_stored_precision(params: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Parameter maps as a stored asset gives them back (``catalog.store.as_stored`` then
    ``as_loaded``: ``kd``, ``ks``, ``normal`` rounded to float16, normals renormalised).

    The residual is computed against these, and the held-out renders are made from them, exactly
    as ``workflow run`` does: the accuracy reported is the accuracy of the stored asset.

    Raises
    ------
    FitError
        A map that does not fit its storage dtype (the catalog refuses to store it, so the method
        has no asset): the message names the map, the number of pixels and the largest value.
    """
    from catalog.store import as_loaded, as_stored, storage_dtype

    for n, v in params.items():
        v = np.asarray(v)
        dt = storage_dtype(n, v.dtype)
        if dt.kind == "f" and v.dtype.kind == "f":
            big = ~(np.abs(v) <= np.finfo(dt).max)  # also catches NaN
            if big.any():
                raise FitError(
                    f"parameter {n!r} is outside the {dt.name} storage range at "
                    f"{int(big.reshape(big.shape[0], -1).any(axis=1).sum())} pixels "
                    f"(largest {float(np.nanmax(np.abs(v))):.3g}): the asset cannot be stored"
                )
    return as_loaded({n: as_stored(n, np.asarray(v)) for n, v in params.items()})


# --------------------------------------------------------------------------------------------
# the evaluation of one capture
# --------------------------------------------------------------------------------------------


Progress = Callable[[str, int, int], None]


def _noop(stage: str, done: int, total: int) -> None:
    return None


def _stack(images: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(K, H, W, C) -> (P, k, C) for the lights ``idx``."""
    K, H, W, C = images.shape
    return np.ascontiguousarray(np.moveaxis(images[idx], 0, 2).reshape(H * W, len(idx), C))


@dataclass
class _Geometry:
    dirs_nominal: np.ndarray  # (K, 3) unit, from the painting's centre
    L: np.ndarray  # (K, 3) or (P, K, 3)
    V: np.ndarray | None  # None, (3,) or (P, 3)


def _geometry(cap: EvalCapture) -> _Geometry:
    from paintlight import geometry

    H, W = cap.shape
    if cap.light_kind == "positions":
        rows, cols = np.divmod(np.arange(H * W), W)
        xy = geometry.pixel_positions_mm(rows, cols, H, W, cap.width_mm, cap.height_mm)
        L = geometry.light_directions(cap.lights, "positions", xy)
        nominal = geometry.light_directions(cap.lights, "positions", None)
        V = None if cap.camera_mm is None else geometry.view_directions(cap.camera_mm, xy)
    else:
        L = geometry.light_directions(cap.lights, "directions", None)
        nominal = L
        V = None
    return _Geometry(
        np.asarray(nominal, dtype=np.float32),
        np.asarray(L, dtype=np.float32),
        None if V is None else np.asarray(V, dtype=np.float32),
    )


def _take_lights(L: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return L[idx] if L.ndim == 2 else np.ascontiguousarray(L[:, idx])


def _build_asset(
    cap: EvalCapture, model_name: str, maps: dict, train: np.ndarray, geo: _Geometry, basis, k: int, coeffs_q
):
    """The in-memory asset ``workflow run`` would store for this fit and ``k`` components."""
    from paintlight import geometry
    from paintlight.asset import Asset

    C = cap.images.shape[3]
    dirs = geo.dirs_nominal[train]
    # as workflow run stores it: the residual mean always, and k components
    mean, comps = basis.for_asset(len(train), C, k)
    if k == 0:
        comps = None
    return Asset(
        model=model_name,
        params=maps,
        light_dirs=dirs,
        light_kind=cap.light_kind,
        light_positions_mm=(
            np.asarray(cap.lights[train], dtype=np.float32) if cap.light_kind == "positions" else None
        ),
        rig=geometry.rig_kind(dirs),
        width_mm=cap.width_mm,
        height_mm=cap.height_mm,
        camera_mm=None if cap.camera_mm is None else np.asarray(cap.camera_mm, dtype=np.float32),
        colorspace=cap.colorspace,
        residual_mean=mean,
        residual_basis=comps,
        coeffs=coeffs_q if k > 0 else None,
        metadata=dict(cap.metadata),
    )


def _render(asset, lights: np.ndarray) -> np.ndarray:
    """Render ``lights`` (N, 3) with ``paintlight.render.relight`` -> (P, N, C).

    Each light is given in the capture's own convention (direction or position in mm), exactly as
    ``catalog render --light`` gives it.
    """
    from paintlight import render

    out = []
    for light in lights:  # one render per held-out light, each vectorised over the painting
        img = render.relight(asset, np.asarray(light, dtype=np.float64))
        img = np.asarray(img, dtype=np.float32)
        out.append(img.reshape(-1, img.shape[-1]))
    return np.stack(out, axis=1)


def _score(pred: np.ndarray, obs: np.ndarray, cap: EvalCapture, H: int, W: int) -> dict:
    """RMS grey levels, PSNR and mean SSIM of (P, k, C) renders against the photographs."""
    from paintlight import metrics

    finite = np.isfinite(pred)
    nonfinite = float(1.0 - finite.mean())
    # a non-finite render is scored as black, so it counts against the method instead of
    # poisoning the mean (and it is reported as nonfinite_frac)
    pred = np.where(finite, pred, 0.0).astype(np.float32)
    rms = float(metrics.rms_grey(pred, obs, cap.colorspace))
    psnr = float(metrics.psnr(pred, obs, cap.colorspace))
    C = pred.shape[2]
    a = np.moveaxis(pred.reshape(H, W, -1, C), 2, 0)
    b = np.moveaxis(obs.reshape(H, W, -1, C), 2, 0)
    ss = float(metrics.ssim(a, b, cap.colorspace))
    return {"rms": rms, "psnr": psnr, "ssim": ss, "nonfinite_frac": nonfinite}


def evaluate_capture(
    cap: EvalCapture,
    specs: Sequence[MethodSpec],
    *,
    holdout_every: int = 6,
    holdout_first: int = 2,
    coeff_bits: int = DEFAULT_COEFF_BITS,
    target_rms: float | None = None,
    fig12_model: str | None = "paper",
    fig12_components: Sequence[int] = FIG12_COMPONENTS,
    sample_pixels: int = 20000,
    record_errors: bool = False,
    dedupe: bool = True,
    test_capture: EvalCapture | None = None,
    progress: Progress = _noop,
) -> tuple[list[dict], list[dict]]:
    """Fit, render and score every method on one capture.

    Parameters
    ----------
    cap : EvalCapture
    specs : sequence of MethodSpec
    holdout_every, holdout_first : int
        The held-out split, ``paintlight.metrics.holdout_split(K, every, first)``.
    coeff_bits : int
        Quantisation of the residual coefficient planes (8 or 16).
    target_rms : float, optional
        Target of ``choose_components`` for the "selected" methods (grey levels on the training
        lights); default ``paintlight.residual.DEFAULT_TARGET_RMS``.
    fig12_model : str or None
        The model whose held-out RMS is also scanned against ``fig12_components`` (the paper's
        Figure 12); None skips the scan.
    sample_pixels : int
        Training-light RMS (and the component selection) use this many evenly spread pixels, via
        ``paintlight.residual.reconstruction_curve``.
    record_errors : bool
        A method that cannot be fitted or scored (e.g. ``FitError``: fewer lights than
        parameters; parameters outside the storage range) gives rows with ``error`` set and no
        scores instead of raising (the stress sweeps count it as a failure).
    dedupe : bool
        When the selected count equals a fixed count also asked for, report one row (flagged
        ``selected``) instead of two identical ones (charts show one point per method).
    test_capture : EvalCapture, optional
        Score against the held-out lights of this capture instead (same painting and pixels,
        other lights: the stress sweeps fit a narrow-spread or few-light capture and test it on
        the full rig's held-out lights, which is where such a fit fails). ``cap`` is still fitted
        on its own training split only.

    Returns
    -------
    rows : list of dict
        One entry per method (keys :data:`RESULT_FIELDS`).
    fig12 : list of dict
        ``{"capture", "model", "components": [...], "heldout_rms": [...], "train_rms": [...],
        "bytes_per_pixel": [...], "selected": k, ...}`` for ``fig12_model`` (empty if not fitted).

    Notes
    -----
    ``fit_seconds`` is the model fit plus, for ``+k`` methods, the residuals, the PCA (Gram
    partial sums and eigendecomposition), the component selection, the projection and the
    quantisation: everything ``workflow run`` computes to produce the asset, without I/O.
    The training RMS of a ``+k`` method is measured before quantisation (the held-out numbers are
    after it, on the asset as stored).
    """
    from paintlight import metrics, residual

    if target_rms is None:
        target_rms = residual.DEFAULT_TARGET_RMS
    K = cap.n_lights
    train, test = metrics.holdout_split(K, every=holdout_every, first=holdout_first)
    train = np.asarray(train, dtype=np.intp)
    test = np.asarray(test, dtype=np.intp)
    if len(test) == 0:
        raise InputError(
            f"capture {cap.id!r} has {K} lights: too few to hold any out (every {holdout_every})"
        )
    test_idx = None
    if test_capture is not None:
        test_idx = metrics.holdout_split(test_capture.n_lights, every=holdout_every, first=holdout_first)[1]
    ctx = _Context(cap, train, test, coeff_bits, float(target_rms), sample_pixels, test_capture, test_idx)

    by_model: dict[str, list[MethodSpec]] = {}
    for s in specs:
        by_model.setdefault(s.model, []).append(s)
    rows: list[dict] = []
    fig12: list[dict] = []
    for mi, (model_name, mspecs) in enumerate(by_model.items()):
        progress(f"{cap.id}: {model_name}", mi, len(by_model))
        try:
            run = _ModelRun(ctx, model_name, mspecs, fig12_components if model_name == fig12_model else ())
            rows.extend(run.rows(dedupe))
        except Exception as exc:  # noqa: BLE001 - in record mode any failure to fit is a result
            if not record_errors:
                raise
            rows.extend(_error_rows(ctx, model_name, mspecs, exc))
            continue
        if model_name == fig12_model:
            f = run.fig12()
            if f is not None:
                fig12.append(f)
    progress(f"{cap.id}: done", len(by_model), len(by_model))
    return rows, fig12


def _error_rows(ctx, model_name: str, specs: Sequence[MethodSpec], exc: Exception) -> list[dict]:
    out = {}
    for s in specs:
        k = 0 if s.components is None else int(s.components)
        name = method_name(model_name, k) if s.components is not None else f"{model_name}+sel"
        out[name] = {f: None for f in RESULT_FIELDS} | {
            "capture": ctx.cap.id,
            "source": ctx.cap.source,
            "method": name,
            "model": model_name,
            "components": k,
            "selected": s.components is None,
            "pixels": ctx.P,
            "n_train": len(ctx.train),
            "n_test": len(ctx.test),
            "error": str(exc) if isinstance(exc, PaintlightError) else f"{type(exc).__name__}: {exc}",
        }
    return list(out.values())


class _Context:
    """What every method on one capture shares: the split, the stacks, the geometry, a sample."""

    def __init__(
        self,
        cap: EvalCapture,
        train,
        test,
        coeff_bits: int,
        target_rms: float,
        sample_pixels: int,
        test_capture: EvalCapture | None = None,
        test_idx=None,
    ):
        self.cap = cap
        self.H, self.W = cap.shape
        self.P = self.H * self.W
        self.train, self.test = train, test
        self.coeff_bits = coeff_bits
        self.target_rms = target_rms
        self.geo = _geometry(cap)
        self.S_tr = _stack(cap.images, train).astype(np.float32)
        self.M_tr = _stack(cap.saturated, train)
        if test_capture is None:
            self.S_te = _stack(cap.images, test).astype(np.float32)
            self.test_lights = np.asarray(cap.lights[test], dtype=np.float64)
        else:  # scored against another capture of the same painting (same pixels, other lights)
            if test_capture.shape != cap.shape or test_capture.light_kind != cap.light_kind:
                raise InputError("the test capture must have the same size and kind of lights")
            self.test = np.asarray(test_idx, dtype=np.intp)
            self.S_te = _stack(test_capture.images, self.test).astype(np.float32)
            self.test_lights = np.asarray(test_capture.lights[self.test], dtype=np.float64)
        self.L_tr = _take_lights(self.geo.L, train)
        # an evenly spread pixel sample for the training RMS and the component selection
        self.samp = np.unique(np.linspace(0, self.P - 1, min(self.P, sample_pixels)).round().astype(np.int64))
        self.O_s = self.S_tr[self.samp]


class _ModelRun:
    """One model fitted on one capture, and the assets built from it with 0..M components."""

    def __init__(self, ctx: _Context, model_name: str, specs: Sequence[MethodSpec], fig12_components):
        from paintlight import fit as pfit
        from paintlight import metrics, residual
        from paintlight.models import get_model

        self.ctx, self.model_name, self.specs = ctx, model_name, list(specs)
        self.fig12_components = tuple(fig12_components)
        cap = ctx.cap
        model = get_model(model_name)
        t0, c0 = time.perf_counter(), time.process_time()
        fr = model.fit(ctx.S_tr, ctx.L_tr, V=ctx.geo.V, saturated=ctx.M_tr)
        self.t_fit, self.c_fit = time.perf_counter() - t0, time.process_time() - c0
        conv = np.asarray(fr.diagnostics.get("converged", np.ones(ctx.P, bool)), dtype=bool)
        self.nonconverged = float(1.0 - conv.mean())
        lobe = fr.params.get("lobe")
        self.lobe_frac = None if lobe is None else float(np.mean(np.asarray(lobe) > 0))
        # the residual is taken against the parameters as stored (what the renderer will see)
        flat = at_stored_precision(fr.params)
        self.maps = {n: v.reshape((ctx.H, ctx.W) + v.shape[1:]) for n, v in flat.items()}
        t0, c0 = time.perf_counter(), time.process_time()
        R = pfit.residuals(model, flat, ctx.S_tr, ctx.L_tr, V=ctx.geo.V, saturated=ctx.M_tr)
        self.X = residual.to_features(np.asarray(R, dtype=np.float32))
        R_s = self.X[ctx.samp].reshape(ctx.O_s.shape)
        wanted = [s.components or 0 for s in self.specs] + list(self.fig12_components)
        kmax = min(self.X.shape[1], max(wanted + [residual.DEFAULT_MAX_COMPONENTS]))
        self.basis = residual.PCAState.empty(self.X.shape[1]).update(self.X).finalize(max_components=kmax)
        self.curve = residual.reconstruction_curve(self.basis, ctx.O_s, R_s, cap.colorspace)
        self.k_sel = int(
            residual.choose_components(
                self.basis,
                ctx.target_rms,
                curve=self.curve,
                max_components=min(residual.DEFAULT_MAX_COMPONENTS, self.basis.n_components),
            )
        )
        self.t_pca, self.c_pca = time.perf_counter() - t0, time.process_time() - c0
        # training RMS of the model alone: the prediction is observed - residual (censored: 0)
        self.train_rms_model = float(metrics.rms_grey(ctx.O_s - R_s, ctx.O_s, cap.colorspace))
        self._sample_coeffs = residual.project(self.X[ctx.samp], self.basis, self.basis.n_components)
        self._cache: dict[int, dict] = {}

    def asset(self, k: int):
        """The asset with ``k`` components, quantised as stored; and the seconds it took."""
        from paintlight import quantize as pq
        from paintlight import residual

        ctx = self.ctx
        t0, c0 = time.perf_counter(), time.process_time()
        q = None
        if k > 0:
            coeffs = residual.project(self.X, self.basis, k).reshape(ctx.H, ctx.W, k)
            # plane ranges from the pixel sample's coefficients, as workflow run sets them
            scale, bias = pq.scale_bias_from_sample(self._sample_coeffs[:, :k], ctx.coeff_bits)
            q = pq.quantize(coeffs, ctx.coeff_bits, scale, bias)
        t = (time.perf_counter() - t0, time.process_time() - c0)
        return _build_asset(ctx.cap, self.model_name, self.maps, ctx.train, ctx.geo, self.basis, k, q), t

    def score(self, k: int) -> dict:
        if k not in self._cache:
            ctx = self.ctx
            asset, t_proj = self.asset(k)
            sc = _score(_render(asset, ctx.test_lights), ctx.S_te, ctx.cap, ctx.H, ctx.W)
            self._cache[k] = {
                "score": sc,
                "train_rms": float(self.curve[k]),
                # every asset keeps the residual mean, so the PCA is part of every fit
                "fit_seconds": self.t_fit + self.t_pca + t_proj[0],
                "fit_cpu_seconds": self.c_fit + self.c_pca + t_proj[1],
                "bpp": bytes_per_pixel(self.maps, k, ctx.coeff_bits),
            }
        return self._cache[k]

    def rows(self, dedupe: bool = True) -> list[dict]:
        ctx = self.ctx
        seen: dict[str, dict] = {}
        out = []
        for s in self.specs:
            k = self.k_sel if s.components is None else int(s.components)
            k = min(k, self.basis.n_components)
            name = method_name(self.model_name, k)
            if dedupe and name in seen:  # a fixed count the selection also chose: one point, flagged
                seen[name]["selected"] = seen[name]["selected"] or s.components is None
                continue
            r = self.score(k)
            row = {
                "capture": ctx.cap.id,
                "source": ctx.cap.source,
                "method": name,
                "model": self.model_name,
                "components": k,
                "selected": s.components is None,
                "heldout_rms": r["score"]["rms"],
                "heldout_psnr": r["score"]["psnr"],
                "heldout_ssim": r["score"]["ssim"],
                "train_rms": r["train_rms"],
                "bytes_per_pixel": r["bpp"],
                "fit_seconds": r["fit_seconds"],
                "fit_seconds_per_mp": r["fit_seconds"] / (ctx.P / 1e6),
                "fit_cpu_seconds_per_mp": r["fit_cpu_seconds"] / (ctx.P / 1e6),
                "pixels": ctx.P,
                "n_train": len(ctx.train),
                "n_test": len(ctx.test),
                "nonconverged_frac": self.nonconverged,
                "nonfinite_frac": r["score"]["nonfinite_frac"],
                "lobe_frac": self.lobe_frac,
                "error": None,
            }
            seen[name] = row
            out.append(row)
        return out

    def fig12(self) -> dict | None:
        """Held-out RMS against components kept, in one pass (``paintlight.render.component_curve``)."""
        from paintlight import render

        if not self.fig12_components:
            return None
        ctx = self.ctx
        kmax = min(max(self.fig12_components), self.basis.n_components)
        asset, _ = self.asset(kmax)
        cc = render.component_curve(asset, ctx.test_lights, ctx.S_te, colorspace=ctx.cap.colorspace)
        ks = sorted({k for k in self.fig12_components if k <= kmax} | {min(self.k_sel, kmax)})
        held = [float(cc["rms"][k]) for k in ks]
        return {
            "capture": ctx.cap.id,
            "source": ctx.cap.source,
            "model": self.model_name,
            "components": ks,
            "heldout_rms": held,
            "train_rms": [float(self.curve[k]) for k in ks],
            "heldout_rms_model_only": float(cc["model_only"]),
            "train_rms_model_only": self.train_rms_model,
            "bytes_per_pixel": [bytes_per_pixel(self.maps, k, ctx.coeff_bits) for k in ks],
            "selected": self.k_sel,
            "target_rms": ctx.target_rms,
        }


# --------------------------------------------------------------------------------------------
# summaries
# --------------------------------------------------------------------------------------------


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points not dominated in (fewer bytes, higher PSNR), by increasing bytes.

    A point is on the front when no other point has bytes <= and PSNR >= with one strict.
    """
    order = sorted(range(len(points)), key=lambda i: (points[i][0], -points[i][1]))
    front: list[int] = []
    best = -math.inf
    for i in order:
        if points[i][1] > best:
            front.append(i)
            best = points[i][1]
    return front


def summarise(rows: Sequence[dict]) -> list[dict]:
    """Per capture: the best method, the best classic (PTM/HSH, no residual) and the margins.

    ``margin_db`` is the best method's PSNR minus the best classic method's.
    ``best_at_classic_bytes`` is the best non-classic method using no more bytes per pixel than
    that classic method, and ``margin_at_classic_bytes_db`` its PSNR lead (negative: it loses).
    """
    out = []
    for cap in dict.fromkeys(r["capture"] for r in rows):
        rs = [r for r in rows if r["capture"] == cap and r.get("heldout_psnr") is not None]
        if not rs:
            continue
        best = max(rs, key=lambda r: r["heldout_psnr"])
        classic = [r for r in rs if r["model"] in CLASSIC and r["components"] == 0]
        entry = {
            "capture": cap,
            "source": rs[0]["source"],
            "best_method": best["method"],
            "best_psnr": best["heldout_psnr"],
            "best_rms": best["heldout_rms"],
            "best_bytes_per_pixel": best["bytes_per_pixel"],
        }
        if classic:
            bc = max(classic, key=lambda r: r["heldout_psnr"])
            entry.update(
                best_classic=bc["method"],
                best_classic_psnr=bc["heldout_psnr"],
                best_classic_bytes_per_pixel=bc["bytes_per_pixel"],
                margin_db=best["heldout_psnr"] - bc["heldout_psnr"],
            )
            ours = [
                r
                for r in rs
                if r["model"] not in CLASSIC and r["bytes_per_pixel"] <= bc["bytes_per_pixel"] + 1e-9
            ]
            if ours:
                bo = max(ours, key=lambda r: r["heldout_psnr"])
                entry.update(
                    best_at_classic_bytes=bo["method"],
                    best_at_classic_bytes_psnr=bo["heldout_psnr"],
                    best_at_classic_bytes_bpp=bo["bytes_per_pixel"],
                    margin_at_classic_bytes_db=bo["heldout_psnr"] - bc["heldout_psnr"],
                )
        out.append(entry)
    return out


def machine_info() -> dict:
    """Where the numbers were measured: CPU, cores, memory, Python and library versions."""
    import scipy

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gb = round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    info = {
        "platform": platform.platform(),
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "memory_gb": mem_gb,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "load_average_1min_at_start": load,
    }
    try:
        import numba

        info["numba"] = numba.__version__
    except ImportError:
        info["numba"] = None
    return info


# --------------------------------------------------------------------------------------------
# the whole evaluation
# --------------------------------------------------------------------------------------------


def run_evaluation(
    captures: Sequence[EvalCapture],
    specs: Sequence[MethodSpec],
    *,
    holdout_every: int = 6,
    holdout_first: int = 2,
    coeff_bits: int = DEFAULT_COEFF_BITS,
    max_pixels: int | None = None,
    fig12_model: str | None = "paper",
    fig12_components: Sequence[int] = FIG12_COMPONENTS,
    target_rms: float | None = None,
    record_errors: bool = True,
    progress: Progress = _noop,
) -> dict:
    """Evaluate every method on every capture; the dict that ``results.json`` holds.

    ``max_pixels`` subsamples each capture (every s-th row and column) when it has more pixels;
    the subsampling is recorded in ``captures[i]["note"]``. Other arguments as for
    :func:`evaluate_capture`.
    """
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    t0 = time.perf_counter()
    all_rows: list[dict] = []
    all_fig12: list[dict] = []
    caps_info = []
    from paintlight import metrics

    for cap in captures:
        cap = cap.subsample(max_pixels)
        rows, fig12 = evaluate_capture(
            cap,
            specs,
            holdout_every=holdout_every,
            holdout_first=holdout_first,
            coeff_bits=coeff_bits,
            fig12_model=fig12_model,
            fig12_components=fig12_components,
            target_rms=target_rms,
            record_errors=record_errors,
            progress=progress,
        )
        _, test = metrics.holdout_split(cap.n_lights, every=holdout_every, first=holdout_first)
        H, W = cap.shape
        caps_info.append(
            {
                "id": cap.id,
                "source": cap.source,
                "height": H,
                "width": W,
                "n_lights": cap.n_lights,
                "channels": int(cap.images.shape[3]),
                "light_kind": cap.light_kind,
                "colorspace": cap.colorspace,
                "heldout_lights": [int(i) for i in test],
                "medium": cap.metadata.get("medium"),
                "title": cap.metadata.get("title"),
                "saturated_frac": float(np.mean(cap.saturated)),
                "note": cap.note,
            }
        )
        all_rows.extend(rows)
        all_fig12.extend(fig12)
    return {
        "schema_version": SCHEMA_VERSION,
        "kind": "evaluation",
        "started": started,
        "seconds": time.perf_counter() - t0,
        "protocol": {
            "holdout": f"paintlight.metrics.holdout_split(K, every={holdout_every}, first={holdout_first})",
            "holdout_every": holdout_every,
            "holdout_first": holdout_first,
            "metrics": "RMS of 255*encode(clip(render)) - 255*encode(photo) over pixels, channels and "
            "held-out lights; PSNR = 20 log10(255/RMS); SSIM averaged over held-out images",
            "render": "paintlight.render.relight on the in-memory Asset (model + interpolated residual)",
            "coeff_bits": coeff_bits,
            "max_pixels": max_pixels,
            "target_rms": _target(target_rms),
            "bytes_per_pixel": "catalog.store.planned_bytes_per_pixel: per-pixel maps at their stored "
            "dtypes + M coefficient planes; per-painting basis and mean excluded",
        },
        "machine": machine_info(),
        "methods": [s.label for s in specs],
        "fields": list(RESULT_FIELDS),
        "captures": caps_info,
        "results": all_rows,
        "fig12": all_fig12,
        "summary": summarise(all_rows),
    }


# --------------------------------------------------------------------------------------------
# writers and charts
# --------------------------------------------------------------------------------------------


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


def write_json(obj: dict, path: Path) -> Path:
    path = Path(path)
    path.write_text(json.dumps(_jsonable(obj), indent=1) + "\n")
    return path


def write_csv(rows: Sequence[dict], fields: Sequence[str], path: Path) -> Path:
    path = Path(path)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k)) for k in fields})
    return path


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.6g}" if math.isfinite(float(v)) else ""
    return v


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path, rect=(0, 0, 1, 1)) -> Path:
    """Lay out ``fig`` within ``rect`` (figure fraction), write it at 110 dpi, close it; ``path``."""
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return Path(path)


_COLOURS = {
    "ptm": "tab:gray",
    "hsh2": "tab:olive",
    "hsh3": "tab:brown",
    "diffuse": "tab:blue",
    "paper": "tab:red",
    "auto": "tab:purple",
}
_MARKERS = {0: "o", 1: "s", 2: "^"}


def _grid(n: int):
    cols = min(n, 3)
    rws = int(math.ceil(n / cols))
    return rws, cols


def point_labels(rs: Sequence[dict], xkey: str, pareto: bool) -> dict[int, str]:
    """The names a PSNR chart prints: ``{index into rs: label}``, the Pareto front or every point.

    Methods at the same spot (``auto`` choosing ``paper``) share one label, ``"paper = auto"``,
    so no two names print over each other there.
    """
    spots: dict[tuple, list[int]] = {}
    for i, r in enumerate(rs):
        spots.setdefault((r[xkey], r["heldout_psnr"]), []).append(i)
    keep = set(pareto_front([(r[xkey], r["heldout_psnr"]) for r in rs])) if pareto else None
    out = {}
    for members in spots.values():
        shown = [i for i in members if keep is None or i in keep]
        if shown:
            out[shown[0]] = " = ".join(rs[i]["method"] for i in members)
    return out


def chart_psnr_vs(
    rows: Sequence[dict],
    xkey: str,
    xlabel: str,
    path: Path,
    *,
    logx: bool = False,
    pareto: bool = True,
    title: str = "",
) -> Path:
    """One panel per capture: held-out PSNR against ``xkey``, one point per method.

    With ``pareto`` the non-dominated methods (fewer ``xkey``, higher PSNR) are joined by a step
    line, ringed, and alone named (:func:`point_labels`), by a number at the point and its name in
    the panel's key: the dominated ones crowd together and their names would overprint.
    """
    plt = _plt()
    caps = list(dict.fromkeys(r["capture"] for r in rows))
    nr, nc = _grid(max(1, len(caps)))
    fig, axes = plt.subplots(nr, nc, figsize=(4.6 * nc, 3.8 * nr), squeeze=False)
    for ax in axes.ravel()[len(caps) :]:
        ax.axis("off")
    for ax, cap in zip(axes.ravel(), caps, strict=False):
        rs = [
            r
            for r in rows
            if r["capture"] == cap and r.get(xkey) is not None and r.get("heldout_psnr") is not None
        ]
        named = point_labels(rs, xkey, pareto)
        # each named point gets a number beside it and its names in the panel's key: names next
        # to the points collide when the front's points are close
        order = sorted(named, key=lambda i: (rs[i][xkey], rs[i]["heldout_psnr"]))
        number = {i: n for n, i in enumerate(order, 1)}
        for i, r in enumerate(rs):
            kind = 0 if r["components"] == 0 else (2 if r["selected"] else 1)
            ax.scatter(
                r[xkey],
                r["heldout_psnr"],
                color=_COLOURS.get(r["model"], "k"),
                marker=_MARKERS[kind],
                s=30,
                zorder=3,
            )
            if i not in named:
                continue
            ax.annotate(
                str(number[i]),
                (r[xkey], r["heldout_psnr"]),
                fontsize=7,
                xytext=(5, 3),
                textcoords="offset points",
            )
        if order:
            from matplotlib.lines import Line2D

            ax.legend(
                [Line2D([], [], ls="none") for _ in order],
                [f"{number[i]}  {named[i]}" for i in order],
                loc="best", fontsize=6, handlelength=0, handletextpad=0, framealpha=0.85,
            )
        for kind, label in ((0, "no residual"), (1, "fixed k"), (2, "selected k")):
            ax.scatter([], [], color="0.5", marker=_MARKERS[kind], s=20, label=label)
        if pareto and rs:
            idx = pareto_front([(r[xkey], r["heldout_psnr"]) for r in rs])
            fx = [rs[i][xkey] for i in idx]
            fy = [rs[i]["heldout_psnr"] for i in idx]
            ax.step(fx, fy, where="post", color="k", lw=0.8, alpha=0.6, zorder=2, label="Pareto front")
            ax.scatter(fx, fy, facecolors="none", edgecolors="k", s=90, lw=0.8, zorder=4)
        if logx:
            ax.set_xscale("log")
        ax.set_title(cap, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel("held-out PSNR (dB)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    if handles:  # one legend for all panels, below them, so it never hides a point
        fig.legend(handles, labels, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    if title:
        colours = ", ".join(f"{m} {c[4:]}" for m, c in _COLOURS.items())
        fig.suptitle(f"{title}\ncolours: {colours}", fontsize=9)
    return save_figure(fig, path, rect=(0, 0.04, 1, 1))


def chart_fig12(fig12: Sequence[dict], path: Path, *, target: float | None = None) -> Path:
    """The paper's Figure 12, extended: RMS grey levels against residual components kept.

    One panel per source (synthetic, real). Solid: held-out lights (the protocol); dashed:
    training lights (what the paper plotted); star: the count the selection chose.
    """
    plt = _plt()
    sources = list(dict.fromkeys(e["source"] for e in fig12)) or ["synthetic"]
    fig, axes = plt.subplots(1, len(sources), figsize=(5.6 * len(sources), 4.2), squeeze=False)
    cmap = plt.get_cmap("tab10")
    model = fig12[0]["model"] if fig12 else "paper"
    for ax, src in zip(axes[0], sources, strict=True):
        for i, e in enumerate(e for e in fig12 if e["source"] == src):
            c = cmap(i % 10)
            ax.plot(e["components"], e["heldout_rms"], "-o", color=c, ms=3, label=f"{e['capture']} held-out")
            tr = [np.nan if v is None else v for v in e["train_rms"]]
            ax.plot(e["components"], tr, "--", color=c, lw=0.9, alpha=0.8, label=f"{e['capture']} training")
            if e.get("selected") in e["components"]:
                j = e["components"].index(e["selected"])
                ax.scatter([e["selected"]], [e["heldout_rms"][j]], marker="*", s=110, color=c, zorder=5)
        ax.axhline(4.0, color="k", lw=0.7, ls=":", label="4 grey levels (paper: 13 components)")
        if target is not None:
            ax.axhline(target, color="tab:green", lw=0.7, ls="-.", label=f"selection target {target:g}")
        ax.set_xlabel("residual components kept", fontsize=9)
        ax.set_ylabel("RMS error (8-bit grey levels)", fontsize=9)
        ax.set_title(f"{src} captures", fontsize=9)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    fig.suptitle(
        f"Figure 12 reproduced: {model} model + residual PCA (solid held-out, dashed training, "
        "star = selected)",
        fontsize=9,
    )
    return save_figure(fig, path)


def write_outputs(result: dict, out: Path) -> dict[str, Path]:
    """results.json, results.csv and the three charts into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "json": write_json(result, out / "results.json"),
        "csv": write_csv(result["results"], RESULT_FIELDS, out / "results.csv"),
        "psnr_vs_bytes": chart_psnr_vs(
            result["results"],
            "bytes_per_pixel",
            "bytes per pixel",
            out / "psnr_vs_bytes.png",
            title="held-out PSNR against storage (ringed: Pareto front)",
        ),
        "psnr_vs_time": chart_psnr_vs(
            result["results"],
            "fit_cpu_seconds_per_mp",
            "fit CPU seconds per megapixel (log)",
            out / "psnr_vs_time.png",
            logx=True,
            title="held-out PSNR against fit time (CPU; ringed: Pareto front)",
        ),
        "fig12": chart_fig12(
            result["fig12"], out / "fig12_components.png", target=result["protocol"].get("target_rms")
        ),
    }
    return files


def _target(target_rms: float | None) -> float:
    from paintlight import residual

    return float(residual.DEFAULT_TARGET_RMS if target_rms is None else target_rms)
