"""Pipeline stages of the light-basis family (``paintlight.lightbasis``): observe, choose, encode.

The light-basis representations are linear in the photographs, so a run needs no per-pixel fit:

1. **observe** (per tile, :func:`observe_tile`): the tile's display values ``y`` (the stored
   photograph values scaled to [0, 1]: what the RTI tools fit and what the grey-level score
   compares) update the painting's mean and covariance (:class:`paintlight.residual.PCAState` over
   the ``K * C`` values of a pixel) and a uniform pixel sample. Nothing per pixel is written.
2. **choose** (client, :func:`finalize_light`): the representation from those statistics. A fixed
   family (``ptm``, ``hsh2``, ``hsh3``, ``rbf``) is built as its own tools build it; ``auto`` and
   ``lightpca`` validate every candidate basis, ridge and plane count on training lights held out
   of the fit (``paintlight.lightbasis.validation_table``), pick the fewest bytes that reach
   ``--target-rms`` (or the best within ``--max-bytes-per-pixel``) and refit on all lights. The
   validation error of the choice is the asset's ``heldout_rms``. What depends on the lights
   alone (the candidates and the validation folds, :func:`prepare_light`) is worked out while the
   tiles are observed.
3. **encode** (per tile, :func:`encode_tile`): ``q = T (y - mu)``, 8-bit planes, into the staging
   version, one tile per chunk.

The stage functions follow ``workflow.stages``' contract: pure functions of a picklable job and
a tile, idempotent, silent, with the same ``.done`` markers for resumed runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from paintlight.errors import InputError
from workflow.stages import resumable

#: pixels of the sample used for validation (a subset of the run's sample: validation cost grows with it)
VALIDATION_PIXELS = 6000


@dataclass(frozen=True)
class DisplayTile:
    """A tile's display values (the stored photograph values scaled to [0, 1]) as ``scale * samples``.

    Every use of them in this family is linear (the statistics, the encoder), so integer samples
    (8/16-bit photographs) stay integers, clipped at the clip level, and the scale is applied to
    the small results: no float copy of the tile is made. Float samples (EXR) are their display
    values, with scale 1.

    Attributes
    ----------
    samples : ndarray, (P, K, C)
        uint8/uint16 stored values clipped at the clip level, or float32 display values.
    scale : float
        One over the clip level (integer samples), or 1.
    clip : float
        The samples' value at display value 1.
    """

    samples: np.ndarray
    scale: float
    clip: float

    def n_clipped(self) -> int:
        """Samples at the clip level (display value 1).

        Counted a block of 1 MB at a time: the comparison's mask of a whole 256 x 256 tile is
        8.4 MB more written to and read from memory (in a profiled 16 MP serial run, 4.4 ms a
        tile whole, 2.9 ms blocked).
        """
        flat = self.samples.reshape(-1)
        step = 1 << 20
        return sum(int(np.count_nonzero(flat[i : i + step] >= self.clip)) for i in range(0, flat.size, step))


def display_values(samples: np.ndarray, clip: float) -> np.ndarray:
    """Display values (float32) of :attr:`DisplayTile.samples`, by the pipeline's one rule (``decode_raw``).

    Integer samples: ``min(samples / clip, 1)``; float samples are display values already.
    """
    from workflow.stages import decode_raw

    if samples.dtype.kind == "f":
        return np.asarray(samples, dtype=np.float32)
    return decode_raw(samples, clip, "linear", mask=False)[0]


def read_display_tile(capture, tile) -> DisplayTile:
    """A tile's display values: ``clip(raw / saturation, 0, 1)``, as a :class:`DisplayTile`.

    For 8/16-bit sRGB captures these are the stored values the RTI tools fit; for linear (EXR)
    captures, linear values clipped at the clip level, as the grey-level metric encodes them. The
    pipeline's one raw-to-linear rule (``workflow.stages.decode_raw``) with no decoding applied.
    """
    from workflow.capture import open_capture_cached
    from workflow.stages import decode_raw

    rows, cols = tile.slices
    # the checked reader: a damaged or missing chunk is refused, never fitted (catalog.integrity)
    raw = open_capture_cached(capture.url).read_tile(rows, cols)
    h, w = tile.shape
    raw = raw.reshape(h * w, capture.n_lights, capture.channels)
    saturation = float(capture.saturation)
    if raw.dtype.kind == "u" and saturation.is_integer() and saturation >= 1:
        if saturation < np.iinfo(raw.dtype).max:
            raw = np.minimum(raw, raw.dtype.type(saturation))
        return DisplayTile(raw, 1.0 / saturation, saturation)
    return DisplayTile(decode_raw(raw, saturation, "linear", mask=False)[0], 1.0, 1.0)


@resumable
def observe_tile(job, tile):
    """Stage 1 of the light-basis family: statistics and sample of a tile's display values.

    A finished tile's stored partial is returned as it is (:func:`workflow.stages.resumable`).
    """
    from workflow.stages import TilePartial, tile_statistics

    h, w = tile.shape
    Y = read_display_tile(job.capture, tile)
    tk = time.perf_counter()
    # the sample keeps the samples as they are (8-bit: a quarter of float32's bytes to merge and
    # send); the choose stage makes them display values
    pca, sample = tile_statistics(job, tile, Y.samples.reshape(h * w, -1), scale=Y.scale, samples=Y.samples)
    kernel_seconds = time.perf_counter() - tk
    return TilePartial(
        pca=pca, sample=sample, n_fitted=1, n_pixels=h * w, n_converged=h * w,
        n_saturated=Y.n_clipped(), kernel_seconds=kernel_seconds,
    )


@dataclass(frozen=True)
class LightFinal:
    """Stage 2's result: the representation, its encoder and plane mapping, and what was measured."""

    rep: object  # paintlight.lightbasis.Representation
    encoder: object  # paintlight.lightbasis.Encoder
    scale: np.ndarray
    bias: np.ndarray
    heldout_rms: float
    fit_rms: float
    choice: dict

    @property
    def n_planes(self) -> int:
        return self.rep.n_planes


