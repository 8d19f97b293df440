"""paintlight.sphere: circle fits, the mirror relation, highlights and near-light triangulation."""

from __future__ import annotations

import numpy as np
import pytest

from paintlight import sphere as sph
from paintlight.synth import dome_directions, render_sphere


def _angle_deg(a, b):
    a = np.asarray(a, float) / np.linalg.norm(a, axis=-1, keepdims=True)
    b = np.asarray(b, float) / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


def _scene(lights, circle=(60.3, 58.7, 40.0), hw=(130, 140), kd=0.015, ks=4.0, n=600.0, bg=0.3):
    """A grey background with a glossy black sphere, lit by each light: (K, H, W) linear, clipped."""
    shading, cover, (r0, c0) = render_sphere(lights, "directions", circle, hw, kd=kd, ks=ks, shininess=n)
    img = np.full((len(lights), *hw), bg, np.float32)
    h, w = cover.shape
    img[:, r0 : r0 + h, c0 : c0 + w] = bg * (1 - cover) + cover * shading
    return np.clip(img, 0, 1)


def test_fit_circle_recovers_a_noisy_circle():
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 2 * np.pi, 400)
    x = 31.7 + 52.3 * np.cos(t) + rng.normal(0, 0.2, t.size)
    y = -8.2 + 52.3 * np.sin(t) + rng.normal(0, 0.2, t.size)
    c, res = sph.fit_circle(x, y)
    assert abs(c.x - 31.7) < 0.05 and abs(c.y + 8.2) < 0.05 and abs(c.r - 52.3) < 0.05
    assert 0.15 < np.std(res) < 0.25


def test_mirror_direction_inverts_the_half_vector():
    L = dome_directions(30, 80.0, 3)
    N = (L + [0, 0, 1]) / np.linalg.norm(L + [0, 0, 1], axis=1, keepdims=True)
    back = sph.mirror_direction(N)
    assert np.max(_angle_deg(back, L)) < 1e-6
    assert np.allclose(np.linalg.norm(back, axis=1), 1.0)


def test_refine_circle_is_sub_pixel_from_a_rough_start():
    img = _scene(dome_directions(9, 70.0, 2))
    med = np.median(img, axis=0)
    c = sph.refine_circle(med, sph.Circle(63.0, 56.0, 37.0))
    assert abs(c.x - 60.3) < 0.05 and abs(c.y - 58.7) < 0.05 and abs(c.r - 40.0) < 0.05


def test_locate_highlight_gives_the_light_direction():
    L = dome_directions(24, 75.0, 3)
    img = _scene(L)
    circle = sph.Circle(60.3, 58.7, 40.0)
    hs = [sph.locate_highlight(img[k], circle) for k in range(len(L))]
    assert all(h.status == "ok" for h in hs), [h.detail for h in hs if not h.ok]
    err = _angle_deg(np.array([h.direction for h in hs]), L)
    assert np.max(err) < 0.15
    # the image position is the normal's projection: x = cx + r N_x
    h0 = hs[0]
    assert abs(h0.x - (circle.x + circle.r * h0.normal[0])) < 1e-9
    assert all(0.5 < h.confidence <= 1 for h in hs)


def test_locate_highlight_flags_missing_doubled_and_saturated():
    circle = sph.Circle(60.3, 58.7, 40.0)
    L = dome_directions(12, 60.0, 2)
    missing = _scene(L[:1], ks=0.0)[0]
    h = sph.locate_highlight(missing, circle)
    assert h.status == "missing" and not np.isfinite(h.x) and h.confidence == 0.0

    doubled = np.maximum(_scene(L[:1])[0], _scene(L[6:7])[0])
    h = sph.locate_highlight(doubled, circle)
    assert h.status == "doubled" and "second" in h.detail

    # a broad, strong lobe clips over a large part of the sphere
    blob = _scene(L[:1], ks=40.0, n=20.0)[0]
    h = sph.locate_highlight(blob, circle)
    assert h.status == "saturated" and "%" in h.detail


def test_find_dark_discs_and_the_frame_edge():
    L = dome_directions(9, 70.0, 2)
    med = np.median(_scene(L, circle=(70.4, 64.9, 38.0), hw=(140, 150)), axis=0)
    found = sph.find_dark_discs(med, min_radius=10)
    assert len(found) == 1
    c = found[0]
    assert abs(c.circle.x - 70.4) < 1 and abs(c.circle.y - 64.9) < 1 and abs(c.circle.r - 38) < 1
    assert not c.touches_edge and c.inliers > 0.9 and c.arc_deg == 360

    cut = np.median(_scene(L, circle=(30.0, 64.9, 38.0), hw=(140, 150)), axis=0)
    found = sph.find_dark_discs(cut, min_radius=10)
    assert len(found) == 1 and found[0].touches_edge
    assert abs(found[0].circle.x - 30.0) < 1.5 and abs(found[0].circle.r - 38) < 1.5

    assert sph.find_dark_discs(np.full((80, 90), 0.4), min_radius=10) == []


def test_triangulate_lights_meets_the_rays():
    rng = np.random.default_rng(1)
    X = rng.uniform([-300, -300, 400], [300, 300, 900], (7, 3))
    P = np.stack([rng.uniform(-200, 200, (7, 3)), rng.uniform(-200, 200, (7, 3))])
    d = X[None] - P
    got, miss = sph.triangulate_lights(P, d / np.linalg.norm(d, axis=-1, keepdims=True))
    assert np.allclose(got, X, atol=1e-6) and np.all(miss < 1e-6)
    # rays that miss each other by a known amount: shift one sphere's points 10 mm across its ray
    side = np.cross(d[0], [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side, axis=-1, keepdims=True)
    _, miss = sph.triangulate_lights(P + np.stack([10 * side, 0 * side]), d)
    # the rays now pass up to 10 mm apart; the least-squares point sits half way, so each ray's
    # distance (their RMS) is at most 5 mm and above zero
    assert np.all(miss > 0.1) and np.all(miss <= 5.0 + 1e-9)
    # parallel rays cannot place a light
    with pytest.raises(ValueError, match="parallel"):
        sph.triangulate_lights(P, np.broadcast_to([0.0, 0.0, 1.0], P.shape))


def test_highlight_point_on_a_resting_sphere():
    c = sph.Circle(99.5, 49.5, 20.0)  # image 200 x 100 px of a 400 x 200 mm painting: centre pixel
    p = sph.highlight_point_mm(c, (0.0, 0.0, 1.0), 100, 200, 400.0, 200.0)
    # radius 40 mm, resting on the plane: the top of the sphere is at z = 80 mm
    assert np.allclose(p, [0.0, 0.0, 80.0])
