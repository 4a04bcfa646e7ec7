"""M-RoPE positions vs HF `Qwen3VLModel.get_rope_index`, a hand-worked example, and the depth segment modes
(each `depth.positions` x `depth.markers` layout through the processor against positions written out by hand)."""

import functools
import types

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLModel

from sp_jax import tokenizer as tokenizer_lib
from sp_jax.input_pipeline import processor as processor_lib
from sp_jax.input_pipeline.positions import rope_index, token_types
from sp_jax.models.config import DepthConfig, ModelConfig

IMG, VID, VS, VE, DPT = 151655, 151656, 151652, 151653, 151671


def hf_rope_index(input_ids, types_, image_grid_thw=None, video_grid_thw=None, attention_mask=None):
    """HF's get_rope_index on a stand-in `self` (it only reads the merge size)."""
    fake = types.SimpleNamespace(
        config=types.SimpleNamespace(vision_config=types.SimpleNamespace(spatial_merge_size=2)),
        get_vision_position_ids=functools.partial(Qwen3VLModel.get_vision_position_ids, None),
    )
    t = lambda x: None if x is None else torch.as_tensor(np.asarray(x), dtype=torch.long)
    pos, delta = Qwen3VLModel.get_rope_index(
        fake, t(input_ids), t(types_), t(image_grid_thw), t(video_grid_thw), t(attention_mask)
    )
    return pos.numpy(), delta.numpy()


def build(samples, pad_side="right"):
    """samples: list of lists of segments ("text", n) | ("image", (t, h, w)) | ("video", (t, h, w)).

    Returns input_ids, attention_mask, image grids, video grids, in the processor's layout.
    """
    rows, image_grids, video_grids = [], [], []
    for segments in samples:
        ids = []
        for kind, arg in segments:
            if kind == "text":
                ids += list(range(100, 100 + arg))
            elif kind == "image":
                image_grids.append(arg)
                ids += [VS] + [IMG] * (int(np.prod(arg)) // 4) + [VE]
            else:
                video_grids.append(arg)
                for _ in range(arg[0]):  # the processor wraps every temporal group separately, after a timestamp
                    ids += [300, 301, VS] + [VID] * (arg[1] * arg[2] // 4) + [VE]
        rows.append(ids)
    length = max(map(len, rows))
    input_ids = np.zeros((len(rows), length), np.int64)
    mask = np.zeros((len(rows), length), np.int64)
    for b, ids in enumerate(rows):
        sl = slice(0, len(ids)) if pad_side == "right" else slice(length - len(ids), length)
        input_ids[b, sl], mask[b, sl] = ids, 1
    grids = lambda g: np.array(g, np.int64).reshape(-1, 3) if g else None
    return input_ids, mask, grids(image_grids), grids(video_grids)


CONFIG = ModelConfig()


def check_against_hf(samples, pad_side="right"):
    input_ids, mask, igrid, vgrid = build(samples, pad_side)
    types_ = token_types(input_ids, CONFIG)
    ours = rope_index(input_ids, types_, igrid, vgrid, mask)
    ref = hf_rope_index(input_ids, types_, igrid, vgrid, mask)
    np.testing.assert_array_equal(ours[0], ref[0])
    np.testing.assert_array_equal(ours[1], ref[1])
    assert ours[0].shape == (3,) + input_ids.shape and ours[1].shape == (len(samples), 1)


@pytest.mark.parametrize(
    "samples",
    [
        [[("text", 7)]],
        [[("text", 3), ("image", (1, 4, 6)), ("text", 5)]],
        [[("text", 2), ("image", (1, 4, 4)), ("image", (1, 6, 4)), ("text", 3)]],
        [[("text", 2), ("video", (3, 4, 4)), ("text", 4)]],
        [[("text", 1), ("image", (1, 2, 8)), ("video", (2, 4, 2)), ("text", 2)]],
    ],
    ids=["text", "one_image", "two_images", "video", "image_and_video"],
)
def test_matches_hf(samples):
    check_against_hf(samples)


@pytest.mark.parametrize("pad_side", ["left", "right"])
def test_batch_with_padding_matches_hf(pad_side):
    samples = [[("text", 2), ("image", (1, 4, 4)), ("text", 9)], [("text", 1), ("image", (1, 6, 8)), ("text", 1)]]
    check_against_hf(samples, pad_side)


segment = st.one_of(
    st.tuples(st.just("text"), st.integers(1, 4)),
    st.tuples(st.just("image"), st.tuples(st.just(1), st.sampled_from([2, 4, 6]), st.sampled_from([2, 4, 8]))),
    st.tuples(st.just("video"), st.tuples(st.integers(1, 3), st.sampled_from([2, 4]), st.sampled_from([2, 6]))),
)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.lists(segment, min_size=1, max_size=4), min_size=1, max_size=3), st.sampled_from(["left", "right"]))
def test_random_mixes_match_hf(samples, pad_side):
    check_against_hf(samples, pad_side)


