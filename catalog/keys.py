"""What names a version in the catalog: asset ids, tag names, version specs; timestamps, settings hashes.

Asset ids become folder names (``assets/<id>/v<N>.zarr``), so they are checked before any path is
built from them; a tag name must never read as a version number or as ``latest``.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import re

from catalog.records import canonical_json
from paintlight.errors import CatalogError

#: asset ids become folder names: one safe path component, no leading dot
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
#: tag names must not read as a version number ("3", "v3") nor as "latest"
TAG_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9._-]{0,63}")
#: a version number as a user writes it: ``3`` or ``v3``
VERSION_SPEC = re.compile(r"[vV]?([0-9]{1,9})")
RESERVED_TAGS = frozenset({"latest"})


def check_id(asset_id) -> str:
    """Return ``asset_id`` if it is a safe asset id, else raise CatalogError naming it.

    A safe id is one path component: ``[A-Za-z0-9][A-Za-z0-9._-]{0,127}`` (so no ``/``, no ``..``
    as a component, no NUL, no leading dot). Capture folder names already follow it.
    """
    if not isinstance(asset_id, str) or not ID_PATTERN.fullmatch(asset_id):
        raise CatalogError(
            f"invalid asset id {asset_id!r}: use letters, digits, '.', '_' and '-' "
            "(first character a letter or digit, at most 128)"
        )
    return asset_id


def check_tag(name) -> str:
    """Return ``name`` if it can be a tag name, else raise CatalogError."""
    if not isinstance(name, str) or not TAG_PATTERN.fullmatch(name):
        raise CatalogError(
            f"invalid tag name {name!r}: start with a letter, then letters, digits, '.', '_' or '-' "
            "(at most 64)"
        )
    if name.lower() in RESERVED_TAGS or VERSION_SPEC.fullmatch(name):
        raise CatalogError(f"invalid tag name {name!r}: it reads as a version (reserved)")
    return name


def utc_now() -> str:
    """ISO-8601 UTC with microseconds and a ``Z``: sorts as text in time order."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def settings_hash(settings: dict) -> str:
    """sha256 of the canonical JSON of the settings."""
    return hashlib.sha256(canonical_json(settings).encode()).hexdigest()
