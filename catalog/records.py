"""Version records: what the catalog knows about one published asset version, as frozen values.

A :class:`VersionRecord` is what ``catalog show --json`` prints (``to_dict``), what ``history``,
``list`` and ``query`` print one of per row, and what tests and scripts parse back (``from_dict``).
The JSON layout is a public contract (docs/catalog.md); ``schema_version`` changes if it does.

JSON fields (``VersionRecord.to_dict()``)
-----------------------------------------
``schema_version``  int, this layout's version (``RECORD_SCHEMA_VERSION``)
``id``              str, the asset (painting) id
``version``         int >= 1
``created``         str, UTC ISO-8601 timestamp of publication, e.g. ``2026-12-14T05:30:00.123456Z``
``model``           str, ``paper`` | ``diffuse`` | ``auto`` | ``ptm`` | ``hsh2`` | ``hsh3``
``components``      int, residual PCA components kept (0 = none)
``metrics``         object: ``fit_rms`` (grey levels), ``bytes_per_pixel`` (see ``catalog.store``),
                    ``fit_seconds``; ``heldout_rms``, ``heldout_psnr``, ``heldout_ssim`` when
                    measured (absent otherwise); any further metrics the pipeline recorded
``inputs``          object, input file name -> sha256 (from the capture revision)
``capture_revision`` str or null, the capture's revision hash
``settings``        object, the fit settings (model, components, target_rms, ...)
``settings_hash``   str
``provenance``      object: ``package_version``, ``inputs``, and whatever else the pipeline recorded
``metadata``        object, the ``capture.toml`` metadata (title, artist, year, medium, ...)
``tags``            list of str, tag names pointing at this version (sorted)
``path``            str, the version's zarr folder relative to the catalog home
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

RECORD_SCHEMA_VERSION = 1

#: metrics with their own database column (queryable); others live only in the JSON
METRIC_COLUMNS = ("fit_rms", "heldout_rms", "heldout_psnr", "heldout_ssim", "bytes_per_pixel", "fit_seconds")
#: metrics every version has
REQUIRED_METRICS = ("fit_rms", "bytes_per_pixel", "fit_seconds")


def _finite_or_none(value: Any, name: str) -> float | None:
    """Coerce a metric to float; NaN/inf/None become None (JSON has no NaN)."""
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        from paintlight.errors import CatalogError

        raise CatalogError(f"metric {name!r} is not a number: {value!r}") from None
    return v if math.isfinite(v) else None


def json_safe(obj: Any) -> Any:
    """Plain JSON types from numpy scalars/arrays, tuples and paths (for settings and provenance)."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        v = float(obj)
        return v if math.isfinite(v) else None
    if obj is None or isinstance(obj, str | int):
        return obj
    return str(obj)


def canonical_json(obj: Any) -> str:
    """Sorted-key compact JSON: the form stored in the database and hashed."""
    return json.dumps(json_safe(obj), sort_keys=True, separators=(",", ":"))


