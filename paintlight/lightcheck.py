"""Is a requested render light one the asset can show? Refuse the impossible, flag the extrapolated.

A relightable asset is fitted from K captured lights; it can render any light above the painting,
but it is only trustworthy near the lights it saw. :func:`check_render_light` is what
``catalog render --light`` asks before rendering. It raises :class:`paintlight.errors.InputError`
for a light that cannot light the painting, or that is in the wrong convention, and returns a
warning line (or None) for a light far from every captured one. It never prints.
"""

from __future__ import annotations

import numpy as np

from paintlight.errors import InputError

#: A light whose direction is further than this from every captured light direction is an
#: extrapolation of the fit, worth a warning (degrees).
FAR_ANGLE_DEG = 25.0
#: A position light nearer to the painting's centre than this fraction of the nearest captured
#: light's distance is refused: no rig puts a lamp on the canvas, so it is a direction typed for a
#: positions capture. Nearer than half the nearest or further than twice the furthest captured
#: light is warned about: the per-pixel directions change with distance.
NEAR_FRACTION = 0.1


def _fmt(v) -> str:
    return ",".join(f"{x:.4g}" for x in np.asarray(v, dtype=np.float64))


def check_render_light(light, light_kind: str, light_dirs, light_positions_mm=None,
                       asset_id: str = "the asset") -> str | None:
    """Validate a render light given in the capture's own convention.

    Parameters
    ----------
    light : array_like, (3,)
        ``--light X,Y,Z``: a direction when ``light_kind == "directions"``, a position in mm from
        the painting's centre (painting in the z = 0 plane) when ``light_kind == "positions"``.
    light_kind : {"directions", "positions"}
    light_dirs : array_like, (K, 3)
        The captured lights' nominal unit directions (from the painting's centre).
    light_positions_mm : array_like (K, 3) or None
        The captured positions, for ``"positions"`` captures.
    asset_id : str
        Named in the messages.

    Returns
    -------
    str or None
        One warning line when the light is far from every captured light, else None.

    Raises
    ------
    InputError
        When the light is at or below the horizon (z <= 0: it lights the back of the painting,
        so the render is black), or when a ``"positions"`` capture is given what is evidently a
        unit direction (a length under ``NEAR_FRACTION`` of the nearest captured light's
        distance; such a light would sit on the canvas and render a hotspot).

    Notes
    -----
    The angular distance to the captured set is
    ``min_k arccos(l . d_k)`` with ``l = L / |L|`` and ``d_k`` the captured unit directions;
    it is compared with :data:`FAR_ANGLE_DEG`. For positions, the distance ``|L|`` is also
    compared with the captured range ``[min_k |p_k|, max_k |p_k|]``.
    """
    L = np.asarray(light, dtype=np.float64).reshape(3)
    dirs = np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3)
    norm = float(np.linalg.norm(L))
    if light_kind == "positions" and light_positions_mm is not None:
        pos = np.asarray(light_positions_mm, dtype=np.float64).reshape(-1, 3)
        dist = np.linalg.norm(pos, axis=1)
        median = float(np.median(dist))
        if L[2] <= 0:
            raise InputError(
                f"--light {_fmt(L)} is at or below the painting's plane (z <= 0 mm), so it lights "
                f"nothing; {asset_id}'s lights are positions in mm with z > 0, e.g. "
                f"{_fmt(pos[np.argmax(pos[:, 2])])}"
            )
        if norm < NEAR_FRACTION * float(dist.min()):
            example = L / norm * median
            raise InputError(
                f"--light {_fmt(L)} is {norm:.3g} mm from the painting's centre, but {asset_id}'s lights "
                f"are positions in mm ({dist.min():.0f} to {dist.max():.0f} mm away), not directions; "
                f"the same direction at the captured distance is --light {_fmt(example)}"
            )
        far = _far_warning(L, norm, dirs, asset_id)
        if far is not None:
            return far
        if norm < 0.5 * float(dist.min()) or norm > 2.0 * float(dist.max()):
            return (f"--light {_fmt(L)} is {norm:.0f} mm from the painting's centre, far outside the "
                    f"captured {dist.min():.0f} to {dist.max():.0f} mm: the render extrapolates the fit")
        return None
    if L[2] <= 0:
        raise InputError(
            f"--light {_fmt(L)} is at or below the horizon (z <= 0), so it lights nothing; "
            f"{asset_id}'s lights are directions with z > 0 toward the camera, e.g. "
            f"{_fmt(dirs[np.argmax(dirs[:, 2])])}"
        )
    return _far_warning(L, norm, dirs, asset_id)


def _far_warning(L: np.ndarray, norm: float, dirs: np.ndarray, asset_id: str) -> str | None:
    """The warning line for a light beyond FAR_ANGLE_DEG of every captured direction, else None."""
    far = _far_from_captured(L / norm, dirs)
    if far is None:
        return None
    return f"--light {_fmt(L)} is {far:.0f} degrees from every captured light of {asset_id}: " \
           "the render extrapolates the fit"


def _far_from_captured(direction: np.ndarray, dirs: np.ndarray) -> float | None:
    """The angle (degrees) to the nearest captured direction if above FAR_ANGLE_DEG, else None."""
    if dirs.size == 0:
        return None
    unit = dirs / np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    angle = float(np.degrees(np.arccos(np.clip(np.max(unit @ direction), -1.0, 1.0))))
    return angle if angle > FAR_ANGLE_DEG else None
