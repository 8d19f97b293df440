"""Held-out evaluation on the pipeline's own path: captures, splits, methods, runs, scores.

The protocol (docs/evaluation.md): for each capture, hold out every 6th light starting
at index 2 (``paintlight.metrics.holdout_split``). The training lights become a real capture
folder in a temporary collection (symlinks to the training photographs and a ``.lp`` listing only
them), which ``workflow.ingest.ingest_collection`` ingests into a temporary paintlight home exactly
as ``workflow ingest`` does. Every method is then fitted and published by
``workflow.pipeline.run_home`` with the serial executor, as ``workflow run --serial`` does. The
held-out score renders the *published* asset through the code ``catalog render`` uses
(``Catalog.load_asset`` + ``paintlight.render.relight`` at the held-out light, in the capture's
own convention) and compares it with the held-out photographs decoded by the pipeline's
raw-to-linear rule (``workflow.stages.decode_raw``). So every number here is a number a user of
``workflow run`` gets.

Scores (``paintlight.metrics``): RMS in 8-bit grey levels of the encoded images, PSNR, mean SSIM.
Bytes per pixel, fit seconds and training RMS come from the published version's catalog record.

Large captures are scored on a uniform grid of pixels (every s-th row and column, at most
``sample_pixels``), read one held-out photograph at a time (TIFF band by band); captures with no
more pixels than that are scored on every pixel.

Charts live in :mod:`workflow.evaluate_charts`, summaries and writers in
:mod:`workflow.evaluate_report`, the stress sweeps in :mod:`workflow.evaluate_stress`.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from paintlight.errors import InputError, PaintlightError
from paintlight.lightbasis import CLASSIC as LIGHTBASIS_CLASSIC
from workflow.progress import ProgressCallback, no_progress

SCHEMA_VERSION = 2

#: scored pixels per capture by default: a uniform grid of at most this many (a 100 MP capture is
#: scored on about 1 % of its pixels; the 320 x 320 real captures on all of them)
DEFAULT_SAMPLE_PIXELS = 1_000_000
#: components scanned for the Figure 12 curve (capped at the number of residual features)
FIG12_COMPONENTS = (0, 1, 2, 3, 4, 6, 8, 10, 13, 16, 20, 24)
#: the model whose residual components the Figure 12 curve scans (the paper's)
FIG12_MODEL = "paper"
#: the representations RTI tools ship (and relight's PCA + RBF): the yardstick for the default
CLASSIC = (*LIGHTBASIS_CLASSIC, "rbf")
#: byte budgets at which the default is compared with the best classic
BUDGETS = (9.0, 16.0)

# --------------------------------------------------------------------------------------------
# methods
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Method:
    """A named ``workflow run`` configuration: ``default``, a ``--model`` name, with ``+k<M>`` and
    (paper family) ``+<search>`` suffixes."""

    name: str
    settings: object  # workflow.plan.Settings

    @property
    def model(self) -> str:
        return self.settings.model


def models() -> tuple[str, ...]:
    """The ``--model`` names of ``workflow run`` (``workflow.choices.MODELS``), in its order."""
    from workflow.choices import MODELS

    return tuple(MODELS)


def default_method_names() -> list[str]:
    """``default`` then every ``--model`` name."""
    return ["default", *models()]


def parse_method(word: str) -> Method:
    """One ``--methods`` item as a :class:`Method`.

    ``default`` is exactly ``Settings()`` (the defaults of ``workflow run``); ``<model>`` is
    ``Settings(model=<model>)``; a suffix ``+k<M>`` adds ``components=M`` (``--components M``)
    and ``+<search>`` (e.g. ``paper+thorough``) ``search=<search>`` (``--search``).
    """
    from workflow.choices import SEARCHES
    from workflow.plan import Settings

    word = word.strip()
    if word == "default":
        return Method("default", Settings())
    base, *suffixes = word.split("+")
    if base not in models():
        raise InputError(
            f"unknown method {word!r}: use default or one of {', '.join(models())}, optionally +k<M>"
        )
    options = {}
    for suffix in suffixes:
        if suffix.startswith("k") and suffix[1:].isdigit() and "components" not in options:
            options["components"] = int(suffix[1:])
        elif suffix in SEARCHES and "search" not in options:
            options["search"] = suffix
        else:
            raise InputError(
                f"bad method {word!r}: use <model>, <model>+k<M> (e.g. paper+k8) or "
                f"<model>+<search> (e.g. paper+thorough)"
            )
    return Method(word, Settings(model=base, **options))


def parse_methods(items: Iterable[str] | str | None = None) -> list[Method]:
    """Methods from ``--methods`` values (each a comma list); default :func:`default_method_names`."""
    if isinstance(items, str):
        items = [items]
    words: list[str] = []
    for item in items or default_method_names():
        words.extend(w.strip() for w in str(item).split(",") if w.strip())
    if not words:
        raise InputError("--methods is empty")
    out: list[Method] = []
    for w in words:
        m = parse_method(w)
        if m.name not in [o.name for o in out]:
            out.append(m)
    return out


# --------------------------------------------------------------------------------------------
# captures and splits
# --------------------------------------------------------------------------------------------


@dataclass
class CaptureSource:
    """A capture folder to evaluate, and how to read it.

    Attributes
    ----------
    folder : Path
        The capture folder (``.lp`` + images, optional ``capture.toml``); its name is the id.
    source : str
        ``"synthetic"``, ``"real"`` or ``"collection"`` (reported with every row).
    drop_below_horizon : bool
        Read as ``workflow ingest --drop-below-horizon`` reads it.
    info : dict
        Extra facts reported with the capture (``title``, ``medium``, a synthetic truth fraction).
    """

    folder: Path
    source: str = "collection"
    drop_below_horizon: bool = False
    info: dict = field(default_factory=dict)

    @property
    def id(self) -> str:
        return Path(os.path.abspath(self.folder)).name


def write_synthetic(
    sc, root: Path, source: str = "synthetic", capture_id: str | None = None
) -> CaptureSource:
    """Write a ``paintlight.synth.SynthCapture`` with the writer ``workflow synth`` uses.

    The capture goes to ``root/<id>`` in its own file format (``sc.file_format``).
    """
    from workflow.cmd_synth import write_capture

    folder = write_capture(sc, Path(root) / (capture_id or sc.id))
    info = dict(sc.metadata or {})
    sh = sc.truth.get("shadowed") if isinstance(sc.truth, dict) else None
    info["shadowed_frac"] = None if sh is None else float(np.mean(sh))
    return CaptureSource(folder, source=source, info=info)


def collection_sources(
    collection: Path,
    source: str = "collection",
    only: Sequence[str] | None = None,
    drop_below_horizon: bool = False,
) -> list[CaptureSource]:
    """Every capture folder of a collection (``workflow.capture.discover_collection``), by name.

    A folder that looks like a capture but is not (images, no ``.lp``) is an error here, as in
    ``workflow ingest``.
    """
    from workflow.capture import discover_collection

    folders, problems = discover_collection(collection)
    if problems:
        raise problems[0]
    if only:
        folders = [p for p in folders if p.name in set(only)]
        if not folders:
            raise InputError(
                f"none of the captures {', '.join(only)} is in the collection", path=str(collection)
            )
    return [CaptureSource(Path(p), source, drop_below_horizon) for p in sorted(folders)]


@dataclass(frozen=True)
class Split:
    """A validated capture (``workflow.capture.CaptureSpec``) and its held-out split."""

    spec: object
    train: np.ndarray
    test: np.ndarray

    @property
    def test_lights(self) -> np.ndarray:
        """Held-out lights in the capture's own convention (direction, or position in mm)."""
        return np.asarray(self.spec.lights, dtype=np.float64)[self.test]