@dataclass(frozen=True)
class Metrics:
    """The figures of one version. Units: grey levels (RMS), dB (PSNR), bytes, seconds."""

    fit_rms: float | None
    bytes_per_pixel: float | None
    fit_seconds: float | None
    heldout_rms: float | None = None
    heldout_psnr: float | None = None
    heldout_ssim: float | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Required metrics always (null if unknown); held-out ones only when measured."""
        out: dict[str, Any] = {k: getattr(self, k) for k in REQUIRED_METRICS}
        for k in ("heldout_rms", "heldout_psnr", "heldout_ssim"):
            if getattr(self, k) is not None:
                out[k] = getattr(self, k)
        out.update(json_safe(self.extra))
        return out

    @classmethod
    def from_dict(cls, d: dict) -> Metrics:
        d = dict(d or {})
        known = {k: _finite_or_none(d.pop(k, None), k) for k in METRIC_COLUMNS}
        return cls(**known, extra=json_safe(d))


@dataclass(frozen=True)
class VersionRecord:
    """One published asset version (see the module docstring for the JSON fields)."""

    id: str
    version: int
    created: str
    model: str
    components: int
    metrics: Metrics
    inputs: dict
    capture_revision: str | None
    settings: dict
    settings_hash: str
    provenance: dict
    metadata: dict
    path: str
    tags: tuple[str, ...] = ()
    schema_version: int = RECORD_SCHEMA_VERSION

    def to_dict(self) -> dict:
        """The stable JSON form (``catalog show --json``)."""
        return {
            "schema_version": self.schema_version,
            "id": self.id,
            "version": self.version,
            "created": self.created,
            "model": self.model,
            "components": self.components,
            "metrics": self.metrics.to_dict(),
            "inputs": dict(self.inputs),
            "capture_revision": self.capture_revision,
            "settings": dict(self.settings),
            "settings_hash": self.settings_hash,
            "provenance": dict(self.provenance),
            "metadata": dict(self.metadata),
            "tags": sorted(self.tags),
            "path": self.path,
        }

    @classmethod
    def from_dict(cls, d: dict) -> VersionRecord:
        """Inverse of :meth:`to_dict` (unknown keys are ignored, so newer layouts still parse)."""
        return cls(
            id=str(d["id"]),
            version=int(d["version"]),
            created=str(d["created"]),
            model=str(d["model"]),
            components=int(d["components"]),
            metrics=Metrics.from_dict(d.get("metrics", {})),
            inputs=dict(d.get("inputs") or {}),
            capture_revision=d.get("capture_revision"),
            settings=dict(d.get("settings") or {}),
            settings_hash=str(d.get("settings_hash", "")),
            provenance=dict(d.get("provenance") or {}),
            metadata=dict(d.get("metadata") or {}),
            path=str(d.get("path", "")),
            tags=tuple(sorted(d.get("tags") or ())),
            schema_version=int(d.get("schema_version", RECORD_SCHEMA_VERSION)),
        )

    @classmethod
    def from_row(cls, row, tags: tuple[str, ...] = ()) -> VersionRecord:
        """Build from a joined ``asset_versions`` x ``paintings`` x ``capture_revisions`` row."""
        keys = row.keys()
        metrics = json.loads(row["metrics_json"])
        # the columns are the queried truth; the JSON carries the extras
        for k in METRIC_COLUMNS:
            if k in keys and row[k] is not None:
                metrics[k] = row[k]
        provenance = json.loads(row["provenance_json"])
        inputs = json.loads(row["inputs_json"]) if "inputs_json" in keys and row["inputs_json"] else {}
        if not inputs:
            inputs = dict(provenance.get("inputs") or {})
        return cls(
            id=row["painting_id"],
            version=int(row["version"]),
            created=row["created"],
            model=row["model"],
            components=int(row["components"]),
            metrics=Metrics.from_dict(metrics),
            inputs=inputs,
            capture_revision=row["capture_revision"],
            settings=json.loads(row["settings_json"]),
            settings_hash=row["settings_hash"],
            provenance=provenance,
            metadata=json.loads(row["metadata_json"]) if "metadata_json" in keys else {},
            path=row["path"],
            tags=tuple(sorted(tags)),
            schema_version=int(row["record_schema"]),
        )

    def summary(self) -> dict:
        """The flat row that ``list``, ``history`` and ``query`` print as a table or CSV."""
        m = self.metrics
        md = self.metadata
        return {
            "id": self.id,
            "version": self.version,
            "created": self.created,
            "model": self.model,
            "components": self.components,
            "title": md.get("title"),
            "artist": md.get("artist"),
            "year": md.get("year"),
            "medium": md.get("medium"),
            "fit_rms": m.fit_rms,
            "heldout_rms": m.heldout_rms,
            "heldout_psnr": m.heldout_psnr,
            "bytes_per_pixel": m.bytes_per_pixel,
            "fit_seconds": m.fit_seconds,
            "tags": ",".join(sorted(self.tags)),
        }


SUMMARY_FIELDS = (
    "id",
    "version",
    "created",
    "model",
    "components",
    "title",
    "artist",
    "year",
    "medium",
    "fit_rms",
    "heldout_rms",
    "heldout_psnr",
    "bytes_per_pixel",
    "fit_seconds",
    "tags",
)
