"""Air QA from detections: free-space (u, v, Z) targets from objects' 3D relations (paper §3.1, supplement §A).

Detections (caption + mask) are lifted through the depth map into camera-frame proxy boxes (docs/evaluation.md);
queries over the 26 directions come in the five subtypes of Table 1. Every target is quantised to its (u, v, Z) answer
first and the *reconstructed* point is then checked with the scorer's own rules (sp_jax.geometry: 30° cone or
10-90 % / 10 cm corridor, free space with a 2 cm margin, |r - r*| well inside 5 cm), inside the image, and not hidden
behind an observed surface that belongs to no detected object (the table or a wall: space the detections say nothing
about).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from sp_jax import geometry
from sp_jax import points as pts
from sp_jax.data_engine import report as rep
from sp_jax.data_engine.frames import QA, Frame

SUBTYPES = ("direction", "direction_offset", "body_length", "between", "between_offset")
MIN_LIFTED = 10  # an object needs this many pixels with valid depth for a proxy box
CONE_DEG, CORRIDOR_M, BETWEEN = 30.0, 0.10, (0.1, 0.9)  # the scorer's rules (docs/evaluation.md)
FREE_MARGIN_M = 0.02
DISTANCE_TOL_M = 0.01  # generated targets are this close to the required distance (the metric allows 5 cm)
HIDDEN_TOL_MM = 10  # a target this far behind an unexplained surface counts as hidden
TRIES = 40  # candidate targets drawn per query before giving up on it


@dataclasses.dataclass(frozen=True, eq=False)
class Detection:
    caption: str
    mask: np.ndarray  # bool [H, W]


@dataclasses.dataclass(frozen=True, eq=False)
class AirObject:
    name: str
    box: geometry.Box
    mask: np.ndarray  # bool [H, W]


def lift_objects(frame: Frame, detections: Sequence[Detection], report: rep.BuildReport) -> list[AirObject]:
    """Proxy boxes of the detections; a detection with a wrong-size mask or too little depth is skipped and counted."""
    h, w = frame.depth_mm.shape
    objects = []
    for i, det in enumerate(detections):
        where = f"{frame.id}: detection {i} ({det.caption!r})"
        if det.mask.shape != (h, w):
            report.skip(rep.MASK_SIZE, f"{where}: mask {det.mask.shape[::-1]} vs image {(w, h)}")
            continue
        lifted = geometry.lift_mask(det.mask, frame.depth_mm, frame.intrinsics)
        if len(lifted) < MIN_LIFTED:
            report.skip(rep.NO_DEPTH_UNDER_OBJECT, f"{where}: {len(lifted)} pixels with depth (< {MIN_LIFTED})")
            continue
        objects.append(AirObject(det.caption, geometry.proxy_box(lifted), det.mask))
    report.keep("objects", len(objects))
    return objects


def objects_meta(objects: Sequence[AirObject]) -> list[dict[str, Any]]:
    return [{"name": o.name, "box_min": o.box.lo.tolist(), "box_max": o.box.hi.tolist()} for o in objects]


# ------------------------------------------------------------------------------------------------------- checking


def check_targets(frame: Frame, objects: Sequence[AirObject], meta: dict[str, Any], uvz: np.ndarray) -> np.ndarray:
    """bool [N]: the (u, v, Z) targets satisfy the query in `meta` under the scorer's rules and are observable."""
    w, h = frame.image_size
    xyz = pts.to_camera(uvz.tolist(), (w, h), frame.intrinsics)
    anchors = meta["anchors"]
    centers = [objects[i].box.center for i in anchors]
    if len(anchors) == 2:
        ok = geometry.in_between(xyz, centers[0], centers[1], *BETWEEN, CORRIDOR_M)
    else:
        ok = geometry.in_cone(xyz, centers[0], np.asarray(meta["direction"]), CONE_DEG)
    ok &= geometry.is_free(xyz, [o.box for o in objects], referenced=set(anchors), margin_m=FREE_MARGIN_M)
    if "distance_m" in meta:
        c = objects[meta.get("distance_from", anchors[0])].box.center
        ok &= np.abs(np.linalg.norm(xyz - c, axis=-1) - meta["distance_m"]) <= DISTANCE_TOL_M
    rows, cols = pts.pixel_of_uv(uvz[:, 0], uvz[:, 1], w, h)
    surface = frame.depth_mm[rows, cols].astype(np.int64)
    explained = np.any([o.mask[rows, cols] for o in objects], axis=0)
    ok &= (surface == 0) | (uvz[:, 2] <= surface + HIDDEN_TOL_MM) | explained
    return ok


def _quantise(frame: Frame, p: np.ndarray) -> np.ndarray | None:
    """Camera point [3] -> (u, v, Z) [1, 3], or None when it is outside the image or the uint16 depth range."""
    if not geometry.in_frustum(p[None], frame.intrinsics, frame.image_size)[0] or not 0.001 <= p[2] <= 65.535:
        return None
    return pts.from_camera(p[None], frame.image_size, frame.intrinsics)


def _jitter(d: np.ndarray, max_deg: float, rng: np.random.Generator) -> np.ndarray:
    """`d` turned by up to `max_deg` about a random perpendicular axis (unit vector)."""
    e = np.cross(d, rng.normal(size=3))
    e /= np.linalg.norm(e)
    a = np.deg2rad(rng.uniform(0, max_deg))
    return np.cos(a) * d + np.sin(a) * e


# ------------------------------------------------------------------------------------------------------- wording

