"""The synthetic scene helpers of the kernel tests render what they promise."""

from __future__ import annotations

import numpy as np

from tests.scenes import arc_lights, random_truth, render_capture


def test_scene_helpers_render_what_they_promise():
    L = arc_lights()
    assert L.shape == (43, 3) and np.allclose(np.linalg.norm(L, axis=1), 1, atol=1e-6)
    assert np.allclose(np.degrees(np.arcsin(L[1, 0]) - np.arcsin(L[0, 0])), 2.5, atol=1e-3)
    t = random_truth(50)
    stack, sat, clean = render_capture(t, L, noise=0.0)
    assert stack.shape == (50, 43, 3) and stack.dtype == np.float32
    assert np.array_equal(sat, clean >= 1.0)
    assert stack.max() <= 1.0