def test_spec_worked_example():
    """Spec §8.1 (B): two images (1,4,4) and (1,4,6), with and without 3 left-pad tokens."""
    ids = [151644, 872, 198, VS] + [IMG] * 4 + [VE, VS] + [IMG] * 6 + [VE, 13048, 151645, 198, 151644, 77091, 198]
    grids = np.array([[1, 4, 4], [1, 4, 6]])
    expected = np.array(
        [
            [0, 1, 2, 3, 4, 4, 4, 4, 6, 7, 8, 8, 8, 8, 8, 8, 11, 12, 13, 14, 15, 16, 17],
            [0, 1, 2, 3, 4, 4, 5, 5, 6, 7, 8, 8, 8, 9, 9, 9, 11, 12, 13, 14, 15, 16, 17],
            [0, 1, 2, 3, 4, 5, 4, 5, 6, 7, 8, 9, 10, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17],
        ]
    )
    input_ids = np.array([ids])
    np.testing.assert_array_equal(token_types(input_ids, CONFIG)[0], (input_ids[0] == IMG).astype(int))
    pos, delta = rope_index(input_ids, token_types(input_ids, CONFIG), grids)
    np.testing.assert_array_equal(pos[:, 0], expected)
    assert delta.tolist() == [[-5]]
    padded = np.array([[0, 0, 0] + ids])
    mask = np.array([[0, 0, 0] + [1] * len(ids)])
    pos, delta = rope_index(padded, token_types(padded, CONFIG), grids, attention_mask=mask)
    np.testing.assert_array_equal(pos[:, 0, 3:], expected)
    np.testing.assert_array_equal(pos[:, 0, :3], 0)
    assert delta.tolist() == [[-5]]


DEPTH_CONFIG = ModelConfig(depth=DepthConfig(input="spatialbot"))
DS, DE = 151669, 151670


def depth_prompt():
    """text(2) + image (1,4,6) + <dpt_start> depth (1,4,6) <dpt_end> + text(2): the SpatialPoint user turn."""
    ids = [100, 101, VS] + [IMG] * 6 + [VE, DS] + [DPT] * 6 + [DE, 102, 103]
    return np.array([ids]), np.array([[1, 4, 6]])


def test_depth_sequential_is_a_second_image():
    input_ids, grid = depth_prompt()
    types_ = token_types(input_ids, DEPTH_CONFIG)
    assert (types_ == 3).sum() == 6 and (token_types(input_ids, CONFIG) == 3).sum() == 0
    pos, delta = rope_index(input_ids, types_, grid, depth_grid_thw=grid, depth_positions="sequential")
    # The same positions as with the depth pads relabelled as image pads.
    as_image = np.where(types_ == 3, 1, types_)
    ref = hf_rope_index(input_ids, as_image, np.concatenate([grid, grid]))
    np.testing.assert_array_equal(pos, ref[0])
    np.testing.assert_array_equal(delta, ref[1])


def test_depth_aligned_reuses_image_positions():
    input_ids, grid = depth_prompt()
    types_ = token_types(input_ids, DEPTH_CONFIG)
    pos, delta = rope_index(input_ids, types_, grid, depth_grid_thw=grid, depth_positions="aligned")
    img, dpt = types_[0] == 1, types_[0] == 3
    np.testing.assert_array_equal(pos[:, 0, dpt], pos[:, 0, img])
    # text: 0,1,2 | image starts at 3, extent max(2,3)=3 | <|vision_end|>=6, <dpt_start>=7 | depth | <dpt_end>=8 ...
    np.testing.assert_array_equal(pos[0, 0, ~img & ~dpt], [0, 1, 2, 6, 7, 8, 9, 10])
    np.testing.assert_array_equal(pos[:, 0, img][1], [3, 3, 3, 4, 4, 4])
    assert delta.tolist() == [[11 - input_ids.shape[1]]]


