"""The relightable asset, in memory: everything rendering needs and nothing else.

``catalog.store`` writes and reads it as an immutable zarr group; ``paintlight.render`` renders it;
the web bundle is exported from it. Field meanings are the contract between those three.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ASSET_SCHEMA_VERSION = 1


@dataclass
class QuantizedPlanes:
    """Per-pixel residual coefficients stored as integers: ``value = q * scale + bias`` per plane.

    Attributes
    ----------
    q : ndarray, uint8 or uint16, shape (H, W, M)
    scale, bias : ndarray, float32, shape (M,)
    """

    q: np.ndarray
    scale: np.ndarray
    bias: np.ndarray

    def dequantize(self) -> np.ndarray:
        """Float32 coefficients ``(H, W, M)``."""
        return self.q.astype(np.float32) * self.scale.astype(np.float32) + self.bias.astype(np.float32)


@dataclass
class Asset:
    """A fitted painting.

    Attributes
    ----------
    model : str
        The ``--model`` name that produced ``params`` (``paper``, ``diffuse``, ``auto``, ``ptm``,
        ``hsh2``, ``hsh3``); ``paintlight.models.get_model(model)`` evaluates it.
    params : dict of str to ndarray
        Parameter maps with leading axes (H, W), as the model's ``fit`` returned them, reshaped.
    light_dirs : ndarray, float32, (K, 3)
        Nominal unit directions (from the painting's centre) of the K lights the asset was fitted
        on, in fitting order; the residual basis is indexed by these.
    light_kind : str
        ``"directions"`` or ``"positions"``: how the capture gave its lights (and how
        ``catalog render --light`` is read).
    light_positions_mm : ndarray or None, (K, 3)
        The light positions when ``light_kind == "positions"``.
    rig : str
        ``"arc"`` (all lights in one plane through the view axis) or ``"dome"``.
    width_mm, height_mm : float or None
        The painted area the image covers (needed for per-pixel directions from positions).
    camera_mm : ndarray or None, (3,)
        Camera centre; None means far away on the z axis (V = (0, 0, 1)).
    colorspace : str
        ``"srgb"`` or ``"linear"``: how to encode renders for display.
    residual_mean : ndarray, float32, (K, C)
        Mean residual per light and channel (zero-size K axis allowed when no residual is kept).
    residual_basis : ndarray, float32, (M, K, C)
        Residual components at the captured lights; M may be 0.
    coeffs : QuantizedPlanes or ndarray or None
        Per-pixel residual coefficients (H, W, M), quantised or float32.
    metadata : dict
        ``capture.toml`` metadata (title, artist, medium, ...), for information only.
    light_model : dict or None
        For the light-basis family (``paintlight.lightbasis``: ``lightpca``, ``rbf``, ``ptm``,
        ``hsh2``, ``hsh3``): ``family``, ``basis`` (``LightBasis.to_dict``), ``ridge`` and the
        plane dequantisation ``scale`` and ``bias`` (M values each). ``params`` then holds one map,
        ``planes`` (H, W, M) uint8, and no residual is kept. None for reflectance models.
    light_mean : ndarray or None, float32, (n_b, C)
        The representation's mean coefficients :math:`c_0`.
    light_components : ndarray or None, float32, (M, n_b, C)
        The representation's components :math:`V`.
    """

    model: str
    params: dict[str, np.ndarray]
    light_dirs: np.ndarray
    light_kind: str = "directions"
    light_positions_mm: np.ndarray | None = None
    rig: str = "dome"
    width_mm: float | None = None
    height_mm: float | None = None
    camera_mm: np.ndarray | None = None
    colorspace: str = "srgb"
    residual_mean: np.ndarray | None = None
    residual_basis: np.ndarray | None = None
    coeffs: QuantizedPlanes | np.ndarray | None = None
    metadata: dict = field(default_factory=dict)
    light_model: dict | None = None
    light_mean: np.ndarray | None = None
    light_components: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the painting in pixels."""
        first = next(iter(self.params.values()))
        return int(first.shape[0]), int(first.shape[1])

    @property
    def n_components(self) -> int:
        """Residual components kept (M)."""
        return 0 if self.residual_basis is None else int(self.residual_basis.shape[0])

    def coefficient_array(self) -> np.ndarray | None:
        """Float32 residual coefficients (H, W, M), dequantised if needed."""
        if self.coeffs is None:
            return None
        if isinstance(self.coeffs, QuantizedPlanes):
            return self.coeffs.dequantize()
        return np.asarray(self.coeffs, dtype=np.float32)
