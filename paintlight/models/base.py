"""The interface every reflectance model implements (paper, diffuse, auto, PTM, HSH).

Conventions (shared by the fitter, the renderer, the evaluation and the web viewer)
-----------------------------------------------------------------------------------
- ``stack``: float32 array ``(P, K, C)``: P pixels, K lights, C channels (3 for RGB, 1 for grey),
  **linear** intensity normalised so that 1.0 is the sensor's clip level.
- ``L``: unit light directions, ``(K, 3)`` (distant lights) or ``(P, K, 3)`` (per-pixel directions
  from light positions, paper eq. 1). x right, y up, z toward the camera; z > 0.
- ``V``: unit view direction, ``(3,)`` or ``(P, 3)``; ``None`` means (0, 0, 1).
- ``saturated``: bool ``(P, K, C)``: samples at the clip level (censored in the fit).
- Parameter maps: ``dict[str, ndarray]`` with leading axis P (or (H, W) once reshaped into images).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np

from paintlight.errors import InputError


@dataclass
class FitResult:
    """What ``Model.fit`` returns.

    Attributes
    ----------
    params : dict of str to ndarray
        Parameter maps, each with leading axis P; exactly what ``Model.evaluate`` consumes.
    diagnostics : dict of str to ndarray
        Per-pixel ``fit_rms`` (float32, RMS over uncensored samples, linear units),
        ``converged`` (bool), ``n_saturated`` and ``n_shadowed`` (int16: samples treated as
        censored / as cast shadow).
    """

    params: dict[str, np.ndarray]
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    #: censored residual ``(P, K, C)`` float32 at the stored parameters (``Model.fit_residual``)
    residual: np.ndarray | None = None


class Model(abc.ABC):
    """A reflectance model: one forward definition (``evaluate``) and its fitter."""

    #: the ``--model`` name
    name: str = ""

    @abc.abstractmethod
    def fit(
        self,
        stack: np.ndarray,
        L: np.ndarray,
        *,
        V: np.ndarray | None = None,
        saturated: np.ndarray | None = None,
    ) -> FitResult:
        """Fit per-pixel parameters to ``stack`` lit from ``L``."""

    @abc.abstractmethod
    def evaluate(
        self, params: dict[str, np.ndarray], L: np.ndarray, V: np.ndarray | None = None
    ) -> np.ndarray:
        """Predicted linear intensity ``(P, K, C)`` (float32) at lights ``L``: the one forward model."""

    def param_shapes(self, channels: int) -> dict[str, tuple[int, ...]]:
        """Trailing per-pixel shape of each parameter map (for storage and the web viewer)."""
        raise NotImplementedError

    def residuals(self, params, stack, L, V=None, saturated=None) -> np.ndarray:
        """Censored residual ``stack - evaluate(params, L, V)`` as float32 (P, K, C).

        Where a sample is saturated and the prediction is at or above the recorded value the
        residual is 0 (the fit's censoring rule). ``saturated=None`` means samples >= 1.0.
        """
        from paintlight.models.common import check_stack

        stack, L, sat = check_stack(stack, L, saturated)
        pred = self.evaluate(params, L, V)
        if pred.shape != stack.shape:
            raise InputError(f"model predicts shape {pred.shape} for a stack of shape {stack.shape}")
        r = stack - pred
        r[sat & (r <= 0)] = 0.0
        return r.astype(np.float32, copy=False)

    def fit_residual(self, stack, L, *, V=None, saturated=None, stored=None) -> FitResult:
        """``fit``, and its residual at the parameters as they will be stored.

        ``stored`` maps the fitted parameter dict to the one a reader of the asset gets back
        (the storage rounding, e.g. float16 maps); the residual ``I - f(stored(params))`` is
        what the asset's residual layer must hold for its renderer to reproduce the capture.
        Returns the fit with ``residual`` set and ``params`` replaced by ``stored(params)``.
        The paper family computes that residual in one fused pass (no (P, K) temporaries).
        """
        fit = self.fit(stack, L, V=V, saturated=saturated)
        params = fit.params if stored is None else stored(fit.params)
        fit.params = params
        fit.residual = self.residuals(params, stack, L, V, saturated)
        return fit
