"""Questions across versions: the latest of every asset, filtered queries, diffs, incremental runs.

:class:`Queries` is part of :class:`catalog.api.Catalog` and builds on ``catalog.reading``'s records.
"""

from __future__ import annotations

import json

from catalog.keys import check_id
from catalog.query import compile_where
from catalog.records import VersionRecord

_LATEST = "v.version = (SELECT MAX(w.version) FROM asset_versions w WHERE w.painting_id = v.painting_id)"


class Queries:
    """Listing, querying and comparing a catalog's versions."""

    def list(self) -> list[VersionRecord]:
        """The latest version of every asset, by id."""
        return self._records(_LATEST)

    def query(self, conditions=(), *, all_versions: bool = False) -> list[VersionRecord]:
        """Versions matching every ``(field, op, value)`` (see :mod:`catalog.query`).

        Only each asset's latest version is considered unless ``all_versions``.
        """
        where, params = compile_where(conditions)
        if not all_versions:
            where = f"{_LATEST} AND {where}"
        return self._records(where, params)

    def find_version(self, asset_id: str, capture_revision: str | None, settings_hash: str) -> int | None:
        """Latest version fitted from this capture revision with these settings, or None.

        The pipeline calls this to skip captures whose inputs and settings did not change.
        """
        check_id(asset_id)
        rows = self._rows(
            "SELECT MAX(version) FROM asset_versions WHERE painting_id = ? AND capture_revision IS ? "
            "AND settings_hash = ?",
            (asset_id, capture_revision, settings_hash),
        )
        if rows[0][0] is None:
            return None
        n = int(rows[0][0])
        # a damaged version does not count as done: the run publishes a new one from the capture
        if self.damage(asset_id, n) is not None:
            return None
        problem = self.quick_check(asset_id, n)
        if problem is not None:
            self.record_damage(asset_id, n, problem)
            return None
        return n

    def diff(self, asset_id: str, v1, v2) -> dict:
        """What changed from version ``v1`` to ``v2``: settings, metrics, inputs, model.

        Returns
        -------
        dict
            ``id``, ``from``, ``to`` (version numbers); ``changes``: {field: {"from": a, "to": b}}
            for ``model``, ``components``, ``capture_revision``, ``settings.<key>``,
            ``metadata.<key>``; ``metrics``: {name: {"from", "to", "delta"}} for every metric that
            differs; ``inputs``: {"added": [...], "removed": [...], "changed": [...]} file names.
        """
        a, b = self.get(asset_id, v1), self.get(asset_id, v2)
        return {
            "id": asset_id,
            "from": a.version,
            "to": b.version,
            "changes": _field_changes(a, b),
            "metrics": _metric_changes(a.metrics.to_dict(), b.metrics.to_dict()),
            "inputs": _input_changes(a.inputs, b.inputs),
        }

    def to_json(self, records) -> str:
        """Records as the stable JSON list (``--json`` of list, history, query)."""
        return json.dumps([r.to_dict() for r in records], indent=2)


def _field_changes(a: VersionRecord, b: VersionRecord) -> dict[str, dict]:
    changes: dict[str, dict] = {}
    for key in ("model", "components", "capture_revision", "settings_hash"):
        if getattr(a, key) != getattr(b, key):
            changes[key] = {"from": getattr(a, key), "to": getattr(b, key)}
    for prefix, da, dbb in (("settings", a.settings, b.settings), ("metadata", a.metadata, b.metadata)):
        for key in sorted(set(da) | set(dbb)):
            if da.get(key) != dbb.get(key):
                changes[f"{prefix}.{key}"] = {"from": da.get(key), "to": dbb.get(key)}
    return changes


def _metric_changes(ma: dict, mb: dict) -> dict[str, dict]:
    metrics: dict[str, dict] = {}
    for key in sorted(set(ma) | set(mb)):
        x, y = ma.get(key), mb.get(key)
        if x != y:
            delta = y - x if isinstance(x, int | float) and isinstance(y, int | float) else None
            metrics[key] = {"from": x, "to": y, "delta": delta}
    return metrics


def _input_changes(ia: dict, ib: dict) -> dict[str, list[str]]:
    return {
        "added": sorted(set(ib) - set(ia)),
        "removed": sorted(set(ia) - set(ib)),
        "changed": sorted(k for k in set(ia) & set(ib) if ia[k] != ib[k]),
    }
