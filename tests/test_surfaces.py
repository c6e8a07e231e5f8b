"""Tests for pointd.core.surfaces: ray-surface hits, workspace surfaces and switching."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from pointd.core.geometry import angle_between, elevation, unit
from pointd.core.pointing import Ray
from pointd.core.surfaces import (
    Cylinder,
    GroundPlane,
    HeightMap,
    HorizontalPlane,
    Sphere,
    Surface,
    VerticalPlane,
    WorkspaceSwitcher,
    make_surface,
)

coord = st.floats(-5, 5, allow_nan=False)
points = st.tuples(coord, coord, st.floats(0, 4)).map(np.array)
directions = (
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))
    .filter(lambda v: np.linalg.norm(v) > 1e-2)
    .map(lambda v: unit(np.array(v)))
)
eyes_st = st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(1.2, 2.0)).map(np.array)
kinds = st.sampled_from(["cylinder", "hplane", "sphere", "vplane"])


def residual(surface, p):
    """Signed distance-like residual of p from the surface equation."""
    if isinstance(surface, HorizontalPlane):
        return p[2] - surface.height
    if isinstance(surface, Cylinder):
        return math.hypot(*(p[:2] - surface.axis_point[:2])) - surface.radius
    if isinstance(surface, Sphere):
        return np.linalg.norm(p - surface.center) - surface.radius
    if isinstance(surface, VerticalPlane):
        return float((p - surface.point) @ surface.normal)
    raise AssertionError(surface)


def on_ray(ray, p):
    v = p - ray.origin
    return np.linalg.norm(v) > 0 and angle_between(v, ray.direction) < 1e-6


@given(kinds, eyes_st, points)
def test_workspace_passes_through_robot(kind, eyes, robot):
    assume(math.hypot(*(robot[:2] - eyes[:2])) > 0.05)
    s = make_surface(kind, eyes, robot)
    assert isinstance(s, Surface)
    assert s.kind == kind
    assert abs(residual(s, robot)) < 1e-9
    # Pointing from the eyes straight at the robot hits the robot.
    d = robot - eyes
    assume(np.linalg.norm(d) > 0.05)
    if kind == "hplane":
        assume(abs(d[2]) > 1e-3)
    hit = s.intersect(Ray(eyes, unit(d)))
    assert hit is not None
    np.testing.assert_allclose(hit, robot, atol=1e-6)


@settings(max_examples=200)
@given(kinds, eyes_st, points, points, directions)
def test_hits_lie_on_ray_and_surface(kind, eyes, robot, origin, direction):
    assume(math.hypot(*(robot[:2] - eyes[:2])) > 0.05)
    s = make_surface(kind, eyes, robot)
    ray = Ray(origin, direction)
    hit = s.intersect(ray)
    if hit is None:
        return
    assert np.all(np.isfinite(hit))
    assert on_ray(ray, hit)
    assert abs(residual(s, hit)) < 1e-6
    # The same ray reversed must not find this point (it lies behind it).
    back = s.intersect(Ray(origin, -direction))
    if back is not None:
        assert np.linalg.norm(back - hit) > 1e-6


@given(eyes_st, points)
def test_rays_from_eyes_always_hit_closed_surfaces(eyes, robot):
    assume(math.hypot(*(robot[:2] - eyes[:2])) > 0.05)
    cyl = make_surface("cylinder", eyes, robot)
    sph = make_surface("sphere", eyes, robot)
    for d in ([1, 0, 0.3], [0, -1, -0.5], [-1, 1, 0]):
        ray = Ray(eyes, unit(np.array(d, dtype=float)))
        for s in (cyl, sph):
            hit = s.intersect(ray)
            assert hit is not None and on_ray(ray, hit)


def test_backwards_and_parallel_rays_have_no_hit():
    eyes = np.array([0.0, 0.0, 1.7])
    up = Ray(eyes, np.array([0.0, 0.0, 1.0]))
    level = Ray(eyes, np.array([1.0, 0.0, 0.0]))
    assert GroundPlane().intersect(up) is None  # ground is behind
    assert GroundPlane().intersect(level) is None  # parallel
    assert HorizontalPlane(1.7).intersect(level) is None  # in-plane counts as parallel
    assert Cylinder(eyes, 2.0).intersect(up) is None  # along the axis
    vp = make_surface("vplane", eyes, [2.0, 0.0, 1.0])
    assert vp.intersect(Ray(eyes, np.array([0.0, 1.0, 0.0]))) is None  # parallel
    assert vp.intersect(Ray(eyes, np.array([-1.0, 0.0, 0.0]))) is None  # behind
    # A sphere in front of the ray, seen from outside, gives the near hit.
    hit = Sphere(np.array([5.0, 0, 1.7]), 1.0).intersect(level)
    np.testing.assert_allclose(hit, [4.0, 0, 1.7])
    assert Sphere(np.array([-5.0, 0, 1.7]), 1.0).intersect(level) is None


def test_ground_plane_hit_matches_thesis_geometry():
    eyes = np.array([0.0, 0.0, 1.7])
    ray = Ray(eyes, unit(np.array([1.7, 0.0, -1.7])))
    np.testing.assert_allclose(GroundPlane().intersect(ray), [1.7, 0, 0], atol=1e-12)
    assert GroundPlane().kind == "ground"


def test_make_surface_rejects_degenerate_and_unknown():
    eyes = [0, 0, 1.7]
    for kind in ("cylinder", "vplane"):
        with pytest.raises(ValueError, match="axis"):
            make_surface(kind, eyes, [0, 0, 3.0])
    with pytest.raises(ValueError):
        make_surface("sphere", eyes, eyes)
    with pytest.raises(ValueError, match="unknown"):
        make_surface("torus", eyes, [1, 0, 1])
    with pytest.raises(ValueError):
        make_surface("hplane", eyes, [1, math.nan, 1])


# --- height map -----------------------------------------------------------------

grids = st.integers(2, 7).flatmap(
    lambda n: st.lists(st.floats(0, 1.5), min_size=n * n, max_size=n * n).map(
        lambda v: np.array(v).reshape(int(math.isqrt(len(v))), -1)
    )
)


def brute_first_crossing(hm, ray, s_max=40.0, n=20000):
    """First sampled distance where the ray goes from above to on/below the map."""
    prev = None
    for s in np.linspace(0, s_max, n):
        p = ray.at(s)
        h = hm.height_at(p[0], p[1])
        f = None if h is None else p[2] - h
        if f is not None and prev is not None and prev > 0 >= f:
            return s
        prev = f
    return None


@settings(max_examples=40, deadline=None)
@given(grids, st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, -0.05))
def test_heightmap_hit_on_ray_surface_and_nearest(heights, dx, dy, dz):
    hm = HeightMap(heights, origin=(0.5, -1.0), spacing=0.5)
    ray = Ray(np.array([0.0, 0.0, 1.7]), unit(np.array([dx, dy, dz])))
    hit = hm.intersect(ray)
    brute = brute_first_crossing(hm, ray)
    if hit is None:
        # Brute force may only find grazing contacts the exact solver ignores.
        assert brute is None or abs(ray.at(brute)[2] - hm.height_at(*ray.at(brute)[:2])) < 2e-3
        return
    assert on_ray(ray, hit)
    assert abs(hit[2] - hm.height_at(hit[0], hit[1])) < 1e-6
    s_hit = float(np.linalg.norm(hit - ray.origin))
    # No crossing before the reported hit (up to the brute-force step; sampling may
    # step over a grazing touch, so brute force finding nothing is allowed).
    assert brute is None or brute >= s_hit - 2e-3


def test_flat_heightmap_equals_ground_plane():
    hm = HeightMap(np.zeros((11, 11)), origin=(-5, -5), spacing=1.0)
    ray = Ray(np.array([0.0, 0.0, 1.7]), unit(np.array([1.0, 0.5, -0.8])))
    np.testing.assert_allclose(hm.intersect(ray), GroundPlane().intersect(ray), atol=1e-9)
    straight_down = Ray(np.array([1.2, 0.3, 1.7]), np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(hm.intersect(straight_down), [1.2, 0.3, 0.0], atol=1e-12)
    assert hm.intersect(Ray(np.array([0.0, 0, 1.7]), np.array([0.0, 0, 1.0]))) is None
    assert hm.intersect(Ray(np.array([20.0, 0, 1.7]), np.array([0.0, 0, -1.0]))) is None


def test_heightmap_returns_nearest_of_several_hits():
    # A wall (1 m high) at x in [2, 2.5], flat ground elsewhere.
    h = np.zeros((11, 3))
    h[4:6, :] = 1.0
    hm = HeightMap(h, origin=(0.0, -1.0), spacing=(0.5, 1.0))
    ray = Ray(np.array([0.0, 0.0, 1.7]), unit(np.array([1.0, 0.0, -0.4])))
    hit = hm.intersect(ray)
    assert hit is not None
    # The ramp up to the wall at x = 4.7 / 2.4, not the ground behind it at x = 4.25.
    np.testing.assert_allclose(hit, [4.7 / 2.4, 0.0, 1.7 - 0.4 * 4.7 / 2.4], atol=1e-9)
    assert GroundPlane().intersect(ray)[0] == pytest.approx(4.25)


def test_heightmap_validation():
    with pytest.raises(ValueError):
        HeightMap(np.zeros(5))
    with pytest.raises(ValueError):
        HeightMap(np.full((3, 3), math.nan))
    with pytest.raises(ValueError):
        HeightMap(np.zeros((3, 3)), spacing=0.0)


# --- workspace switching --------------------------------------------------------

EYES = np.array([0.0, 0.0, 1.7])


def test_switcher_starts_on_primary_and_targets_after_anchor():
    sw = WorkspaceSwitcher(EYES)
    assert sw.active == "cylinder"
    ray = Ray(EYES, unit(np.array([1.0, 0, 0.2])))
    assert sw.target(ray) is None  # not anchored yet
    sw.anchor([2.0, 0.0, 1.0])
    hit = sw.target(ray)
    assert hit is not None and math.isclose(math.hypot(hit[0], hit[1]), 2.0)


@given(st.floats(-89, 89), st.floats(0.5, 5), st.floats(-math.pi, math.pi))
def test_switch_refused_exactly_inside_band(elev_deg, dist, az):
    robot = EYES + dist * np.array(
        [
            math.cos(az) * math.cos(math.radians(elev_deg)),
            math.sin(az) * math.cos(math.radians(elev_deg)),
            math.sin(math.radians(elev_deg)),
        ]
    )
    assume(abs(abs(elevation(EYES, robot)) - math.radians(5)) > 1e-6)
    sw = WorkspaceSwitcher(EYES, unsafe_band_deg=5.0)
    sw.anchor(robot)
    res = sw.set_trigger(True, robot)
    if abs(elev_deg) < 5.0:
        assert not res.accepted and res.reason and sw.active == "cylinder"
        assert res.kind == "cylinder"
    else:
        assert res.accepted and res.reason is None and sw.active == "hplane"
        assert sw.surface.height == pytest.approx(robot[2])
    # Release always returns to the primary at once, re-anchored through the robot.
    moved = robot + np.array([0.3, -0.2, 0.1])
    rel = sw.set_trigger(False, moved)
    assert rel.accepted and sw.active == "cylinder"
    assert sw.surface.radius == pytest.approx(math.hypot(*(moved[:2] - EYES[:2])))


def test_switch_reanchors_through_current_robot():
    sw = WorkspaceSwitcher(EYES)
    sw.anchor([2.0, 0.0, 0.5])
    res = sw.set_trigger(True, [2.5, 1.0, 0.6])
    assert res.accepted and res.kind == "hplane"
    ray = Ray(EYES, unit(np.array([1.0, 0.0, -0.5])))
    assert sw.target(ray)[2] == pytest.approx(0.6)


def test_switcher_configurable_band_and_validation():
    robot = EYES + np.array([3.0, 0.0, -0.35])  # about -6.7 deg
    assert WorkspaceSwitcher(EYES, unsafe_band_deg=5).set_trigger(True, robot).accepted
    assert not WorkspaceSwitcher(EYES, unsafe_band_deg=10).set_trigger(True, robot).accepted
    with pytest.raises(ValueError):
        WorkspaceSwitcher(EYES, primary="torus")
    with pytest.raises(ValueError):
        WorkspaceSwitcher(EYES, unsafe_band_deg=-1)


def test_release_over_head_still_leaves_secondary():
    sw = WorkspaceSwitcher(EYES)
    sw.anchor([2.0, 0.0, 0.5])
    assert sw.set_trigger(True, [2.0, 0.0, 0.5]).accepted
    res = sw.set_trigger(False, [0.0, 0.0, 3.0])  # cylinder undefined right above the eyes
    assert res.accepted and sw.active == "cylinder" and res.reason
    assert sw.target(Ray(EYES, np.array([1.0, 0, 0]))) is None
