"""The answer format: a total parser (fuzzed), table cases, formatting, and the (u, v, Z) <-> camera conversions."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sp_jax import points as P


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.sampled_from(list("()[],. -+0123456789eE\n\tabc(")), max_size=80) | st.text(max_size=80))
def test_parse_is_total(text):
    result = P.parse(text)
    for u, v, z in result.points:
        assert 0 <= u < 1000 and 0 <= v < 1000 and (z is None or 0 < z <= 65535)
    assert all(isinstance(frag, str) and reason for frag, reason in result.dropped)


@pytest.mark.parametrize("value", [None, 12, b"(1, 2, 3)", ["(1, 2, 3)"]])
def test_parse_non_string(value):
    result = P.parse(value)
    assert result.points == [] and "not a string" in result.dropped[0][1]


@pytest.mark.parametrize(
    "text, points, reasons",
    [
        ("[(12, 34, 567)]", [(12, 34, 567)], []),
        ("[(12,34,567),(0, 999, 1)]", [(12, 34, 567), (0, 999, 1)], []),
        ("  [ ( 12 ,  34 , 567 ) ]  ", [(12, 34, 567)], []),
        ("[[(12, 34, 567)]]", [(12, 34, 567)], []),  # extra brackets
        ("(((12, 34, 567)))", [(12, 34, 567)], []),  # nested parentheses
        ("[(12, 34)]", [(12, 34, None)], []),  # 2-tuple: accepted, no Z
        ("", [], []),
        ("I cannot see it.", [], []),
        ("[(12, 34, 5", [], ["unclosed tuple"]),  # truncated
        ("[(1, 2, 3), (12, 34, 5", [(1, 2, 3)], ["unclosed tuple"]),
        ("[(1000, 34, 567)]", [], ["u=1000 outside"]),
        ("[(12, 1000, 567)]", [], ["v=1000 outside"]),
        ("[(-1, 34, 567)]", [], ["u=-1 outside"]),
        ("[(12, 34, -5)]", [], ["Z=-5 mm outside"]),
        ("[(12, 34, 0)]", [], ["Z=0 mm outside"]),
        ("[(12, 34, 70000)]", [], ["Z=70000 mm outside"]),
        ("[(12.5, 34, 567)]", [], ["u is not an integer"]),
        ("[(12, 34, 5.67e2)]", [], ["Z is not an integer"]),
        ("[(12, 34, abc)]", [], ["Z is not a number"]),
        ("[(1, 2, 3, 4)]", [], ["expected 2 or 3 values, got 4"]),
        ("[()]", [], ["expected 2 or 3 values, got 0"]),
        ("[(5,)]", [], ["v is not a number"]),  # empty second field
        ("[12, 34, 567]", [], ["numbers outside"]),  # list, not a tuple
        ("[(1, 2, 3), (-4, 5, 6), (7, 8, 9)]", [(1, 2, 3), (7, 8, 9)], ["u=-4 outside"]),
    ],
)
def test_parse_table(text, points, reasons):
    result = P.parse(text)
    assert result.points == points
    assert len(result.dropped) == len(reasons)
    for (_, got), want in zip(result.dropped, reasons, strict=True):
        assert want in got


def test_out_of_range_tuples_are_kept_for_scoring():
    result = P.parse("[(1200, 5, 300), (5, 6, 7), (12.5, 3, 4), (-1, 2)]")
    assert result.points == [(5, 6, 7)]
    assert result.out_of_range == [(1200, 5, 300), (-1, 2)]  # well-formed: the scorer counts them as wrong points
    assert len(result.dropped) == 3


def test_format_round_trip_and_validation():
    pts = [(12, 34, 567), (0, 999, 65535), (5, 6, None)]
    text = P.format_points(pts)
    assert text == "[(12, 34, 567), (0, 999, 65535), (5, 6)]"
    assert P.parse(text).points == pts
    assert P.parse(text).missing_z == 1
    assert P.format_points([]) == "[]"
    assert P.format_points(np.array([[1, 2, 3]])) == "[(1, 2, 3)]"
    with pytest.raises(ValueError, match="point 0: u=1000"):
        P.format_points([(1000, 0, 1)])
    with pytest.raises(ValueError, match="point 1: expected 2 or 3 integers"):
        P.format_points([(1, 2, 3), (1.5, 2, 3)])


def test_to_uv_floor_and_edge_clip():
    u, v = P.to_uv(np.array([0.0, 0.639, 0.64, 639.99, 640.0]), np.full(5, 480.0), 640, 480)
    # floor(1000 * x / 640): 0.64 px is exactly u = 1; x == W clips to 999.
    assert u.tolist() == [0, 0, 1, 999, 999]
    assert v.tolist() == [999] * 5
    with pytest.raises(ValueError, match="x outside the image"):
        P.to_uv(-0.1, 0.0, 640, 480)
    with pytest.raises(ValueError, match="y outside the image"):
        P.to_uv(0.0, 481.0, 640, 480)


def test_to_camera_formula_and_inverse():
    size, k = (640, 480), (500.0, 400.0, 320.0, 240.0)
    pts = [(500, 500, 2000), (750, 250, 1000)]
    xyz = P.to_camera(pts, size, k)
    # (u, v) = (750, 250) -> (x, y) = (480, 120) px -> X = (480 - 320) / 500, Y = (120 - 240) / 400 at Z = 1 m.
    np.testing.assert_allclose(xyz, [[0.0, 0.0, 2.0], [0.32, -0.3, 1.0]])
    np.testing.assert_array_equal(P.from_camera(xyz, size, k), pts)
    with pytest.raises(ValueError, match="point 1 has no Z"):
        P.to_camera([(1, 2, 3), (1, 2, None)], size, k)
    assert P.to_camera([], size, k).shape == (0, 3)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 999), st.integers(0, 999), st.integers(1, 65535), st.integers(1, 4000), st.integers(1, 4000))
def test_uv_round_trip_is_exact(u, v, z, w, h):
    """A point's pixel maps back to the same (u, v): the floor rule and the x = u·W/1000 rule are inverses."""
    k = (0.8 * w, 0.8 * h, w / 2, h / 2)
    xyz = P.to_camera([(u, v, z)], (w, h), k)
    assert P.from_camera(xyz, (w, h), k).tolist() == [[u, v, z]]


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 1000), st.integers(1, 1000), st.data())
def test_uv_of_pixel_reads_back_the_same_pixel(w, h, data):
    col, row = data.draw(st.integers(0, w - 1)), data.draw(st.integers(0, h - 1))
    u, v = P.uv_of_pixel(col, row, w, h)
    assert 0 <= u < 1000 and 0 <= v < 1000
    assert ((u * w) // 1000, (v * h) // 1000) == (col, row)


def test_uv_of_pixel_rejects_outside():
    with pytest.raises(ValueError, match="col outside"):
        P.uv_of_pixel(640, 0, 640, 480)