def test_depth_aligned_errors():
    input_ids, grid = depth_prompt()
    types_ = token_types(input_ids, DEPTH_CONFIG)
    with pytest.raises(ValueError, match="differs from its image"):
        rope_index(input_ids, types_, grid, depth_grid_thw=np.array([[1, 6, 4]]), depth_positions="aligned")
    no_image = np.where(types_ == 1, 0, types_)
    with pytest.raises(ValueError, match="need an image before"):
        rope_index(input_ids, no_image, depth_grid_thw=grid, depth_positions="aligned")


def test_pad_count_mismatch_names_the_sample():
    input_ids, mask, igrid, _ = build([[("text", 2)], [("text", 1), ("image", (1, 4, 4))]])
    types_ = token_types(input_ids, CONFIG)
    with pytest.raises(ValueError, match=r"sample 1: a run of 4 image pad tokens does not match its grid \[1, 4, 6\]"):
        rope_index(input_ids, types_, np.array([[1, 4, 6]]), attention_mask=mask)
    with pytest.raises(ValueError, match="sample 1: more image runs"):
        rope_index(input_ids, types_, None, attention_mask=mask)
    with pytest.raises(ValueError, match="image_grid_thw has more rows"):
        rope_index(input_ids, types_, np.array([[1, 4, 4], [1, 2, 2]]), attention_mask=mask)
    with pytest.raises(ValueError, match="depth_positions"):
        rope_index(input_ids, types_, igrid, depth_positions="shifted")


# The SpatialPoint user turn through the real processor, a 64x96 image (patch grid 4x6 -> merged 2 rows x 3 columns):
# <|im_start|> user \n <|vision_start|> <|image_pad|>x6 <|vision_end|> M_start <dpt_pad>x6 M_end Point . <|im_end|> \n
# <|im_start|> assistant \n, with (M_start, M_end) = (<dpt_start>, <dpt_end>) or (<|vision_start|>, <|vision_end|>).
# Positions written out by hand from the rule of qwen3vl_spec §8 / docs/spatialpoint.md, not computed by rope_index:
# the image run starts at 4 with T = 4, H = 4 + row, W = 4 + column and advances the text by max(1, 2, 3) = 3.
_TEXT_0_3 = [[0, 1, 2, 3]] * 3
_IMAGE_AT_4 = [[4, 4, 4, 4, 4, 4], [4, 4, 4, 5, 5, 5], [4, 5, 6, 4, 5, 6]]
HAND_POSITIONS = {
    # sequential: <|vision_end|> 7, M_start 8, the depth run a second image at 9 (rows 9-10, columns 9-11), M_end 12.
    "sequential": (
        [[7, 8]] * 3,
        [[9, 9, 9, 9, 9, 9], [9, 9, 9, 10, 10, 10], [9, 10, 11, 9, 10, 11]],
        [list(range(12, 20))] * 3,
        20 - 26,
    ),
    # aligned: the depth run repeats the image's ids and takes none of its own: M_end = M_start + 1 = 9.
    "aligned": ([[7, 8]] * 3, _IMAGE_AT_4, [list(range(9, 17))] * 3, 17 - 26),
}


@pytest.fixture(scope="module")
def tokenizer():
    return tokenizer_lib.load_tokenizer()


@pytest.mark.parametrize("markers", ["special", "vision"])
@pytest.mark.parametrize("layout", ["sequential", "aligned"])
def test_depth_positions_of_each_layout_by_hand(tokenizer, markers, layout):
    config = ModelConfig(depth=DepthConfig(input="spatialbot", markers=markers, positions=layout))
    processor = processor_lib.Processor(
        config, processor_lib.ProcessorConfig(image_size=(64, 96), max_length=64), tokenizer
    )
    example = processor(np.zeros((64, 96, 3), np.uint8), np.full((64, 96), 900, np.uint16), "Point.")
    start, end = (DS, DE) if markers == "special" else (VS, VE)
    ids = [151644, 872, 198, VS, *[IMG] * 6, VE, start, *[DPT] * 6, end, 2609, 13, 151645, 198, 151644, 77091, 198]
    assert example["input_ids"].tolist() == ids
    around, depth, after, delta = HAND_POSITIONS[layout]
    expected = np.concatenate([_TEXT_0_3, _IMAGE_AT_4, around, depth, after], axis=1)
    np.testing.assert_array_equal(example["positions"], expected)
    assert example["rope_delta"] == delta
