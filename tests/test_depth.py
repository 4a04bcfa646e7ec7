"""Depth encodings (docs/spatialpoint.md): lossless spatialbot packing, range encodings, nearest resize, bad input."""

import numpy as np
import pytest

from sp_jax import depth


def test_spatialbot_round_trip_all_values():
    d = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    enc = depth.encode_spatialbot(d)
    assert enc.dtype == np.uint8 and enc.shape == (256, 256, 3)
    np.testing.assert_array_equal(depth.decode_spatialbot(enc), d)


@pytest.mark.parametrize("mm, rgb", [(1234, (4, 48, 144)), (65535, (252, 248, 248)), (0, (0, 0, 0))])
def test_spatialbot_worked_examples(mm, rgb):
    enc = depth.encode_spatialbot(np.full((1, 1), mm, np.uint16))
    assert tuple(enc[0, 0]) == rgb


def test_decode_rejects_interpolated_image():
    enc = depth.encode_spatialbot(np.array([[1234, 2345]], np.uint16))
    blurred = ((enc.astype(np.uint16) + enc[:, ::-1]) // 2).astype(np.uint8)  # what a bilinear resize would mix
    with pytest.raises(ValueError, match="not a spatialbot encoding"):
        depth.decode_spatialbot(blurred)


def test_depth3ch_clips_scales_and_replicates():
    d = np.array([[0, 500, 1000, 5500, 10000, 60000]], np.uint16)
    enc = depth.encode_depth3ch(d, min_mm=1000, max_mm=10000)
    assert enc.shape == (1, 6, 3)
    np.testing.assert_array_equal(enc[..., 0], [[0, 0, 0, 128, 255, 255]])  # 4500/9000·255 = 127.5 → 128
    np.testing.assert_array_equal(enc[..., 0], enc[..., 2])
    with pytest.raises(ValueError, match="depth_range_mm"):
        depth.encode_depth3ch(d, 10, 10)


def test_xyz_back_projection():
    # A 2×3 image, fx = fy = 1 so X = (x − cx)·Z, Y = (y − cy)·Z.
    d = np.array([[1000, 2000, 0], [1000, 1000, 1000]], np.uint16)
    k = (1.0, 1.0, 1.0, 0.0)
    ranges = ((-2.0, 2.0), (-1.0, 1.0), (0.0, 2.0))
    enc = depth.encode_xyz(d, k, ranges)
    x = (np.array([[0, 1, 2], [0, 1, 2]]) - 1.0) * d / 1000
    y = np.array([[0, 0, 0], [1, 1, 1]]) * d / 1000
    z = d / 1000
    want = np.stack(
        [np.rint((np.clip(a, lo, hi) - lo) * 255 / (hi - lo)) for a, (lo, hi) in zip((x, y, z), ranges, strict=True)],
        -1,
    ).astype(np.uint8)
    want[0, 2] = 0  # invalid depth
    np.testing.assert_array_equal(enc, want)
    assert tuple(enc[0, 1]) == (128, 128, 255)  # X = Y = 0 m → 127.5 → 128 (half to even), Z = 2 m → 255


def test_scale_intrinsics():
    k = depth.scale_intrinsics((600, 500, 320, 240), (480, 640), (240, 160))
    np.testing.assert_allclose(k, (150, 250, 80, 120))


def test_resize_nearest_picks_source_pixels():
    d = np.arange(1, 4 * 6 + 1, dtype=np.uint16).reshape(4, 6)
    small = depth.resize_depth_nearest(d, (2, 3))
    np.testing.assert_array_equal(small, d[1::2, 1::2])
    big = depth.resize_depth_nearest(d, (8, 12))
    np.testing.assert_array_equal(big, np.repeat(np.repeat(d, 2, 0), 2, 1))
    odd = depth.resize_depth_nearest(d, (3, 5))
    assert set(odd.ravel()) <= set(d.ravel())


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.array([[1.0, np.nan]], np.float32), "NaN"),
        (np.array([[-1, 5]], np.int32), "negative"),
        (np.array([[0.5, 1.0]], np.float64), "dtype float64"),
        (np.array([[1, 2]], np.int32), "dtype int32"),
        (np.zeros((2, 2, 1), np.uint16), r"shape \[H, W\]"),
        ([[1, 2]], "numpy uint16 array"),
    ],
)
def test_bad_depth_is_named(bad, message):
    for fn in (depth.encode_spatialbot, depth.encode_depth3ch, lambda d: depth.resize_depth_nearest(d, (1, 1))):
        with pytest.raises(ValueError, match=f"depth_mm.*{message}"):
            fn(bad)


def test_dispatcher():
    d = np.array([[1234, 0]], np.uint16)
    np.testing.assert_array_equal(depth.encode(d, "spatialbot"), depth.encode_spatialbot(d))
    enc = depth.encode(d, "depth3ch", depth_range_mm=(0, 2000))
    np.testing.assert_array_equal(enc, depth.encode_depth3ch(d, 0, 2000))
    np.testing.assert_array_equal(depth.encode(d, "xyz", intrinsics=(5, 5, 0, 0)), depth.encode_xyz(d, (5, 5, 0, 0)))
    with pytest.raises(ValueError, match="intrinsics.*xyz"):
        depth.encode(d, "xyz")
    with pytest.raises(ValueError, match="focal lengths"):
        depth.encode(d, "xyz", intrinsics=(0, 5, 0, 0))
    with pytest.raises(ValueError, match="kind: unknown"):
        depth.encode(d, "disparity")
