"""Reflectance models behind one interface (``paintlight.models.base.Model``).

``get_model(name, **options)`` for ``"paper"`` (Lambert + lobe), ``"diffuse"`` (Lambert only),
``"auto"`` (per-pixel choice by BIC), ``"ptm"``, ``"hsh2"``, ``"hsh3"``.
"""

from __future__ import annotations

from paintlight.errors import InputError
from paintlight.models.base import FitResult, Model

MODEL_NAMES = ("paper", "diffuse", "auto", "ptm", "hsh2", "hsh3")


def get_model(name: str, **options) -> Model:
    """The model called ``name``, configured with ``options`` (see each class for its options)."""
    from paintlight.models.linear import HSHModel, PTMModel
    from paintlight.models.paper import PaperModel

    try:
        if name in ("paper", "diffuse", "auto"):
            return PaperModel(mode=name, **options)
        if name == "ptm":
            return PTMModel(**options)
        if name in ("hsh2", "hsh3"):
            return HSHModel(order=int(name[-1]), **options)
    except TypeError as exc:
        raise InputError(f"bad option for model {name!r}: {exc}") from None
    raise InputError(f"unknown model {name!r}; choose one of {', '.join(MODEL_NAMES)}")


__all__ = ["FitResult", "MODEL_NAMES", "Model", "get_model"]
