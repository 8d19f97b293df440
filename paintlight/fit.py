"""Residuals of a fitted model, with the censoring rule the fit used.

The fitting itself is each model's ``fit`` (the vectorised kernel is ``paintlight._kernel``);
this module holds what the pipeline, the residual PCA and the evaluation share with it.
"""

from __future__ import annotations

import numpy as np

from paintlight.models.base import Model


def residuals(model: Model, params: dict, stack, L, V=None, saturated=None) -> np.ndarray:
    """``stack - model.evaluate(params, L, V)`` as float32 (P, K, C), censored (``Model.residuals``).

    Where a sample is saturated and the prediction is at or above the recorded value (the clip
    level 1.0) the residual is 0: the sensor could not have recorded more, so the model is not
    wrong there (the fit's censoring rule). ``saturated=None`` means samples >= 1.0. After a
    fit, ``Model.fit_residual`` gives the same at the stored parameters in one call.
    """
    return model.residuals(params, stack, L, V, saturated)


def censored_cost(model: Model, params: dict, stack, L, V=None, saturated=None, exclude=None) -> np.ndarray:
    """Per-pixel sum of squared censored residuals (float64); ``exclude`` (P, K) drops samples."""
    r = residuals(model, params, stack, L, V, saturated).astype(np.float64)
    if exclude is not None:
        r = r * ~np.asarray(exclude, bool)[:, :, None]
    return np.einsum("pkc,pkc->p", r, r)