def split_capture(src: CaptureSource, every: int = 6, first: int = 2) -> Split:
    """Validate ``src`` as ``workflow ingest`` does and split its lights.

    Raises
    ------
    InputError
        A capture ingest would refuse, or one with too few lights to hold any out.
    """
    from paintlight.metrics import holdout_split
    from workflow.capture import validate_capture

    spec = validate_capture(src.folder, drop_below_horizon=src.drop_below_horizon)
    train, test = holdout_split(spec.n_lights, every=every, first=first)
    if len(test) == 0:
        raise InputError(
            f"{spec.n_lights} lights: too few to hold any out (every {every} from {first})",
            path=str(spec.lp_path),
        )
    return Split(spec, np.asarray(train, np.intp), np.asarray(test, np.intp))


def _link(src: Path, dest: Path) -> None:
    """``dest`` as a hard link to ``src`` (a copy when the file system refuses the link).

    Not a symlink: ingest refuses symlinks that resolve outside the capture folder, so that a
    light file can never make it read a file from elsewhere.
    """
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dest)
    except OSError:  # another file system, or a file we may read but not link
        shutil.copyfile(src, dest)


def write_training_capture(split: Split, collection: Path) -> Path:
    """``collection/<id>/``: links to the training photographs and a ``.lp`` listing only them.

    ``capture.toml`` (if any) is linked too, so the training capture has the original's geometry,
    colour space and metadata. The light values are written with ``repr`` (exact round trip).
    """
    spec = split.spec
    folder = Path(collection) / spec.id
    folder.mkdir(parents=True)
    lines = [str(len(split.train))]
    for i in split.train:
        name = spec.image_files[i]
        _link(Path(spec.image_paths[i]).resolve(), folder / name)
        x, y, z = (float(v) for v in spec.lights[i])
        lines.append(f"{name} {x!r} {y!r} {z!r}")
    (folder / spec.lp_path.name).write_text("\n".join(lines) + "\n", encoding="utf-8")
    if spec.toml_path is not None:
        _link(Path(spec.toml_path).resolve(), folder / spec.toml_path.name)
    return folder


