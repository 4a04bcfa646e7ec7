"""Hand-computed cases for sp_jax.geometry: projection, directions, boxes, cone / between / free-space rules."""

import numpy as np
import pytest

from sp_jax import geometry as g

K = (500.0, 400.0, 320.0, 240.0)


def test_backproject_formula_and_project_inverse():
    xy = np.array([[320.0, 240.0], [820.0, 40.0]])
    z = np.array([2.0, 1.0])
    xyz = g.backproject(xy, z, K)
    # X = (x - cx) Z / fx, Y = (y - cy) Z / fy.
    np.testing.assert_allclose(xyz, [[0.0, 0.0, 2.0], [1.0, -0.5, 1.0]])
    np.testing.assert_allclose(g.project(xyz, K), xy)


def test_project_rejects_points_behind_camera_and_bad_intrinsics():
    with pytest.raises(ValueError, match="rows \\[1\\]"):
        g.project(np.array([[0, 0, 1.0], [0, 0, -1.0]]), K)
    with pytest.raises(ValueError, match="fx, fy > 0"):
        g.backproject(np.zeros((1, 2)), np.ones(1), (0.0, 1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="4 values|got 3"):
        g.check_intrinsics((1.0, 1.0, 1.0))


def test_in_frustum():
    pts = np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 1.0], [-0.64, -0.6, 1.0]])  # centre, behind, x=820, (0, 0)
    assert g.in_frustum(pts, K, (640, 480)).tolist() == [True, False, False, True]


def test_lift_mask_skips_invalid_depth():
    mask = np.zeros((4, 5), bool)
    mask[1, 2] = mask[3, 4] = True
    depth = np.zeros((4, 5), np.uint16)
    depth[1, 2] = 1500
    pts = g.lift_mask(mask, depth, (1.0, 1.0, 0.0, 0.0))
    np.testing.assert_allclose(pts, [[2 * 1.5, 1 * 1.5, 1.5]])


def test_directions_are_26_unit_vectors_with_words():
    assert g.DIRECTIONS.shape == (26, 3)
    np.testing.assert_allclose(np.linalg.norm(g.DIRECTIONS, axis=1), 1.0)
    assert len({tuple(np.sign(d)) for d in g.DIRECTIONS}) == 26
    assert len({g.direction_words(d) for d in g.DIRECTIONS}) == 26
    assert g.direction_words([-1, 0, 0]) == "left"
    assert g.direction_words([0, -1, 0]) == "above"
    assert g.direction_words([0, 0, -1]) == "in front of"
    assert g.direction_words([1, 1, 0]) == "right and below"
    assert g.direction_words([1, -1, 1]) == "right, above and behind"
    with pytest.raises(ValueError):
        g.direction_words([0, 0, 0])


def test_box_properties_and_contains():
    box = g.Box(np.array([0.0, 0.0, 1.0]), np.array([0.2, 0.4, 1.4]))
    np.testing.assert_allclose(box.center, [0.1, 0.2, 1.2])
    np.testing.assert_allclose(box.size, [0.2, 0.4, 0.4])
    assert box.body_length == pytest.approx(0.3)  # half of sqrt(0.04 + 0.16 + 0.16) = 0.6
    pts = np.array([[0.1, 0.2, 1.2], [0.2, 0.4, 1.4], [0.21, 0.2, 1.2]])
    assert box.contains(pts).tolist() == [True, True, False]
    assert box.inflate(0.02).contains(pts).tolist() == [True, True, True]
    with pytest.raises(ValueError, match="lo <= hi"):
        g.Box(np.ones(3), np.zeros(3))


def test_proxy_box_trims_outliers():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, size=(1000, 3))
    pts[0] = [50.0, -50.0, 50.0]  # a single flying pixel must not stretch the box
    box = g.proxy_box(pts)
    assert np.all(box.lo > 0.0) and np.all(box.hi < 1.0)
    np.testing.assert_allclose(box.lo, np.percentile(pts, 2, axis=0))
    with pytest.raises(ValueError, match="at least one point"):
        g.proxy_box(np.zeros((0, 3)))


def _at_angle(deg: float) -> np.ndarray:
    return np.array([np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg)), 0.0])


def test_cone_boundary_inside_outside():
    anchor, d = np.array([0.1, 0.2, 1.0]), np.array([1.0, 0.0, 0.0])
    pts = anchor + 0.3 * np.stack([_at_angle(30.0), _at_angle(29.9), _at_angle(30.1), _at_angle(-29.9), -_at_angle(0)])
    assert g.in_cone(pts, anchor, d).tolist() == [True, True, False, True, False]
    # Exactly on a 45° diagonal direction's boundary (not axis-aligned), and the anchor itself.
    d2 = np.array([1.0, -1.0, 0.0])
    on = anchor + np.array([np.cos(np.deg2rad(-15.0)), np.sin(np.deg2rad(-15.0)), 0.0])  # 30° from -45°
    assert g.in_cone(np.stack([on, anchor]), anchor, d2).tolist() == [True, False]


def test_between_fractions_and_distance():
    a, b = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 1.0])
    along = [a + t * (b - a) for t in (0.05, 0.10, 0.50, 0.90, 0.95)]
    assert g.in_between(np.stack(along), a, b).tolist() == [False, True, True, True, False]
    off = [a + 0.5 * (b - a) + np.array([0.0, 0.0, dz]) for dz in (0.09, 0.10, 0.11, -0.09)]
    assert g.in_between(np.stack(off), a, b).tolist() == [True, True, False, True]
    t, dist = g.segment_coords(np.array([[0.5, 0.3, 1.0]]), a, b)
    np.testing.assert_allclose([t[0], dist[0]], [0.5, 0.3])


def test_free_space_inflation_and_referenced_objects():
    box_a = g.Box(np.array([0.0, 0.0, 1.0]), np.array([0.1, 0.1, 1.1]))
    box_b = g.Box(np.array([0.5, 0.0, 1.0]), np.array([0.6, 0.1, 1.1]))
    p = np.array(
        [
            [0.115, 0.05, 1.05],  # 1.5 cm right of A: inside A's inflated box
            [0.615, 0.05, 1.05],  # 1.5 cm right of B
            [0.3, 0.05, 1.05],  # far from both
            [0.05, 0.05, 1.05],  # inside A proper
        ]
    )
    # Nothing referenced: both boxes inflated by 2 cm.
    assert g.is_free(p, [box_a, box_b]).tolist() == [False, False, True, False]
    # A referenced: only A's un-inflated box counts, B (not referenced) still inflated.
    assert g.is_free(p, [box_a, box_b], referenced={0}).tolist() == [True, False, True, False]
    # Inflation off.
    assert g.is_free(p, [box_a, box_b], margin_m=0.0).tolist() == [True, True, True, False]
