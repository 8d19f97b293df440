import numpy as np
import pytest

from paintlight import geometry
from paintlight.errors import InputError
from tests.scenes import arc_lights, dome_lights


def test_pixel_positions_centre_and_corners():
    xy = geometry.pixel_positions_mm(np.array([0, 1, 1]), np.array([0, 0, 3]), 2, 4, 400.0, 200.0)
    # pixel (row 0, col 0) centre is at x = -150 mm (of -200..200), y = +50 mm (of -100..100)
    assert xy.dtype == np.float64 and xy.shape == (3, 2)
    np.testing.assert_allclose(xy, [[-150, 50], [-150, -50], [150, -50]])


def test_pixel_positions_grid_from_slices_is_row_major():
    xy = geometry.pixel_positions_mm(slice(0, 2), range(1, 4), 2, 4, 4.0, 2.0)
    assert xy.shape == (6, 2)
    np.testing.assert_allclose(xy[:3, 1], 0.5)
    np.testing.assert_allclose(xy[:3, 0], [-0.5, 0.5, 1.5])
    grid = geometry.pixel_positions_mm(np.arange(2)[:, None], np.arange(1, 4)[None, :], 2, 4, 4.0, 2.0)
    np.testing.assert_allclose(grid, xy)


def test_light_directions_from_positions_follow_eq1():
    lights = np.array([[0.0, 0.0, 1000.0], [500.0, 0.0, 500.0]])
    xy = np.array([[0.0, 0.0], [100.0, -50.0]])
    L = geometry.light_directions(lights, "positions", xy)
    assert L.shape == (2, 2, 3) and L.dtype == np.float32
    v = np.array([0.0 - 100.0, 0.0 + 50.0, 1000.0])
    np.testing.assert_allclose(L[1, 0], v / np.linalg.norm(v), rtol=1e-6)
    np.testing.assert_allclose(L[0, 1], np.array([1, 0, 1]) / np.sqrt(2), rtol=1e-6)
    nominal = geometry.light_directions(lights, "positions")
    np.testing.assert_allclose(nominal, L[0], rtol=1e-6)


def test_light_directions_normalise_and_reject_bad_input():
    L = geometry.light_directions([[0, 0, 2.0], [3.0, 0, 4.0]], "directions")
    np.testing.assert_allclose(L, [[0, 0, 1], [0.6, 0, 0.8]], rtol=1e-6)
    with pytest.raises(InputError, match="zero"):
        geometry.light_directions([[0, 0, 0.0]], "directions")
    with pytest.raises(InputError, match="light_kind"):
        geometry.light_directions([[0, 0, 1.0]], "spots")
    with pytest.raises(InputError, match=r"\(K, 3\)"):
        geometry.light_directions([0, 0, 1.0], "directions")


def test_view_directions():
    np.testing.assert_allclose(geometry.view_directions(None), [0, 0, 1])
    V = geometry.view_directions([0, 0, 1000.0], np.array([[0.0, 0.0], [1000.0, 0.0]]))
    np.testing.assert_allclose(V[1], np.array([-1, 0, 1]) / np.sqrt(2), rtol=1e-6)
    with pytest.raises(InputError, match="z > 0"):
        geometry.view_directions([0, 0, -5.0])


def test_rig_kind_and_arc_axis():
    arc = arc_lights()
    assert geometry.rig_kind(arc) == "arc"
    np.testing.assert_allclose(geometry.arc_axis(arc), [1, 0], atol=1e-9)
    rot = np.radians(30)
    R = np.array([[np.cos(rot), -np.sin(rot), 0], [np.sin(rot), np.cos(rot), 0], [0, 0, 1]])
    tilted_arc = arc @ R.T
    assert geometry.rig_kind(tilted_arc) == "arc"
    np.testing.assert_allclose(geometry.arc_axis(tilted_arc), [np.cos(rot), np.sin(rot)], atol=1e-6)
    assert geometry.rig_kind(dome_lights()) == "dome"
    # per-pixel directions of an arc of positions are still an arc on average
    pos = arc * 1000.0
    xy = geometry.pixel_positions_mm(slice(0, 4), slice(0, 4), 4, 4, 300.0, 300.0)
    assert geometry.rig_kind(geometry.light_directions(pos, "positions", xy)) == "arc"


def test_per_pixel_directions_in_float32_match_float64_and_refuse_a_light_on_the_plane():
    rng = np.random.default_rng(3)
    lights = rng.uniform(-800, 800, size=(40, 3)) + [0, 0, 900.0]
    xy = geometry.pixel_positions_mm(slice(0, 64), slice(0, 48), 64, 48, 600.0, 800.0)
    L = geometry.light_directions(lights, "positions", xy)
    d = lights[None] - np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)[:, None]
    np.testing.assert_allclose(L, d / np.linalg.norm(d, axis=-1, keepdims=True), atol=5e-7)
    V = geometry.view_directions([30.0, -20.0, 1500.0], xy)
    v = np.array([30.0, -20.0, 1500.0]) - np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)
    np.testing.assert_allclose(V, v / np.linalg.norm(v, axis=1, keepdims=True), atol=5e-7)
    assert L.flags.c_contiguous and V.flags.c_contiguous and L.dtype == V.dtype == np.float32
    # a light at a pixel's own position on the painting has no direction
    with pytest.raises(InputError, match=r"zero or non-finite vector at index \[1, 2\]"):
        geometry.light_directions([[0, 0, 500.0], [0, 0, 400.0], [5.0, 5.0, 0.0]], "positions",
                                  np.array([[0.0, 0.0], [5.0, 5.0]]))