def ingest_training(split: Split, home: Path, collection: Path, drop_below_horizon: bool = False):
    """Ingest the training capture into ``home``; its ``workflow.plan.CaptureInfo``."""
    from workflow.ingest import ingest_collection
    from workflow.pipeline import find_captures

    write_training_capture(split, collection)
    results = ingest_collection(collection, home, drop_below_horizon=drop_below_horizon)
    for r in results:
        if not r.ok:
            raise r.error
    return find_captures(home, [split.spec.id])[0]


# --------------------------------------------------------------------------------------------
# the held-out photographs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PixelGrid:
    """The scored pixels: rows ``r0, r0 + s, ...`` and columns ``c0, c0 + s, ...`` (a uniform grid).

    ``stride == 1`` is every pixel.
    """

    height: int
    width: int
    stride: int

    @classmethod
    def for_capture(cls, height: int, width: int, sample_pixels: int | None) -> PixelGrid:
        if not sample_pixels or height * width <= sample_pixels:
            return cls(height, width, 1)
        return cls(height, width, int(math.ceil(math.sqrt(height * width / sample_pixels))))

    @property
    def offset(self) -> int:
        return self.stride // 2  # the middle of each s x s block

    @property
    def rows(self):
        return slice(None) if self.stride == 1 else np.arange(self.offset, self.height, self.stride)

    @property
    def cols(self):
        return slice(None) if self.stride == 1 else np.arange(self.offset, self.width, self.stride)

    @property
    def shape(self) -> tuple[int, int]:
        if self.stride == 1:
            return self.height, self.width
        o, s = self.offset, self.stride
        return len(range(o, self.height, s)), len(range(o, self.width, s))

    @property
    def n_pixels(self) -> int:
        h, w = self.shape
        return h * w

    def describe(self) -> str:
        h, w = self.shape
        if self.stride == 1:
            return f"every pixel ({w} x {h})"
        return (
            f"every {self.stride}th row and column from {self.offset} ({w} x {h} = {h * w} of "
            f"{self.width * self.height} pixels)"
        )


