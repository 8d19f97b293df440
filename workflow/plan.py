"""What ``workflow run`` fits with, and one capture's run as data.

:class:`Settings` (the run's options, hashed into the catalog record) and :class:`CaptureInfo`
(plain values read from an ingested capture store) describe a run; :func:`make_plan` turns them
into a :class:`CapturePlan`: one picklable :class:`TileJob` (everything a tile stage needs, by
value and by absolute path) and the tile grid. :func:`prepare_work` starts the run's work area.
Nothing here runs a stage (``workflow.stages``) or holds a lock (``workflow.workarea``).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from paintlight.errors import InputError
from workflow.choices import DEFAULT_MAX_BYTES, LIGHT_MODELS, MODELS, SEARCHES
from workflow.stages import get_model, read_tile, tile_geometry
from workflow.tiles import Tile, tile_grid
from workflow.workarea import WORK_DIR

#: bump when the work-area layout or the stage semantics change (part of the run key)
PIPELINE_SCHEMA = 3


# ------------------------------------------------------------------------------------------ settings


@dataclass(frozen=True)
class Settings:
    """What a run fits with. Everything but ``tile`` is part of the settings hash.

    Attributes
    ----------
    model : str
        ``--model``: one of :data:`MODELS`. ``auto`` (the default), ``lightpca``, ``rbf``, ``ptm``,
        ``hsh2`` and ``hsh3`` are light-basis representations (``workflow.lightstages``); ``paper``
        and ``diffuse`` the paper's reflectance model plus residual PCA.
    components : int or None
        ``--components K``: light-basis family: exactly K planes (``lightpca``/``auto``/``rbf``);
        paper family: exactly K residual components (capped at what the basis has).
    target_rms : float or None
        ``--target-rms X``: light-basis family: the fewest bytes whose *held-out* validation RMS
        (grey levels) is at most X; paper family: the fewest components whose asset RMS on the
        training lights is at most X (default ``paintlight.residual.DEFAULT_TARGET_RMS``).
    max_bytes_per_pixel : float
        ``--max-bytes-per-pixel B``: the budget ``auto`` and ``lightpca`` choose within.
    max_components : int
        Cap for the target rule.
    coeff_bits : {8, 16}
        Coefficient plane precision.
    sample_size : int
        Pixels in the uniform sample used for the component choice, quantisation range and metrics.
    search : str
        ``--search``: how hard the paper family searches each pixel (:data:`SEARCHES`, default
        ``"fast"``; ``paintlight.models.paper.PaperModel``). In the settings hash of the paper
        family only; a light-basis model has no such search and refuses another value.
    tile : int or None
        Tile edge in pixels; ``None`` uses the capture's own chunk size. Not in the settings hash:
        the asset does not depend on it (beyond float rounding in the PCA sums).
    """

    model: str = "auto"
    components: int | None = None
    target_rms: float | None = None
    max_bytes_per_pixel: float = DEFAULT_MAX_BYTES
    max_components: int = 16
    coeff_bits: int = 8
    sample_size: int = 20000
    search: str = SEARCHES[0]
    tile: int | None = None

    def __post_init__(self):
        if self.model not in MODELS:
            raise InputError(f"unknown model {self.model!r}; choose one of {', '.join(MODELS)}")
        if self.components is not None and self.target_rms is not None:
            raise InputError("give --components or --target-rms, not both")
        if self.components is not None and not (isinstance(self.components, int) and self.components >= 0):
            raise InputError(f"--components must be a whole number >= 0, got {self.components!r}")
        if self.target_rms is not None and not (np.isfinite(self.target_rms) and self.target_rms >= 0):
            raise InputError(f"--target-rms must be a number of grey levels >= 0, got {self.target_rms!r}")
        if not (np.isfinite(self.max_bytes_per_pixel) and self.max_bytes_per_pixel >= 1):
            raise InputError(f"--max-bytes-per-pixel must be a number >= 1, got {self.max_bytes_per_pixel!r}")
        if self.coeff_bits not in (8, 16):
            raise InputError(f"coefficient bits must be 8 or 16, got {self.coeff_bits!r}")
        if self.tile is not None and not (isinstance(self.tile, int) and 8 <= self.tile <= 8192):
            raise InputError(f"--tile must be a whole number of pixels in 8..8192, got {self.tile!r}")
        if not (isinstance(self.sample_size, int) and self.sample_size >= 1):
            raise InputError(f"sample size must be >= 1, got {self.sample_size!r}")
        if self.search not in SEARCHES:
            raise InputError(f"unknown search {self.search!r}; choose one of {', '.join(SEARCHES)}")
        if self.search != SEARCHES[0] and self.light_family:
            raise InputError(
                f"--search applies to the paper family (--model paper or diffuse), not {self.model}")

    @property
    def light_family(self) -> bool:
        """True for the light-basis representations (``workflow.lightstages``)."""
        return self.model in LIGHT_MODELS

    def effective_target(self) -> float | None:
        if self.components is not None:
            return None
        if self.light_family:
            return None if self.target_rms is None else float(self.target_rms)
        if self.target_rms is not None:
            return float(self.target_rms)
        from paintlight.residual import DEFAULT_TARGET_RMS

        return float(DEFAULT_TARGET_RMS)

    def record(self) -> dict:
        """The settings as stored in the catalog record (and hashed); ``search`` for the paper
        family only (a light-basis record, and its hash, are as before the option existed)."""
        record = {
            "model": self.model,
            "components": self.components,
            "target_rms": self.effective_target(),
            "max_bytes_per_pixel": float(self.max_bytes_per_pixel),
            "max_components": self.max_components,
            "coeff_bits": self.coeff_bits,
            "sample_size": self.sample_size,
            "pipeline_schema": PIPELINE_SCHEMA,
        }
        if not self.light_family:
            record["search"] = self.search
        return record

    def hash(self) -> str:
        from catalog.api import settings_hash

        return settings_hash(self.record())


# ------------------------------------------------------------------------------------ the capture


@dataclass(frozen=True)
class CaptureInfo:
    """What the stages need to know about one ingested capture: plain values and an absolute path."""

    id: str
    url: str
    revision: str
    height: int
    width: int
    n_lights: int
    channels: int
    dtype: str
    saturation: float
    colorspace: str
    light_kind: str
    lights: tuple
    width_mm: float | None
    height_mm: float | None
    camera_mm: tuple | None
    tile: int
    inputs: dict = field(default_factory=dict, compare=False)
    metadata: dict = field(default_factory=dict, compare=False)
    # sphere calibration (workflow/calibrate.py): where the lights came from, and circles
    # (x, y, r pixels) over the spheres, whose pixels stay out of the residual basis and metrics
    lights_source: str = "lp"
    mask: tuple = ()

    @classmethod
    def open(cls, path: str | Path) -> CaptureInfo:
        """Read a capture store's attrs (``workflow.capture.open_capture``: complete stores only)."""
        from workflow.capture import open_capture

        path = Path(path).resolve()
        store = open_capture(path)
        a = store.attrs
        if tuple(store.images.shape) != (a["height"], a["width"], len(a["lights"]), a["channels"]):
            raise InputError(
                f"capture store images have shape {tuple(store.images.shape)}, but its attrs say "
                f"{a['height']} x {a['width']} pixels, {len(a['lights'])} lights, {a['channels']} channels; "
                "re-ingest it",
                path=str(path),
            )
        cam = a.get("camera_mm")
        return cls(
            id=str(a["id"]),
            url=str(path),
            revision=str(a["revision"]),
            height=int(a["height"]),
            width=int(a["width"]),
            n_lights=len(a["lights"]),
            channels=int(a["channels"]),
            dtype=str(a["dtype"]),
            saturation=float(a["saturation"]),
            colorspace=str(a["colorspace"]),
            light_kind=str(a["light_kind"]),
            lights=tuple(tuple(float(v) for v in row) for row in a["lights"]),
            width_mm=None if a.get("width_mm") is None else float(a["width_mm"]),
            height_mm=None if a.get("height_mm") is None else float(a["height_mm"]),
            camera_mm=None if cam is None else tuple(float(v) for v in cam),
            tile=int(a["tile"]),
            inputs=dict(a.get("inputs") or {}),
            metadata=dict(a.get("metadata") or {}),
            lights_source=str(a.get("lights_source") or "lp"),
            mask=tuple(tuple(float(v) for v in c) for c in (a.get("mask") or {}).get("circles", [])),
        )

    @property
    def n_pixels(self) -> int:
        return self.height * self.width

    def nominal_dirs(self) -> np.ndarray:
        """Unit light directions (K, 3) from the painting's centre (what the asset is indexed by)."""
        from paintlight.geometry import light_directions

        return light_directions(np.asarray(self.lights), self.light_kind)