_DIRECTION = (
    "Point to a free spot {rel} the {a}.",
    "Give a point in the air {rel} the {a}.",
    "Where is there empty space {rel} the {a}?",
    "Mark a location {rel} the {a}.",
)
_OFFSET = (
    "Point to the spot {dist} {rel} the {a}.",
    "Give the point {dist} {rel} the centre of the {a}.",
    "Where is the point {dist} {rel} the {a}?",
)
_BODY = (
    "Point to the spot {k} {rel} the {a}.",
    "Mark the point {k} {rel} the {a}, measured in the {a}'s own size.",
)
_BETWEEN = (
    "Point to a free spot between the {a} and the {b}.",
    "Give a point in the air between the {a} and the {b}.",
    "Where is the empty space between the {a} and the {b}?",
)
_BETWEEN_OFFSET = (
    "Point to the spot between the {a} and the {b} that is {dist} from the {a}.",
    "Between the {a} and the {b}, mark the point {dist} away from the {a}.",
)
_BODY_WORDS = {
    1.0: "one body length",
    1.5: "one and a half body lengths",
    2.0: "two body lengths",
    3.0: "three body lengths",
}


def relation_phrase(d: np.ndarray) -> str:
    """ "to the left of", "above and behind", ... for a direction (geometry.direction_words with prepositions)."""
    words = geometry.direction_words(d)
    return words.replace("left", "to the left of").replace("right", "to the right of")


def _distance_text(metres: float, rng: np.random.Generator) -> str:
    cm = round(metres * 100)
    return (f"{cm} cm", f"{cm} centimetres", f"{cm / 100:.2f} m")[int(rng.integers(3))]


# ------------------------------------------------------------------------------------------------------- queries


def _query(
    frame: Frame, objects: Sequence[AirObject], subtype: str, rng: np.random.Generator
) -> tuple[dict[str, Any], str, np.ndarray] | None:
    """One (meta, question, uvz [N, 3]) of `subtype`, or None when no valid target was found."""
    names = [o.name for o in objects]
    unique = [i for i, n in enumerate(names) if names.count(n) == 1]  # an ambiguous caption cannot be an anchor
    pick = lambda seq: seq[int(rng.integers(len(seq)))]
    meta: dict[str, Any] = {"objects": objects_meta(objects)}
    if subtype in ("direction", "direction_offset", "body_length"):
        if not unique:
            return None
        a = pick(unique)
        d = geometry.DIRECTIONS[int(rng.integers(len(geometry.DIRECTIONS)))]
        c, bl = objects[a].box.center, objects[a].box.body_length
        meta |= {"anchors": [a], "direction": d.tolist()}
        words = {"a": names[a], "rel": relation_phrase(d)}
        if subtype == "direction":
            radius = lambda: bl + rng.uniform(0.04, 0.2)
            question = pick(_DIRECTION).format(**words)
        elif subtype == "direction_offset":
            r = float(np.ceil(bl * 100 + 3) / 100 + int(rng.integers(0, 25)) / 100)
            meta["distance_m"] = r
            radius = lambda: r
            question = pick(_OFFSET).format(dist=_distance_text(r, rng), **words)
        else:
            k = pick(list(_BODY_WORDS))
            meta |= {"distance_m": k * bl, "body_lengths": k}
            radius = lambda: k * bl
            question = pick(_BODY).format(k=_BODY_WORDS[k], **words)
        candidate = lambda: c + radius() * _jitter(d, 10.0, rng)
    else:
        pairs = [(i, j) for i in unique for j in unique if i != j]
        rng.shuffle(pairs)
        pairs = [(i, j) for i, j in pairs if np.linalg.norm(objects[j].box.center - objects[i].box.center) > 0.08]
        if not pairs:
            return None
        a, b = pairs[0]
        ca, cb = objects[a].box.center, objects[b].box.center
        seg = cb - ca
        meta |= {"anchors": [a, b]}
        words = {"a": names[a], "b": names[b]}
        if subtype == "between":
            question = pick(_BETWEEN).format(**words)

            def candidate():
                off = np.cross(seg, rng.normal(size=3))
                return ca + rng.uniform(0.3, 0.7) * seg + rng.uniform(0, 0.03) * off / np.linalg.norm(off)

        else:
            length = float(np.linalg.norm(seg))
            r = round(rng.uniform(0.25, 0.75) * length, 2)
            meta |= {"distance_m": r, "distance_from": a}
            question = pick(_BETWEEN_OFFSET).format(dist=_distance_text(r, rng), **words)
            candidate = lambda: ca + r * seg / length
    found: list[np.ndarray] = []
    want = int(rng.integers(1, 4))
    for _ in range(TRIES):
        uvz = _quantise(frame, candidate())
        if uvz is not None and check_targets(frame, objects, meta, uvz)[0]:
            if not any((uvz[0] == f).all() for f in found):
                found.append(uvz[0])
            if len(found) == want:
                break
    return (meta, question, np.array(found)) if found else None


def frame_queries(
    frame: Frame, objects: Sequence[AirObject], rng: np.random.Generator, prefix: str, report: rep.BuildReport
) -> list[QA]:
    """One query per subtype where the frame allows it (a subtype without a valid target is counted as skipped)."""
    if not objects:
        report.skip(rep.NO_QUERY, f"{frame.id}: air queries need at least one lifted object")
        return []
    out = []
    for subtype in SUBTYPES:
        # A drawn anchor / direction may leave no valid target (e.g. "below" points into the table): redraw a few times.
        made = next((m for m in (_query(frame, objects, subtype, rng) for _ in range(4)) if m is not None), None)
        if made is None:
            report.skip(rep.NO_QUERY, f"{frame.id}: air {subtype}")
            continue
        meta, question, uvz = made
        out.append(QA(f"{prefix}-{subtype}", "air", subtype, question, pts.format_points(uvz.tolist()), uvz, meta))
    return out