def read_heldout(split: Split, grid: PixelGrid, band_rows: int = 256) -> tuple[np.ndarray, float]:
    """The held-out photographs at the grid's pixels, linear ``(N, h, w, C)`` float32; the clipped fraction.

    One photograph at a time, band by band (``workflow.imageio.iter_bands``), converted by
    ``workflow.stages.decode_raw``: memory is the scored sample plus one band (one image for
    formats that cannot stream).
    """
    from workflow.imageio import iter_bands
    from workflow.stages import decode_raw

    spec = split.spec
    h, w = grid.shape
    out = np.empty((len(split.test), h, w, spec.channels), np.float32)
    n_sat = 0
    cols = grid.cols
    for j, i in enumerate(split.test):
        filled = 0
        for r0, band in iter_bands(spec.image_paths[i], band_rows):
            if grid.stride == 1:
                pick = slice(None)
            else:
                rr = np.arange(r0, r0 + band.shape[0])
                pick = np.nonzero((rr >= grid.offset) & ((rr - grid.offset) % grid.stride == 0))[0]
            raw = band[pick][:, cols]
            values, sat = decode_raw(raw, spec.saturation, spec.colorspace)
            out[j, filled : filled + values.shape[0]] = values
            filled += values.shape[0]
            n_sat += int(np.count_nonzero(sat))
        if filled != h:
            raise InputError(
                f"read {filled} rows of the scored grid, expected {h}", path=str(spec.image_paths[i])
            )
    return out, n_sat / max(out.size, 1)


def render_heldout(asset, lights: np.ndarray, grid: PixelGrid, components: int | None = None) -> np.ndarray:
    """``paintlight.render.relight`` (what ``catalog render`` draws) at each light, on the grid.

    Returns ``(N, h, w, C)`` float32 linear.
    """
    from paintlight import render

    return np.stack(
        [
            render.relight(asset, light, rows=grid.rows, cols=grid.cols, components=components)
            for light in lights
        ]
    )


def score(pred: np.ndarray, obs: np.ndarray, colorspace: str) -> dict:
    """RMS grey levels, PSNR and mean SSIM of ``(N, h, w, C)`` renders against photographs.

    A non-finite render sample is scored as black (it counts against the method instead of
    poisoning the mean) and reported as ``nonfinite_frac``.
    """
    from paintlight import metrics

    finite = np.isfinite(pred)
    nonfinite = float(1.0 - finite.mean())
    pred = np.where(finite, pred, 0.0).astype(np.float32)
    return {
        "heldout_rms": float(metrics.rms_grey(pred, obs, colorspace)),
        "heldout_psnr": float(metrics.psnr(pred, obs, colorspace)),
        "heldout_ssim": float(metrics.ssim(pred, obs, colorspace)),
        "nonfinite_frac": nonfinite,
    }


# --------------------------------------------------------------------------------------------
# runs
# --------------------------------------------------------------------------------------------

#: the columns of results.csv (and the keys of every entry of results.json["results"])
RESULT_FIELDS = (
    "capture",  # capture id (folder name)
    "source",  # "synthetic", "real" or "collection"
    "method",  # the --methods item
    "model",  # the --model the settings name
    "components",  # residual components the published version keeps
    "heldout_rms",  # RMS grey levels on the held-out lights (8-bit, encoded)
    "heldout_psnr",  # dB, 20 log10(255 / heldout_rms)
    "heldout_ssim",  # mean SSIM over the held-out images
    "train_rms",  # the record's fit_rms: the asset against the training photographs (pixel sample)
    "record_heldout_rms",  # the record's heldout_rms: the run's own validation estimate (training lights)
    "representation",  # what the run chose (light-basis family), else the model
    "bytes_per_pixel",  # the record's bytes_per_pixel (the catalog's one definition)
    "fit_seconds",  # the record's fit_seconds (wall clock of the run, serial executor)
    "fit_seconds_per_mp",  # fit_seconds per megapixel of the capture
    "pixels",  # pixels fitted (the whole capture)
    "scored_pixels",  # pixels scored per held-out light (the grid)
    "n_train",  # lights fitted
    "n_test",  # lights held out
    "nonconverged_frac",  # 1 - the record's converged_fraction
    "nonfinite_frac",  # fraction of rendered held-out samples that were not finite
    "lobe_frac",  # fraction of pixels keeping the specular lobe (paper family), else null
    "version",  # the version run_home published in the temporary home
    "settings_hash",  # the settings' hash (as in the catalog record)
    "error",  # why the method has no asset or no score (null when it has)
)


