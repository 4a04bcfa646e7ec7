"""Bench and prediction files (JSONL): loading with validation that names the file, line and field (issue 5).

A bench holds one query per line, touchable or air; relative paths resolve against the bench file's folder. Masks and
depth maps are read lazily (`load_mask`, `load_depth`), so loading a bench is cheap and scoring reads each file once.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from sp_jax import geometry, image_files
from sp_jax.errors import UserError

TOUCHABLE_CATEGORIES = ("OAP", "OAR", "SAL")  # RoboAfford-Eval's; other names are allowed and reported as given
AIR_SUBTYPES = ("direction", "direction_offset", "body_length", "between", "between_offset")
AIR_CATEGORY = {  # metrics category of each subtype (paper Table: direction, between, body-length)
    "direction": "direction",
    "direction_offset": "direction",
    "body_length": "body_length",
    "between": "between",
    "between_offset": "between",
}
DISTANCE_SUBTYPES = ("direction_offset", "body_length", "between_offset")
_DIRECTION_SUBTYPES = ("direction", "direction_offset", "body_length")
MASK_THRESHOLD = 0.5  # a mask pixel is valid when value / 255 > 0.5 (65535 for 16-bit): > 127 in {0, 255} masks
# How a touchable (u, v) reads its mask pixel (sp_jax.eval.metrics.PIXEL_RULES): "floor" is the project's rule,
# "roboafford" RoboAfford-Eval's official one (round of the normalised point; docs/evaluation.md).
PIXEL_RULES = ("floor", "roboafford")


class BenchError(UserError):
    """Bad bench or prediction file; the message starts with `file:line:`."""


@dataclass(frozen=True)
class AirObject:
    name: str
    box: geometry.Box


@dataclass(frozen=True, eq=False)
class Query:
    """One bench line. Touchable fields: category, mask, depth_ref; air fields: subtype .. distance_from."""

    id: str
    kind: str  # "touchable" | "air"
    category: str  # touchable: OAP / OAR / SAL / ...; air: AIR_CATEGORY[subtype]
    image: Path
    image_size: tuple[int, int]  # (W, H)
    question: str
    answer: str | None
    where: str  # "file:line", for messages
    depth: Path | None = None  # optional model-input depth (uint16 PNG, mm); touchable falls back to depth_ref
    mask: Path | None = None
    depth_ref: Path | None = None
    pixel_rule: str = "floor"  # touchable: one of PIXEL_RULES
    subtype: str | None = None
    intrinsics: geometry.Intrinsics | None = None
    objects: tuple[AirObject, ...] = ()
    anchors: tuple[int, ...] = ()
    direction: np.ndarray | None = None  # [3]
    distance_m: float | None = None
    body_lengths: float | None = None
    distance_from: int | None = None

    @property
    def distance_constrained(self) -> bool:
        return self.subtype in DISTANCE_SUBTYPES

    @property
    def model_depth(self) -> Path | None:
        return self.depth if self.depth is not None else self.depth_ref


# ----------------------------------------------------------------------------------------------------------------------
# Field readers: each raises BenchError naming the line and field.


class _Line:
    def __init__(self, record: Mapping[str, Any], where: str, root: Path):
        self.record, self.where, self.root = record, where, root

    def fail(self, field: str, message: str) -> BenchError:
        return BenchError(f"{self.where}: field {field!r}: {message}")

    def get(self, field: str, optional: bool = False) -> Any:
        if field not in self.record or (self.record[field] is None and not optional):
            if optional:
                return None
            raise BenchError(f"{self.where}: missing field {field!r}")
        return self.record[field]

    def string(self, field: str, optional: bool = False) -> str | None:
        value = self.get(field, optional)
        if value is not None and not isinstance(value, str):
            raise self.fail(field, f"expected a string, got {type(value).__name__}")
        return value

    def path(self, field: str, optional: bool = False) -> Path | None:
        value = self.string(field, optional)
        if value is None:
            return None
        path = Path(value) if Path(value).is_absolute() else self.root / value
        if not path.is_file():
            raise self.fail(field, f"file not found: {path}")
        return path

    def number(self, field: str, value: Any = None, positive: bool = False) -> float:
        value = self.get(field) if value is None else value
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise self.fail(field, f"expected a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(field, f"must be > 0, got {value!r}")
        return float(value)

    def vector(self, field: str, n: int, value: Any = None) -> list[float]:
        value = self.get(field) if value is None else value
        if not isinstance(value, list) or len(value) != n:
            raise self.fail(field, f"expected a list of {n} numbers, got {value!r}")
        return [self.number(field, v) for v in value]

    def index(self, field: str, value: Any, n: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < n:
            raise self.fail(field, f"expected an object index in [0, {n}), got {value!r}")
        return value


def _image_size(line: _Line) -> tuple[int, int]:
    size = line.get("image_size")
    if not (isinstance(size, list) and len(size) == 2 and all(type(s) is int and s > 0 for s in size)):
        raise line.fail("image_size", f"expected [W, H] positive integers, got {size!r}")
    return size[0], size[1]


def _air_fields(line: _Line) -> dict[str, Any]:
    subtype = line.string("subtype")
    if subtype not in AIR_SUBTYPES:
        raise line.fail("subtype", f"expected one of {AIR_SUBTYPES}, got {subtype!r}")
    intr = line.vector("intrinsics", 4)
    if intr[0] <= 0 or intr[1] <= 0:
        raise line.fail("intrinsics", f"fx, fy must be > 0, got {intr}")
    raw_objects = line.get("objects")
    if not isinstance(raw_objects, list) or not raw_objects:
        raise line.fail("objects", "expected a non-empty list")
    objects = []
    for i, obj in enumerate(raw_objects):
        name = f"objects[{i}]"
        if not isinstance(obj, dict) or not {"name", "box_min", "box_max"} <= obj.keys():
            raise line.fail(name, "expected {'name', 'box_min', 'box_max'}")
        lo, hi = line.vector(f"{name}.box_min", 3, obj["box_min"]), line.vector(f"{name}.box_max", 3, obj["box_max"])
        if any(a > b for a, b in zip(lo, hi, strict=True)):
            raise line.fail(name, f"box_min {lo} exceeds box_max {hi}")
        objects.append(AirObject(str(obj["name"]), geometry.Box(np.array(lo), np.array(hi))))
    anchors = line.get("anchors")
    want = 2 if subtype.startswith("between") else 1
    if not isinstance(anchors, list) or len(anchors) != want:
        raise line.fail("anchors", f"{subtype} needs {want} anchor index(es), got {anchors!r}")
    anchors = tuple(line.index("anchors", a, len(objects)) for a in anchors)
    if want == 2 and anchors[0] == anchors[1]:
        raise line.fail("anchors", f"between needs two different objects, got {list(anchors)}")
    fields: dict[str, Any] = dict(
        subtype=subtype, category=AIR_CATEGORY[subtype], intrinsics=tuple(intr), objects=tuple(objects), anchors=anchors
    )
    if subtype in _DIRECTION_SUBTYPES:
        direction = np.array(line.vector("direction", 3))
        if not np.any(direction):
            raise line.fail("direction", "must be non-zero")
        fields["direction"] = direction
    if subtype in DISTANCE_SUBTYPES:
        fields["distance_m"] = line.number("distance_m", positive=True)
    if subtype == "body_length":
        fields["body_lengths"] = line.number("body_lengths", positive=True)
    if subtype == "between_offset":
        frm = line.index("distance_from", line.get("distance_from"), len(objects))
        if frm not in anchors:
            raise line.fail("distance_from", f"must be one of the anchors {list(anchors)}, got {frm}")
        fields["distance_from"] = frm
    return fields


def parse_query(record: Any, where: str, root: Path) -> Query:
    """One bench record (a decoded JSON line) -> Query; raises BenchError naming `where` and the field."""
    if not isinstance(record, dict):
        raise BenchError(f"{where}: expected a JSON object, got {type(record).__name__}")
    line = _Line(record, where, root)
    kind = line.string("kind")
    qid = line.get("id")
    if not isinstance(qid, str | int) or isinstance(qid, bool):
        raise line.fail("id", f"expected a string or integer, got {qid!r}")
    common: dict[str, Any] = dict(
        id=str(qid),
        kind=kind,
        image=line.path("image"),
        image_size=_image_size(line),
        question=line.string("question"),
        answer=line.string("answer", optional=True),
        where=where,
        depth=line.path("depth", optional=True),
    )
    if kind == "touchable":
        category = line.string("category")
        pixel_rule = line.string("pixel_rule", optional=True) or "floor"
        if pixel_rule not in PIXEL_RULES:
            raise line.fail("pixel_rule", f"expected one of {PIXEL_RULES}, got {pixel_rule!r}")
        return Query(
            **common,
            category=category,
            mask=line.path("mask"),
            depth_ref=line.path("depth_ref", optional=True),
            pixel_rule=pixel_rule,
        )
    if kind == "air":
        return Query(**common, **_air_fields(line))
    raise line.fail("kind", f"expected 'touchable' or 'air', got {kind!r}")


def _jsonl(path: Path) -> Iterable[tuple[str, Any]]:
    """`(where, record)` per non-blank line; raises BenchError for a line that is not JSON."""
    try:
        with path.open(encoding="utf-8") as f:
            lines = list(f)
    except OSError as e:
        raise BenchError(f"{path}: cannot read ({e.strerror or e})") from e
    except UnicodeDecodeError as e:
        raise BenchError(f"{path}: not UTF-8 text (byte {e.start}: {e.reason}); expected JSON lines") from e
    for n, text in enumerate(lines, start=1):
        if not text.strip():
            continue
        where = f"{path}:{n}"
        try:
            yield where, json.loads(text)
        except json.JSONDecodeError as e:
            raise BenchError(f"{where}: not valid JSON ({e.msg} at column {e.colno})") from None


def load_bench(path: str | Path) -> list[Query]:
    """All queries of a bench JSONL file, validated; ids must be unique."""
    path = Path(path)
    queries, seen = [], {}
    for where, record in _jsonl(path):
        q = parse_query(record, where, path.parent)
        if q.id in seen:
            raise BenchError(f"{where}: duplicate id {q.id!r} (first at line {seen[q.id]})")
        seen[q.id] = where.rsplit(":", 1)[1]
        queries.append(q)
    if not queries:
        raise BenchError(f"{path}: the bench has no queries")
    return queries


def load_predictions(path: str | Path, bench: Iterable[Query]) -> dict[str, str]:
    """`{id: raw model text}` from a predictions JSONL file; every id must be in the bench, at most once."""
    path = Path(path)
    known = {q.id for q in bench}
    out: dict[str, str] = {}
    lines: dict[str, str] = {}
    for where, record in _jsonl(path):
        if not isinstance(record, dict) or "id" not in record or "text" not in record:
            raise BenchError(f"{where}: expected an object with 'id' and 'text'")
        qid, text = str(record["id"]), record["text"]
        if not isinstance(text, str):
            raise BenchError(f"{where}: field 'text': expected a string, got {type(text).__name__}")
        if qid not in known:
            raise BenchError(f"{where}: prediction id {qid!r} is not in the bench")
        if qid in out:
            raise BenchError(f"{where}: duplicate prediction id {qid!r} (first at line {lines[qid]})")
        out[qid], lines[qid] = text, where.rsplit(":", 1)[1]
    return out


def write_jsonl(path: str | Path, records: Iterable[Mapping[str, Any]]) -> None:
    """Atomic JSONL write (temp file + rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", encoding="utf-8") as f:
        for r in records:
            f.write(json.dumps(r, ensure_ascii=False) + "\n")
    tmp.replace(path)


def write_bench(path: str | Path, records: Sequence[Mapping[str, Any]]) -> list[Query]:
    """Validate bench records (as `load_bench` would; files they name must exist) and write them as JSONL."""
    path = Path(path)
    queries = [parse_query(dict(r), f"{path}:{n} (record {n - 1})", path.parent) for n, r in enumerate(records, 1)]
    ids = [q.id for q in queries]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise BenchError(f"{path}: duplicate id {dup!r}")
    write_jsonl(path, records)
    return queries


def save_mask(path: str | Path, mask: np.ndarray) -> None:
    """bool `[H, W]` -> 8-bit PNG with values {0, 255} (the bench's mask format)."""
    Image.fromarray(np.asarray(mask, dtype=bool).astype(np.uint8) * 255).save(path)


def save_depth(path: str | Path, depth_mm: np.ndarray) -> None:
    """uint16 `[H, W]` millimetres -> 16-bit grayscale PNG (the bench's depth format)."""
    depth = np.asarray(depth_mm)
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ValueError(f"depth must be uint16 [H, W] millimetres, got {depth.dtype} {depth.shape}")
    Image.fromarray(depth).save(path)


# ----------------------------------------------------------------------------------------------------------------------
# Lazily read arrays.


def _read(read: Callable[..., np.ndarray], q: Query, field: str, *args: Any) -> np.ndarray:
    """`read(path, *args)` of the query's `field`, of the query's image size; BenchError naming line and field."""
    path = getattr(q, field)
    try:
        array = read(path, *args)
    except image_files.ImageFileError as e:
        raise BenchError(f"{q.where}: field {field!r}: {e}") from e
    w, h = q.image_size
    if array.shape[:2] != (h, w):
        raise BenchError(
            f"{q.where}: field {field!r}: {path} is {array.shape[1]}x{array.shape[0]}, image_size is {w}x{h}"
        )
    return array


def load_image(q: Query) -> np.ndarray:
    """uint8 `[H, W, 3]` RGB of the query's image."""
    return _read(image_files.read_rgb, q, "image")


def load_mask(q: Query) -> np.ndarray:
    """bool `[H, W]`: value / 255 > 0.5, i.e. > 127 (grayscale; colour masks are converted to luminance first)."""
    return _read(image_files.read_mask, q, "mask", MASK_THRESHOLD)


def load_depth(q: Query, field: str = "depth_ref") -> np.ndarray:
    """uint16 `[H, W]` millimetres (0 = invalid) of `field` (depth_ref or depth)."""
    return _read(image_files.read_depth, q, field, 1.0, "a bench of millimetres")