# ------------------------------------------------------------------------------------ the plan


@dataclass(frozen=True)
class TileJob:
    """Everything a tile stage needs, by value and by absolute path (picklable, no open handles).

    Workers may run in any working directory on any machine that sees these paths: nothing here is
    relative.
    """

    capture: CaptureInfo
    settings: Settings
    tile_size: int
    work_url: str
    param_shapes: dict
    param_dtypes: dict
    sample_stride: int

    @property
    def tiles_dir(self) -> str:
        return os.path.join(self.work_url, "tiles")


@dataclass(frozen=True)
class CapturePlan:
    """One capture's run, as data: the job, its tiles, its keys."""

    job: TileJob
    tiles: tuple[Tile, ...]
    run_key: str
    settings_hash: str

    @property
    def capture(self) -> CaptureInfo:
        return self.job.capture


def run_key(capture: CaptureInfo, settings: Settings, tile_size: int) -> str:
    """``hash(capture revision, settings hash, tile size, package version, pipeline schema)``."""
    import paintlight

    text = json.dumps(
        [capture.revision, settings.hash(), int(tile_size), paintlight.__version__, PIPELINE_SCHEMA]
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def sample_stride(n_pixels: int, sample_size: int) -> int:
    """Offer only every s-th pixel (global index) to the sample: about 4 x ``sample_size`` candidates.

    The sample is then a uniform random subset of a systematic subset of the painting, and each
    tile carries a few hundred rows instead of up to ``sample_size`` of them.
    """
    return max(1, int(n_pixels) // (4 * int(sample_size)))


def _probe_params(capture: CaptureInfo, settings: Settings) -> tuple[dict, dict]:
    """Parameter shapes and dtypes the model produces, as the model declares them.

    The light-basis family has no per-pixel fit: its one map (``planes``) is sized at the choose stage.
    A 2 x 2 corner of the capture is fitted first, so that a capture this model cannot fit (too
    few lights, positions without a painting size) is one error before anything is written. The
    fit is numpy's: the numba engine's compiled kernel would take 0.6-0.9 s to load into this
    process while the workers wait (``test_models_paper`` checks that the engines return what
    their model declares).
    """
    if settings.light_family:
        return {}, {}
    h, w = min(2, capture.height), min(2, capture.width)
    corner = Tile(0, 0, 0, 0, h, 0, w)
    stack, sat = read_tile(capture, corner)
    L, V = tile_geometry(capture, corner)
    model = get_model(settings.model, capture, engine="numpy", search=settings.search)
    model.fit(stack, L, V=V, saturated=sat)
    shapes = {k: tuple(int(s) for s in v) for k, v in model.param_shapes(capture.channels).items()}
    dtypes = {k: np.dtype(v).str for k, v in model.param_dtypes().items()}
    return shapes, dtypes


def prepare_work(work: Path) -> None:
    """Start the work area of a run (its tile folder, an empty work zarr) unless a resumed run has it.

    Nothing per pixel is kept in the zarr: a tile's markers, partial state and (paper family) its
    stored parameter maps are files in ``tiles/`` (``workflow.stages.save_tile_params``), and the
    project stage computes the residual again from the capture and those maps
    (``workflow.stages.tile_residual``).
    """
    import zarr

    if (work / "work.zarr" / "zarr.json").exists() and (work / "run.json").exists():
        return
    # markers vouch for the files beside them: a new work area starts with none
    shutil.rmtree(work / "tiles", ignore_errors=True)
    (work / "tiles").mkdir(parents=True, exist_ok=True)
    zarr.create_group(store=str(work / "work.zarr"), overwrite=True)


def make_plan(capture: CaptureInfo, settings: Settings, home: Path) -> CapturePlan:
    """The run of one capture as data (also creates nothing)."""
    T = int(settings.tile or capture.tile)
    key = run_key(capture, settings, T)
    work = (home / WORK_DIR / capture.id / key).resolve()
    shapes, dtypes = _probe_params(capture, settings)
    job = TileJob(
        capture=capture,
        settings=settings,
        tile_size=T,
        work_url=str(work),
        param_shapes=shapes,
        param_dtypes=dtypes,
        sample_stride=sample_stride(capture.n_pixels, settings.sample_size),
    )
    return CapturePlan(job=job, tiles=tuple(tile_grid(capture.height, capture.width, T)), run_key=key,
                       settings_hash=settings.hash())