def _budget_planes(settings) -> int:
    """Planes that fit in ``--max-bytes-per-pixel`` at ``--coeff-bits`` (one byte a plane at 8 bits)."""
    return max(1, int(np.floor(settings.max_bytes_per_pixel / (settings.coeff_bits // 8) + 1e-9)))


@dataclass(frozen=True)
class LightPrep:
    """What the choose stage needs that depends on the lights alone (:func:`prepare_light`)."""

    candidates: tuple  # paintlight.lightbasis.Candidate, in the order the table lists them
    folds: tuple  # paintlight.lightbasis.inner_folds: (held-in, held-out) light indices


def prepare_light(capture, settings) -> LightPrep:
    """The candidates to validate and the validation folds: no pixel is needed for either.

    The pipeline computes this in a thread while the tiles are observed.
    """
    from paintlight import lightbasis as lb

    L = capture.nominal_dirs()
    family = settings.model
    if family in ("auto", "lightpca"):
        cands = lb.candidates(L)
        if family == "auto":
            cands += [lb.Candidate(f) for f in lb.CLASSIC + ("rbf",)]
    else:
        cands = [lb.Candidate(family)]
    return LightPrep(candidates=tuple(cands), folds=tuple(lb.inner_folds(L)))


def finalize_light(total, capture, settings, *, prep: LightPrep | None = None, executor=None) -> LightFinal:
    """Stage 2: choose and build the representation; plane range and metrics from the pixel sample.

    Parameters
    ----------
    total : TilePartial
        The merged statistics and pixel sample of every tile.
    capture : CaptureInfo
    settings : Settings
    prep : LightPrep, optional
        :func:`prepare_light` of this capture and these settings, if already computed.
    executor : SerialExecutor or DaskExecutor, optional
        The run's: on a cluster, half the validation is a task of its workers
        (:func:`validation_table`). The result is the same without it.
    """
    from paintlight import lightbasis as lb

    K, C = capture.n_lights, capture.channels
    L = capture.nominal_dirs()
    mean, cov = lb.moments(total.pca)
    prep = prepare_light(capture, settings) if prep is None else prep
    from workflow.executors import one_blas_thread

    # validation is hundreds of small (<= 200 x 200) eigenproblems: threaded BLAS only adds
    # synchronisation there, and on a loaded machine it is several times slower than one thread
    with one_blas_thread():
        return _finalize_light(total, capture, settings, mean, cov, L, K, C, prep, executor)


def validation_table(cands, mean, cov, sample, L, C, max_planes, folds, executor=None) -> list[dict]:
    """:func:`paintlight.lightbasis.validation_table`, shared with the cluster's workers if there are any.

    On a Dask executor the rows are computed by processes side by side (this process's own
    threads share the GIL: two of them had done the 24 candidates of a dome only 1.35 times as
    fast as one). With one worker, every other candidate's row is one task there and this
    process computes the rest meanwhile. With more, the rows are shared out as one task a
    worker, and this process only waits: on a collection the next capture's fit stage keeps the
    workers busy meanwhile (``workflow.pipeline.run_home``), and these tasks, of a higher
    priority, go first, where rows computed here would compete with them for the cores (on two
    cores, in a collection of 1 MP captures, this process's half had taken 0.8 s a capture
    where alone it takes 0.35 s). A row depends on its candidate alone
    (:func:`paintlight.lightbasis.validation_rows`), so the table is the one this process makes
    alone, in the same order.
    """
    from paintlight import lightbasis as lb

    if getattr(executor, "name", "serial") != "dask" or len(cands) < 2:
        return lb.validation_table(cands, mean, cov, sample, L, C, max_planes, folds=folds)
    rows = [None] * len(cands)
    workers = executor.n_workers
    n = max(2, min(len(cands), workers))  # every n-th candidate from j is part j
    here = workers < 2  # one worker: part 0 is computed in this process meanwhile
    parts = {j: executor.submit(_validation_rows_blas1, cands[j::n], mean, cov, sample, L, C, max_planes,
                                folds=folds, threads=1) for j in range(int(here), n)}
    if here:
        rows[0::n] = lb.validation_rows(cands[0::n], mean, cov, sample, L, C, max_planes, folds=folds,
                                        threads=1)
    for j, part in parts.items():
        rows[j::n] = part.result()
    return [r for r in rows if r is not None]


def _validation_rows_blas1(*args, **kwargs) -> list[dict | None]:
    """:func:`paintlight.lightbasis.validation_rows` with one BLAS thread, as :func:`finalize_light` runs it.

    A worker's BLAS threads are its cluster's business (``workflow run``'s are one, a user's
    cluster may have more); the rows it computes must be the ones this process would, and
    threaded BLAS rounds differently (``workflow.executors.one_blas_thread``).
    """
    from paintlight import lightbasis as lb
    from workflow.executors import one_blas_thread

    with one_blas_thread():
        return lb.validation_rows(*args, **kwargs)


def _finalize_light(total, capture, settings, mean, cov, L, K, C, prep, executor) -> LightFinal:
    from paintlight import lightbasis as lb
    from paintlight.quantize import quantize, scale_bias_from_sample

    sample = display_values(total.sample.arrays["samples"], capture.saturation)
    val = sample[: VALIDATION_PIXELS]  # the sample is in random order: a prefix is uniform too
    family = settings.model
    budget = _budget_planes(settings)
    target = settings.target_rms

    def table_of(cands, max_planes):
        return validation_table(list(cands), mean, cov, val, L, C, max_planes, list(prep.folds), executor)

    if family in ("auto", "lightpca"):
        max_planes = budget if settings.components is None else int(settings.components)
        table = table_of(prep.candidates, max_planes)
        if settings.components is not None:
            table = [r for r in table if int(settings.components) in r["planes"]]
            for r in table:
                i = r["planes"].index(int(settings.components))
                r["planes"], r["typical"], r["rms"] = [r["planes"][i]], [r["typical"][i]], [r["rms"][i]]
        if not table:
            raise InputError(
                f"no representation fits {max_planes} bytes per pixel with {K} lights", path=capture.url
            )
        choice = lb.choose(table, max_planes, target)
        cand = choice["candidate"]
        if cand.family == "lightpca":
            basis = cand.basis
            if basis.kind == "kernel":
                basis = lb.kernel_basis(L, basis.sigma / lb.median_spacing(L))
            rep, enc = lb.build("lightpca", mean, cov, L, C, basis=basis, ridge=cand.ridge,
                                n_planes=choice["planes"])
        else:
            rep, enc = lb.build(cand.family, mean, cov, L, C)
    else:
        n = settings.components if family == "rbf" else None
        rep, enc = lb.build(family, mean, cov, L, C, n_planes=n)
        table = table_of(prep.candidates, rep.n_planes)
        if not table:
            raise InputError(f"{family} cannot be validated with {K} lights", path=capture.url)
        row = table[0]
        choice = {"candidate": row["candidate"], "planes": rep.n_planes, "heldout_rms": row["typical"][-1],
                  "reached": None if target is None else row["typical"][-1] <= target,
                  "best_rms": row["typical"][-1]}
    codes = enc.encode(sample)
    scale, bias = scale_bias_from_sample(codes, settings.coeff_bits)
    deq = quantize(codes, settings.coeff_bits, scale, bias).dequantize()
    fit_rms = _sample_rms(rep, deq, sample, L)
    cand = choice["candidate"]
    return LightFinal(rep=rep, encoder=enc, scale=scale, bias=bias, heldout_rms=float(choice["heldout_rms"]),
                      fit_rms=fit_rms,
                      choice={"representation": cand.label, "planes": int(rep.n_planes),
                              "target_reached": choice["reached"], "validation_pixels": int(len(val))})


#: pixels of the sample predicted at a time for its RMS
_RMS_BLOCK = 2048


def _sample_rms(rep, q: np.ndarray, sample: np.ndarray, L: np.ndarray) -> float:
    """RMS in grey levels of the stored asset's prediction (clipped to [0, 1]) over the sample.

    In blocks of :data:`_RMS_BLOCK` pixels: a whole 20,000-pixel sample made some 50 MB of
    temporaries, whose fresh pages took 0.4 s of the command's time on a busy shared machine.
    """
    from paintlight import lightbasis as lb

    if not sample.size:
        return float("nan")
    total = 0.0
    for i in range(0, len(sample), _RMS_BLOCK):
        d = np.clip(lb.predict(rep, q[i : i + _RMS_BLOCK], L), 0.0, 1.0) - sample[i : i + _RMS_BLOCK]
        total += float(np.square(d, dtype=np.float64).sum())
    return 255.0 * float(np.sqrt(total / sample.size))


@dataclass(frozen=True)
class LightProjection:
    """What the encode stage needs: the encoder, the plane mapping, the staging path."""

    encoder: object
    bits: int
    scale: np.ndarray
    bias: np.ndarray
    staging_url: str


def encode_tile(job, proj: LightProjection, tile):
    """Stage 3 of the light-basis family: a tile's planes into the staging version (idempotent)."""
    from catalog.store import write_tile
    from paintlight.quantize import quantize
    from workflow.stages import ProjectPartial

    t0 = time.perf_counter()
    h, w = tile.shape
    rows, cols = tile.slices
    Y = read_display_tile(job.capture, tile)
    q = quantize(proj.encoder.encode(Y.samples, scale=Y.scale), proj.bits, proj.scale, proj.bias).q
    write_tile(proj.staging_url, rows, cols, {"params/planes": q.reshape(h, w, -1)})
    return ProjectPartial(1, h * w, time.perf_counter() - t0)


def light_meta(fin: LightFinal) -> dict:
    """The asset meta fields of a light-basis version (``catalog.store.finish_staging``)."""
    return {
        "light_model": {**fin.rep.describe(), "scale": np.asarray(fin.scale).tolist(),
                        "bias": np.asarray(fin.bias).tolist()},
        "light_mean": fin.rep.mean,
        "light_components": fin.rep.components,
    }