@dataclass
class CaptureRun:
    """One capture's training split ingested into a temporary home, ready to fit methods.

    Use as a context manager: the home is removed on exit.
    """

    src: CaptureSource
    split: Split
    grid: PixelGrid
    test_split: Split | None = None
    progress: ProgressCallback = no_progress
    record_errors: bool = False
    _tmp: tempfile.TemporaryDirectory | None = None
    _home: Path | None = None
    _capture: object = None
    _obs: np.ndarray | None = None
    heldout_saturated_frac: float = 0.0
    _published: dict = field(default_factory=dict)

    def __enter__(self) -> CaptureRun:
        self._tmp = tempfile.TemporaryDirectory(prefix="paintlight-eval-")
        root = Path(self._tmp.name)
        self._home = root / "home"
        try:
            self._capture = ingest_training(
                self.split, self._home, root / "collection", self.src.drop_below_horizon
            )
            self._obs, self.heldout_saturated_frac = read_heldout(self.scored, self.grid)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    @property
    def home(self) -> Path:
        return self._home

    @property
    def scored(self) -> Split:
        return self.test_split or self.split

    def publish(self, settings) -> tuple[int, object]:
        """``run_home`` with these settings and the serial executor: the published (version, record).

        The same settings are fitted once per capture (``default`` and its ``--model`` name share
        the version).
        """
        from catalog.api import Catalog
        from workflow.executors import SerialExecutor
        from workflow.pipeline import run_home

        key = settings.hash()
        if key not in self._published:
            res = run_home(self._home, settings, SerialExecutor(), self.progress, captures=[self._capture])[0]
            if res.version is None:
                raise PaintlightError(f"run_home did not publish {self.split.spec.id} ({res.status})")
            with Catalog(self._home) as cat:
                self._published[key] = (res.version, cat.get(self.split.spec.id, res.version))
        return self._published[key]

    def load(self, version: int):
        from catalog.api import Catalog

        with Catalog(self._home) as cat:
            return cat.load_asset(self.split.spec.id, version)

    def base_row(self, method: Method) -> dict:
        """A row of :data:`RESULT_FIELDS` with what is known before fitting (the rest None)."""
        spec = self.split.spec
        return {f: None for f in RESULT_FIELDS} | {
            "capture": spec.id,
            "source": self.src.source,
            "method": method.name,
            "model": method.model,
            "pixels": spec.height * spec.width,
            "scored_pixels": self.grid.n_pixels,
            "n_train": len(self.split.train),
            "n_test": len(self.scored.test),
            "settings_hash": method.settings.hash(),
        }

    def row(self, method: Method) -> dict:
        """Fit (:meth:`publish`), render the held-out lights, score: one row of :data:`RESULT_FIELDS`."""
        spec = self.split.spec
        base = self.base_row(method)
        try:
            version, rec = self.publish(method.settings)
            asset = self.load(version)
            pred = render_heldout(asset, self.scored.test_lights, self.grid)
        except PaintlightError as exc:
            if not self.record_errors:
                raise
            return base | {"error": str(exc)}
        m = rec.metrics
        lobe = asset.params.get("lobe")
        conv = m.extra.get("converged_fraction")
        return (
            base
            | score(pred, self._obs, spec.colorspace)
            | {
                "components": int(rec.components),
                "train_rms": m.fit_rms,
                "record_heldout_rms": m.heldout_rms,
                "representation": m.extra.get("representation", method.settings.model),
                "bytes_per_pixel": m.bytes_per_pixel,
                "fit_seconds": m.fit_seconds,
                "fit_seconds_per_mp": None
                if m.fit_seconds is None
                else m.fit_seconds / (base["pixels"] / 1e6),
                "nonconverged_frac": None if conv is None else 1.0 - float(conv),
                "lobe_frac": None if lobe is None else float(np.mean(np.asarray(lobe) > 0)),
                "version": version,
            }
        )

    def fig12(self, components: Sequence[int], selected: int | None = None) -> dict | None:
        """Held-out and training RMS against residual components kept, for :data:`FIG12_MODEL`.

        One published run with ``--components max(components)``; each count ``k`` renders that
        asset with its first ``k`` components (PCA components and their quantised planes are
        independent of how many are kept, so this is the asset ``--components k`` publishes).
        The training RMS is the record's ``rms_by_components`` curve (on the pipeline's pixel
        sample, coefficients before quantisation).
        """
        from workflow.plan import Settings

        spec = self.split.spec
        F = len(self.split.train) * spec.channels
        kmax = min(max(components), F)
        version, rec = self.publish(Settings(model=FIG12_MODEL, components=kmax))
        asset = self.load(version)
        kept = int(rec.components)
        ks = sorted(
            {k for k in components if k <= kept}
            | ({selected} if selected is not None and selected <= kept else set())
        )
        held = [
            score(
                render_heldout(asset, self.scored.test_lights, self.grid, components=k),
                self._obs,
                spec.colorspace,
            )["heldout_rms"]
            for k in ks
        ]
        curve = list(rec.metrics.extra.get("rms_by_components") or [])
        return {
            "capture": spec.id,
            "source": self.src.source,
            "model": FIG12_MODEL,
            "components": ks,
            "heldout_rms": held,
            "train_rms": [float(curve[k]) if k < len(curve) else None for k in ks],
            "selected": selected,
        }


