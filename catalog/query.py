"""``--where FIELD OP VALUE`` filters compiled to parameterised SQL over a whitelist.

Field names and operators are looked up in fixed tables and only those table entries ever reach
the SQL text; every value is bound as a ``?`` parameter. A value like ``oil' OR 1=1 --`` or
``1; DROP TABLE tags`` is therefore just a string that matches nothing.

Fields (the SQL they read) and how values are coerced
----------------------------------------------------
text    ``id``, ``title``, ``artist``, ``medium``, ``model``, ``created`` (ISO-8601 UTC; a date
        prefix such as ``2026-06-01`` compares correctly as text). ``=`` and ``!=`` ignore ASCII
        case; ``like`` takes SQL wildcards ``%`` and ``_`` (also case-insensitive).
integer ``year``, ``components``, ``version``
real    ``fit_rms``, ``heldout_rms``, ``heldout_psnr``, ``heldout_ssim``, ``bytes_per_pixel``,
        ``fit_seconds``

Operators: ``=`` (also ``==``), ``!=``, ``<``, ``<=``, ``>``, ``>=``, ``like``. A missing value
(e.g. no held-out figure measured) never matches a comparison.
"""

from __future__ import annotations

import math

from paintlight.errors import CatalogError

#: field -> (SQL expression over ``v`` = asset_versions, ``p`` = paintings; kind)
FIELDS: dict[str, tuple[str, str]] = {
    "id": ("v.painting_id", "text"),
    "title": ("p.title", "text"),
    "artist": ("p.artist", "text"),
    "medium": ("p.medium", "text"),
    "year": ("p.year", "int"),
    "model": ("v.model", "text"),
    "components": ("v.components", "int"),
    "version": ("v.version", "int"),
    "created": ("v.created", "text"),
    "fit_rms": ("v.fit_rms", "real"),
    "heldout_rms": ("v.heldout_rms", "real"),
    "heldout_psnr": ("v.heldout_psnr", "real"),
    "heldout_ssim": ("v.heldout_ssim", "real"),
    "bytes_per_pixel": ("v.bytes_per_pixel", "real"),
    "fit_seconds": ("v.fit_seconds", "real"),
}

OPERATORS: dict[str, str] = {
    "=": "=",
    "==": "=",
    "!=": "!=",
    "<": "<",
    "<=": "<=",
    ">": ">",
    ">=": ">=",
    "like": "LIKE",
}
OPERATOR_NAMES = ("=", "!=", "<", "<=", ">", ">=", "like")


def _coerce(field: str, kind: str, value: str, op: str):
    if op == "LIKE":
        if kind != "text":
            raise CatalogError(f"'like' needs a text field; {field!r} is numeric (use = < > ...)")
        return str(value)
    if kind == "text":
        return str(value)
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise CatalogError(f"--where {field}: {value!r} is not a number") from None
    if not math.isfinite(number):
        raise CatalogError(f"--where {field}: {value!r} is not a finite number")
    if kind == "int" and op in ("=", "!=") and number != int(number):
        raise CatalogError(f"--where {field}: {value!r} is not a whole number")
    return number


def compile_where(conditions) -> tuple[str, list]:
    """Turn ``[(field, op, value), ...]`` into ``(sql, params)``: conditions joined by AND.

    Parameters
    ----------
    conditions : iterable of (str, str, str)

    Returns
    -------
    sql : str
        ``"1"`` when there are no conditions, else e.g. ``"(p.medium = ? COLLATE NOCASE) AND
        (v.fit_rms < ?)"``: only whitelisted column names and operators, never a value.
    params : list
        The coerced values, in order.

    Raises
    ------
    CatalogError
        Unknown field or operator (the message lists the allowed ones) or a value that is not a
        number for a numeric field.

    Examples
    --------
    >>> compile_where([("medium", "=", "oil"), ("fit_rms", "<", "4")])
    ('(p.medium = ? COLLATE NOCASE) AND (v.fit_rms < ?)', ['oil', 4.0])
    """
    clauses: list[str] = []
    params: list = []
    for cond in conditions:
        if len(cond) != 3:
            raise CatalogError(f"--where needs FIELD OP VALUE, got {' '.join(map(str, cond))!r}")
        field, op, value = (str(c) for c in cond)
        key = field.strip().lower()
        if key not in FIELDS:
            raise CatalogError(f"unknown field {field!r} in --where; fields: {', '.join(FIELDS)}")
        sql_op = OPERATORS.get(op.strip().lower())
        if sql_op is None:
            raise CatalogError(f"unknown operator {op!r} in --where; operators: {' '.join(OPERATOR_NAMES)}")
        column, kind = FIELDS[key]
        params.append(_coerce(key, kind, value, sql_op))
        collate = " COLLATE NOCASE" if kind == "text" and sql_op in ("=", "!=") else ""
        clauses.append(f"({column} {sql_op} ?{collate})")
    return (" AND ".join(clauses) or "1"), params
