"""Procedural scenes: exact depth against independent analytic ray intersections, masks vs depth edges, determinism."""

import numpy as np
import pytest

from sp_jax.data_engine import scenes

SIZE = (64, 80)  # H, W


def _ray(scene: scenes.Scene, row: int, col: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre and world ray of a pixel centre, scaled so the ray parameter is the camera depth."""
    fx, fy, cx, cy = scene.intrinsics
    rot, o = scene.cam_to_world[:3, :3], scene.cam_to_world[:3, 3]
    return o, rot @ np.array([(col - cx) / fx, (row - cy) / fy, 1.0])


def _box_t(o, d, lo, hi) -> float:
    """Scalar slab test, written independently of the renderer."""
    t_near, t_far = -np.inf, np.inf
    for i in range(3):
        if d[i] == 0:
            if not lo[i] <= o[i] <= hi[i]:
                return np.inf
            continue
        a, b = sorted(((lo[i] - o[i]) / d[i], (hi[i] - o[i]) / d[i]))
        t_near, t_far = max(t_near, a), min(t_far, b)
    return t_near if 0 < t_near <= t_far else np.inf


def _object_t(o, d, prim: scenes.Primitive) -> float:
    c = prim.center
    if prim.shape == "box":
        cs, sn = np.cos(prim.yaw), np.sin(prim.yaw)
        to_local = np.array([[cs, sn, 0], [-sn, cs, 0], [0, 0, 1]])
        half = np.array(prim.half)
        return _box_t(to_local @ (o - c), to_local @ d, -half, half)
    if prim.shape == "ball":  # |o + t d - c| = r, smaller root
        oc, r = o - c, prim.half[0]
        a, b, cc = d @ d, 2 * d @ oc, oc @ oc - r * r
        disc = b * b - 4 * a * cc
        return (-b - np.sqrt(disc)) / (2 * a) if disc >= 0 else np.inf
    r, top = prim.half[0], 2 * prim.half[2]  # cylinder: the nearer of the side and the top cap
    best = np.inf
    t_cap = (top - o[2]) / d[2]
    p = o + t_cap * d
    if t_cap > 0 and np.hypot(p[0] - c[0], p[1] - c[1]) <= r:
        best = t_cap
    oo, dd = o[:2] - c[:2], d[:2]
    a, b, cc = dd @ dd, 2 * dd @ oo, oo @ oo - r * r
    if b * b - 4 * a * cc >= 0:
        t = (-b - np.sqrt(b * b - 4 * a * cc)) / (2 * a)
        if t > 0 and 0 <= o[2] + t * d[2] <= top:
            best = min(best, t)
    return best


@pytest.fixture(scope="module")
def scene_list() -> list[scenes.Scene]:
    return [scenes.make_scene(seed, SIZE) for seed in range(6)]


def test_depth_is_the_analytic_ray_distance(scene_list):
    rng = np.random.default_rng(0)
    checked = {"table": 0, "object": 0}
    for scene in scene_list:
        for row, col in zip(rng.integers(0, SIZE[0], 150), rng.integers(0, SIZE[1], 150), strict=True):
            o, d = _ray(scene, row, col)
            k = scene.object_id[row, col]
            if scene.table[row, col]:  # ray-plane: the table top is z = 0
                t, kind = -o[2] / d[2], "table"
            elif k != scenes.NO_OBJECT:
                t, kind = _object_t(o, d, scene.objects[k]), "object"
            else:
                continue
            assert scene.depth_mm[row, col] == np.rint(t * 1000), (scene.seed, row, col, kind)
            checked[kind] += 1
        # Every object pixel's own primitive is hit no farther than the rendered depth says (nearest hit wins).
        for k, prim in enumerate(scene.objects):
            rows, cols = np.nonzero(scene.mask(k))
            for row, col in list(zip(rows, cols, strict=True))[:5]:
                o, d = _ray(scene, row, col)
                assert np.rint(_object_t(o, d, prim) * 1000) == scene.depth_mm[row, col]
    assert checked["table"] > 100 and checked["object"] > 10


def test_object_pixels_are_nearer_than_the_table_behind_them(scene_list):
    for scene in scene_list:
        on_obj = scene.object_id != scenes.NO_OBJECT
        rows, cols = np.nonzero(on_obj)
        for row, col in zip(rows[::7], cols[::7], strict=True):
            o, d = _ray(scene, row, col)
            if d[2] < 0:  # the table plane behind the object is farther away than the object surface
                assert scene.depth_mm[row, col] <= np.rint(-o[2] / d[2] * 1000)


def _neighbour_pairs(a: np.ndarray):
    """(first, second) of every horizontally and vertically adjacent pixel pair, flattened."""
    return np.concatenate([a[:, :-1].ravel(), a[:-1].ravel()]), np.concatenate([a[:, 1:].ravel(), a[1:].ravel()])


def test_depth_edges_lie_on_mask_boundaries(scene_list):
    """Within one surface depth changes no more than the surface allows; every object stands out from what it
    occludes by a depth step along its mask boundary."""
    for scene in scene_list:
        label = np.where(scene.table, -2, scene.object_id).astype(np.int32)
        la, lb = _neighbour_pairs(label)
        za, zb = (z.astype(np.float64) / 1000 for z in _neighbour_pairs(scene.depth_mm))
        step = np.abs(za - zb)
        same_table = (la == -2) & (lb == -2)
        assert step[same_table].max() < 0.05, scene.seed  # the table top is a plane seen from above
        for k, prim in enumerate(scene.objects):
            inside = (la == k) & (lb == k)
            if inside.any():  # a convex primitive: no jump larger than its bounding diameter
                assert step[inside].max() <= 2 * np.linalg.norm(prim.half), (scene.seed, k)
            border = (la == k) != (lb == k)
            if border.sum() >= 8:
                assert step[border].max() > 0.02, (scene.seed, k)  # its silhouette against the farther table


def test_masks_match_the_scene_and_captions(scene_list):
    for scene in scene_list:
        assert scene.rgb.shape == (*SIZE, 3) and scene.rgb.dtype == np.uint8
        assert scene.depth_mm.dtype == np.uint16 and (scene.depth_mm[scene.object_id >= 0] > 0).all()
        assert not (scene.table & (scene.object_id >= 0)).any()
        assert ((scene.part >= 0) == (scene.object_id >= 0)).all()
        captions = [p.caption for p in scene.objects]
        assert len({p.color for p in scene.objects}) == len(captions) >= 1
        assert all(c.split()[0] in ("small", "medium", "large") and c.split()[-1] in scenes.SHAPES for c in captions)


def test_same_seed_same_scene_other_seed_other_scene():
    a, b, c = scenes.make_scene(3, SIZE), scenes.make_scene(3, SIZE), scenes.make_scene(4, SIZE)
    for field in ("rgb", "depth_mm", "object_id", "part", "cam_to_world"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert a.objects == b.objects and a.intrinsics == b.intrinsics
    assert not np.array_equal(a.depth_mm, c.depth_mm)


def test_tiny_sizes_are_refused():
    with pytest.raises(ValueError, match="at least 8x8"):
        scenes.make_scene(0, (4, 64))