def capture_info(run: CaptureRun) -> dict:
    """What results.json says about one capture."""
    spec = run.split.spec
    note = []
    if spec.dropped_lights:
        note.append("left out below the horizon: " + ", ".join(spec.dropped_lights))
    if run.test_split is not None:
        note.append(f"scored on the held-out lights of {run.test_split.spec.folder}")
    return {
        "id": spec.id,
        "source": run.src.source,
        "height": spec.height,
        "width": spec.width,
        "n_lights": spec.n_lights,
        "channels": spec.channels,
        "dtype": spec.dtype,
        "light_kind": spec.light_kind,
        "colorspace": spec.colorspace,
        "heldout_lights": [int(i) for i in run.scored.test],
        "scored_pixels": run.grid.n_pixels,
        "scored_on": run.grid.describe(),
        "heldout_saturated_frac": run.heldout_saturated_frac,
        "medium": spec.metadata.get("medium") or run.src.info.get("medium"),
        "title": spec.metadata.get("title") or run.src.info.get("title"),
        "note": "; ".join(note),
    }


def evaluate_capture(
    src: CaptureSource,
    methods: Sequence[Method],
    *,
    holdout_every: int = 6,
    holdout_first: int = 2,
    sample_pixels: int | None = DEFAULT_SAMPLE_PIXELS,
    fig12_components: Sequence[int] | None = FIG12_COMPONENTS,
    record_errors: bool = False,
    test_source: CaptureSource | None = None,
    progress: ProgressCallback = no_progress,
) -> tuple[dict, list[dict], dict | None]:
    """Every method on one capture, through the pipeline; ``(capture info, rows, fig12 entry)``.

    Parameters
    ----------
    src : CaptureSource
    methods : sequence of Method
    holdout_every, holdout_first : int
        The split, ``paintlight.metrics.holdout_split(K, every, first)``.
    sample_pixels : int or None
        Score on a uniform grid of at most this many pixels (None: every pixel).
    fig12_components : sequence of int or None
        Component counts for the Figure 12 curve (:data:`FIG12_MODEL`); None or empty skips it.
    record_errors : bool
        A method that cannot be fitted (too few lights, a parameter outside its storage range)
        gives a row with ``error`` set instead of raising.
    test_source : CaptureSource, optional
        Score against this capture's held-out lights instead (same painting and pixels, another
        rig: the stress sweeps fit a few-light capture and test it on the full rig's lights).
    """
    split = split_capture(src, holdout_every, holdout_first)
    test_split = None
    spec = split.spec
    if test_source is not None:
        test_split = split_capture(test_source, holdout_every, holdout_first)
        t = test_split.spec
        if (t.height, t.width, t.channels, t.light_kind) != (
            spec.height,
            spec.width,
            spec.channels,
            spec.light_kind,
        ):
            raise InputError(
                "the test capture must have the same size, channels and kind of lights", path=str(t.folder)
            )
    grid = PixelGrid.for_capture(spec.height, spec.width, sample_pixels)
    rows: list[dict] = []
    fig12 = None
    run = CaptureRun(src, split, grid, test_split, progress, record_errors)
    try:
        run.__enter__()
    except PaintlightError as exc:  # e.g. a training split that ingest refuses (too few lights)
        if not record_errors:
            raise
        info = capture_info(run) | {"note": f"not ingested: {exc}"}
        return info, [run.base_row(m) | {"error": str(exc)} for m in methods], None
    try:
        info = capture_info(run)
        for i, m in enumerate(methods):
            progress(f"{spec.id}: {m.name}", i, len(methods))
            rows.append(run.row(m))
        if fig12_components and FIG12_MODEL in models():
            progress(f"{spec.id}: figure 12", len(methods), len(methods) + 1)
            sel = next(
                (r["components"] for r in rows if r["method"] == FIG12_MODEL and r["error"] is None), None
            )
            try:
                fig12 = run.fig12(fig12_components, sel)
            except PaintlightError:
                if not record_errors:
                    raise
    finally:
        run.__exit__(None, None, None)
    return info, rows, fig12


