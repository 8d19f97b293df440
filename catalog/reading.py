"""Reading versions: resolve a version spec, fetch records, open a version's data checked.

:class:`VersionReading` is part of :class:`catalog.api.Catalog`, which provides ``home``,
``db_path``, ``conn`` and ``_rows``. Every read of a version's data goes through
:meth:`VersionReading.open_version` (folder, uuid and content hash checked, then each chunk as it
is read); damage found on the way is recorded (``catalog.damage``) before the read is refused.
"""

from __future__ import annotations

from pathlib import Path

from catalog import integrity, store
from catalog.keys import VERSION_SPEC, check_id
from catalog.records import VersionRecord
from paintlight.asset import Asset
from paintlight.errors import CatalogError

_SELECT = """
SELECT v.*, c.inputs_json AS inputs_json
FROM asset_versions v
JOIN paintings p ON p.id = v.painting_id
LEFT JOIN capture_revisions c ON c.painting_id = v.painting_id AND c.revision = v.capture_revision
"""


class VersionReading:
    """Version numbers, records and checked readers of one catalog's versions."""

    def _tags_for(self, asset_id: str | None = None) -> dict[tuple[str, int], list[str]]:
        if asset_id is None:
            rows = self._rows("SELECT painting_id, name, version FROM tags")
        else:
            rows = self._rows(
                "SELECT painting_id, name, version FROM tags WHERE painting_id = ?", (asset_id,)
            )
        out: dict[tuple[str, int], list[str]] = {}
        for r in rows:
            out.setdefault((r["painting_id"], r["version"]), []).append(r["name"])
        return out

    def _records(self, where: str, params=(), order: str = "v.painting_id, v.version") -> list[VersionRecord]:
        rows = self._rows(f"{_SELECT} WHERE {where} ORDER BY {order}", params)
        tags = self._tags_for()
        return [
            VersionRecord.from_row(r, tuple(tags.get((r["painting_id"], r["version"]), ()))) for r in rows
        ]

    def ids(self) -> list[str]:
        """Every asset id with at least one version, sorted."""
        rows = self._rows("SELECT DISTINCT painting_id FROM asset_versions ORDER BY painting_id")
        return [r[0] for r in rows]

    def _require_asset(self, asset_id: str) -> None:
        check_id(asset_id)
        if not self._rows("SELECT 1 FROM asset_versions WHERE painting_id = ? LIMIT 1", (asset_id,)):
            known = self.ids()
            shown = ", ".join(known[:10]) + (", ..." if len(known) > 10 else "")
            raise CatalogError(
                f"no asset {asset_id!r} in the catalog at {self.home}"
                + (f" (assets: {shown})" if known else " (it is empty)")
            )

    def versions(self, asset_id: str) -> list[int]:
        """The version numbers of an asset, ascending (empty if unknown)."""
        check_id(asset_id)
        rows = self._rows(
            "SELECT version FROM asset_versions WHERE painting_id = ? ORDER BY version", (asset_id,)
        )
        return [r[0] for r in rows]

    def resolve_version(self, asset_id: str, spec=None) -> int:
        """The version number meant by ``spec``: None or ``"latest"``, an int, ``"3"``, ``"v3"``, or a tag.

        Raises
        ------
        CatalogError
            Unknown asset, version or tag (the message lists what exists).
        """
        self._require_asset(asset_id)
        versions = self.versions(asset_id)
        if spec is None or (isinstance(spec, str) and spec.strip().lower() == "latest"):
            return versions[-1]
        if isinstance(spec, bool):
            raise CatalogError(f"invalid version {spec!r}")
        if isinstance(spec, int):
            number = spec
        else:
            spec = str(spec).strip()
            m = VERSION_SPEC.fullmatch(spec)
            if not m:
                # any other string is a tag name, looked up as a plain value
                return self._tagged_version(asset_id, spec, versions)
            number = int(m.group(1))
        if number not in versions:
            raise CatalogError(f"asset {asset_id!r} has no version {number} (versions 1-{versions[-1]})")
        return number

    def _tagged_version(self, asset_id: str, name: str, versions: list[int]) -> int:
        rows = self._rows("SELECT version FROM tags WHERE painting_id = ? AND name = ?", (asset_id, name))
        if not rows:
            rows = self._rows("SELECT name FROM tags WHERE painting_id = ?", (asset_id,))
            tags = sorted(r[0] for r in rows)
            raise CatalogError(
                f"asset {asset_id!r} has no version or tag {name!r} "
                f"(versions 1-{versions[-1]}" + (f"; tags: {', '.join(tags)})" if tags else ")")
            )
        return int(rows[0][0])

    def get(self, asset_id: str, version=None) -> VersionRecord:
        """The record of one version (``version`` as in :meth:`resolve_version`)."""
        n = self.resolve_version(asset_id, version)
        return self._records("v.painting_id = ? AND v.version = ?", (asset_id, n))[0]

    def latest(self, asset_id: str) -> VersionRecord:
        return self.get(asset_id, None)

    def history(self, asset_id: str) -> list[VersionRecord]:
        """Every version of an asset, oldest first."""
        self._require_asset(asset_id)
        return self._records("v.painting_id = ?", (asset_id,))

    def version_path(self, asset_id: str, version=None) -> Path:
        """The zarr folder of a registered version."""
        return self.home / self.get(asset_id, version).path

    def _version_row(self, asset_id: str, n: int):
        row = self._rows(
            "SELECT path, data_uuid, content_hash FROM asset_versions WHERE painting_id = ? AND version = ?",
            (asset_id, n),
        )[0]
        expected = f"assets/{asset_id}/v{n}.zarr"
        if row["path"] != expected:
            # the layout is fixed; a row pointing elsewhere (e.g. edited to "../..") is not followed
            raise CatalogError(
                f"corrupt catalog row: {asset_id} v{n} points at {row['path']!r}, not {expected!r}",
                path=str(self.db_path),
            )
        return row

    def open_version(self, asset_id: str, version=None) -> store.VersionReader:
        """A registered version opened for checked, window-by-window reading.

        Every array read through it refuses damaged or missing chunks
        (:class:`catalog.integrity.DamagedError`); a version whose folder is gone, or whose metadata
        no longer matches the content hash recorded at publish, is refused here. Damage found is
        recorded (:meth:`damage`), so ``catalog show`` marks the version.
        """
        n = self.resolve_version(asset_id, version)
        row = self._version_row(asset_id, n)
        path = self.home / row["path"]
        try:
            reader = store.open_version(path, expect_uuid=row["data_uuid"])
            if row["content_hash"] is not None and integrity.content_hash(path) != row["content_hash"]:
                raise integrity.DamagedError(
                    f"asset {asset_id} v{n}: its metadata differs from what was published (content hash); "
                    "nothing is served from it: re-run `workflow run` to publish a new version from its "
                    "capture (or restore the folder from a backup)",
                    path=str(path),
                    asset_id=asset_id,
                    version=n,
                )
        except CatalogError as exc:
            if isinstance(exc, integrity.DamagedError) or not path.is_dir():
                self.record_damage(asset_id, n, exc.message.split(": ", 1)[-1])
            raise
        return _RecordingReader(self, asset_id, n, reader)

    def load_asset(self, asset_id: str, version=None) -> Asset:
        """The asset of a version (``None`` = latest, an int, ``"v3"`` or a tag name), every chunk checked."""
        n = self.resolve_version(asset_id, version)
        self.open_version(asset_id, n)  # folder, uuid and content hash
        row = self._version_row(asset_id, n)
        try:
            return store.load_asset(self.home / row["path"], expect_uuid=row["data_uuid"])
        except integrity.DamagedError as exc:
            self.record_damage(asset_id, n, exc.problems[0].describe() if exc.problems else exc.message)
            raise

    def open_asset(self, asset_id: str, version=None) -> Asset:
        """The asset of a version with its per-pixel maps left on disk, read window by window.

        The same checks and values as :meth:`load_asset` (every window read checks its chunks:
        ``catalog.store.open_asset``); what every command that renders, exports or publishes uses,
        so that memory is bounded by the window it works on and not by the painting.
        """
        n = self.resolve_version(asset_id, version)
        self.open_version(asset_id, n)  # folder, uuid and content hash
        row = self._version_row(asset_id, n)
        return store.open_asset(self.home / row["path"], expect_uuid=row["data_uuid"])


class _RecordingReader:
    """A :class:`catalog.store.VersionReader` that records damage in the catalog when a read is refused."""

    def __init__(self, cat: VersionReading, asset_id: str, version: int, reader: store.VersionReader):
        self._cat, self._id, self._n, self._reader = cat, asset_id, version, reader

    def __getattr__(self, name):
        return getattr(self._reader, name)

    def __contains__(self, name: str) -> bool:
        return name in self._reader

    def array(self, name: str):
        cat, asset_id, n = self._cat, self._id, self._n
        inner = self._reader.array(name)

        class _Recording:
            shape, dtype, chunks = inner.shape, inner.dtype, inner.chunks

            def __getitem__(self, selection):
                try:
                    return inner[selection]
                except integrity.DamagedError as exc:
                    detail = exc.problems[0].describe() if exc.problems else exc.message
                    cat.record_damage(asset_id, n, detail)
                    raise

        return _Recording()
