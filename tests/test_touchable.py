"""Touchable QA: every target lies in its valid mask at the scorer's pixel with Z = the depth there; lifting of
RoboAfford-style JSON with every named skip reason."""

import json

import numpy as np
import pytest
from PIL import Image

from sp_jax import points as pts
from sp_jax.data_engine import lifting, scenes, touchable
from sp_jax.data_engine import report as rep
from sp_jax.data_engine.frames import InputError

SIZE = (64, 64)


@pytest.fixture(scope="module")
def queries():
    out = []
    for seed in range(8):
        scene = scenes.make_scene(seed, SIZE)
        out += [(scene, q) for q in touchable.scene_queries(scene, np.random.default_rng(seed), f"s{seed}")]
    return out


def test_targets_lie_in_the_mask_with_the_depth_of_their_pixel(queries):
    assert {q.subtype for _, q in queries} == set(touchable.SUBTYPES)
    for scene, q in queries:
        parsed = pts.parse(q.answer)
        assert not parsed.dropped and len(parsed.points) == len(q.points) >= 1
        u, v, z = np.array(parsed.points).T
        rows, cols = pts.pixel_of_uv(u, v, SIZE[1], SIZE[0])
        assert q.meta["mask"][rows, cols].all(), q.id  # Acc2D = 1
        np.testing.assert_array_equal(z, scene.depth_mm[rows, cols])  # MAE_Z = 0
        assert q.meta["category"] == touchable.CATEGORY[q.subtype]


def test_masks_mean_what_the_question_says(queries):
    for scene, q in queries:
        mask = q.meta["mask"]
        if q.subtype == "object_affordance":
            assert (scene.object_id[mask] == scene.object_id[mask][0]).all()
        elif q.subtype == "region_reference":
            assert scene.table[mask].all()  # vacant table, no object pixels
        else:
            assert (scene.object_id[mask] >= 0).all()


def test_sample_in_mask_handles_images_wider_than_1000_pixels():
    mask = np.zeros((3, 2500), bool)
    mask[1, 1000:1010] = True
    depth = np.full(mask.shape, 700, np.uint16)
    uvz = touchable.sample_in_mask(mask, depth, 10, np.random.default_rng(0))
    rows, cols = pts.pixel_of_uv(uvz[:, 0], uvz[:, 1], 2500, 3)
    assert len(uvz) >= 3 and mask[rows, cols].all()  # columns that no u reaches are never chosen


def _robo_fixture(tmp_path, records, intrinsics=None, depth_shape=(30, 40)):
    (tmp_path / "images").mkdir()
    (tmp_path / "depth").mkdir()
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(tmp_path / "images" / "a.png")
    depth = np.full(depth_shape, 900, np.uint16)
    depth[:, :5] = 0  # a strip without depth
    Image.fromarray(depth).save(tmp_path / "depth" / "a.png")
    (tmp_path / "intr.json").write_text(json.dumps(intrinsics or {"fx": 40, "fy": 40, "cx": 20, "cy": 15}))
    (tmp_path / "data.json").write_text(json.dumps(records))
    return tmp_path / "data.json", tmp_path / "depth", tmp_path / "intr.json"


def _record(answer, rid="q", category="object affordance"):
    return {
        "id": rid,
        "image": "images/a.png",
        "category": category,
        "conversations": [
            {"from": "human", "value": "<image>\nWhere to grasp the mug? Your answer should be formatted as (x, y)."},
            {"from": "gpt", "value": answer},
        ],
    }


def test_lifting_roboafford_json(tmp_path):
    records = [_record("[(10.5, 3.2), (39.9, 29.9), (2, 2)]"), _record("[(50, 3)]", "far"), _record("[(1, 1)]", "nz")]
    data, depth, intr = _robo_fixture(tmp_path, records)
    report = rep.BuildReport()
    out = list(lifting.read_records(data, depth, intr, report))
    assert len(out) == 1
    frame, qa = out[0]
    assert qa.question == "Where to grasp the mug?" and qa.subtype == "object_affordance"
    assert pts.parse(qa.answer).points == [(250, 100, 900), (975, 967, 900)]  # pixels (10, 3), (39, 29)
    assert report.skipped == {rep.POINTS_OUTSIDE: 1, rep.NO_DEPTH_AT_POINT: 3}  # (2, 2) dropped + record "nz"


def test_lifting_bad_inputs_are_named(tmp_path):
    data, depth, intr = _robo_fixture(tmp_path, [_record("[(10, 3)]")], intrinsics={"fx": 40, "cx": 20})
    with pytest.raises(InputError, match="missing field") as e:
        list(lifting.read_records(data, depth, intr, rep.BuildReport()))
    assert e.value.reason == rep.INTRINSICS_FIELDS


def test_lifting_depth_of_another_size_is_skipped(tmp_path):
    data, depth, intr = _robo_fixture(tmp_path, [_record("[(10, 3)]")], depth_shape=(31, 40))
    report = rep.BuildReport()
    assert list(lifting.read_records(data, depth, intr, report)) == []
    assert report.skipped == {rep.DEPTH_SIZE: 1}
    with pytest.raises(rep.NothingValidError, match="depth size"):
        report.require("queries")