def run_evaluation(
    sources: Sequence[CaptureSource],
    methods: Sequence[Method],
    *,
    holdout_every: int = 6,
    holdout_first: int = 2,
    sample_pixels: int | None = DEFAULT_SAMPLE_PIXELS,
    fig12_components: Sequence[int] | None = FIG12_COMPONENTS,
    record_errors: bool = True,
    progress: ProgressCallback = no_progress,
) -> dict:
    """Every method on every capture; the dict ``results.json`` holds."""
    from workflow import evaluate_report as rep

    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    t0 = time.perf_counter()
    caps, rows, fig12 = [], [], []
    for src in sources:
        info, r, f = evaluate_capture(
            src,
            methods,
            holdout_every=holdout_every,
            holdout_first=holdout_first,
            sample_pixels=sample_pixels,
            fig12_components=fig12_components,
            record_errors=record_errors,
            progress=progress,
        )
        caps.append(info)
        rows.extend(r)
        if f is not None:
            fig12.append(f)
    return {
        "schema_version": SCHEMA_VERSION,
        "kind": "evaluation",
        "started": started,
        "seconds": time.perf_counter() - t0,
        "protocol": {
            "holdout": f"paintlight.metrics.holdout_split(K, every={holdout_every}, first={holdout_first})",
            "holdout_every": holdout_every,
            "holdout_first": holdout_first,
            "path": "training lights -> capture folder (symlinks + .lp) -> workflow.ingest -> "
            "workflow.pipeline.run_home(Settings, SerialExecutor) -> published version",
            "render": "Catalog.load_asset + paintlight.render.relight at the held-out light "
            "(as catalog render)",
            "photographs": "workflow.stages.decode_raw (the pipeline's raw-to-linear rule)",
            "metrics": "RMS of 255*encode(clip(render)) - 255*encode(photo) over scored pixels, channels and "
            "held-out lights; PSNR = 20 log10(255/RMS); SSIM averaged over held-out images",
            "sample_pixels": sample_pixels,
            "bytes_per_pixel": "the published version's record (catalog.store's definition)",
            "fit_seconds": "the published version's record (wall clock, serial executor)",
        },
        "machine": rep.machine_info(),
        "methods": [{"name": m.name, "settings": m.settings.record()} for m in methods],
        "fields": list(RESULT_FIELDS),
        "captures": caps,
        "results": rows,
        "fig12": fig12,
        "summary": rep.summarise(rows),
    }
