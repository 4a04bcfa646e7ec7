"""Touchable QA: surface points lifted to (u, v, Z) through the depth map (paper §3.1, Table 1 subtypes).

A (u, v) answer denotes the pixel (column floor(u·W/1000), row floor(v·H/1000)) — the pixel the scorer reads — so
Z is always the depth of *that* pixel. Synthetic targets (mask pixels) and external annotations (pixel coordinates)
are quantised by the same rule, `points.uv_of_pixel`, so that an annotated pixel reads back as itself.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sp_jax import points as pts
from sp_jax.data_engine import scenes
from sp_jax.data_engine.frames import QA, Frame

SUBTYPES = ("object_detection", "object_pointing", "object_affordance", "object_reference", "region_reference")
# RoboAfford-Eval categories: object affordance prediction, object affordance recognition (object reference), spatial
# affordance localisation (region reference).
CATEGORY = {
    "object_detection": "OAR",
    "object_pointing": "OAR",
    "object_reference": "OAR",
    "object_affordance": "OAP",
    "region_reference": "SAL",
}
MIN_PIXELS = 12  # a target region smaller than this is too small to point at reliably


def lift(xy: np.ndarray, depth_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates `xy [N, 2]` (x = column, y = row, inside the image) -> `(uvz int [N, 3], valid bool [N])`.

    (x, y) denotes the pixel it falls in (an integer annotation: that pixel), quantised with `points.uv_of_pixel`; Z is
    the depth at the pixel the resulting (u, v) reads back; `valid` is False where that depth is 0.
    """
    h, w = depth_mm.shape
    cols, rows = pts.pixel_of_point(xy[:, 0], xy[:, 1], w, h)
    u, v = pts.uv_of_pixel(cols, rows, w, h)
    rows, cols = pts.pixel_of_uv(u, v, w, h)
    z = depth_mm[rows, cols].astype(np.int64)
    return np.stack([u, v, z], axis=-1), z > 0


def sample_in_mask(mask: np.ndarray, depth_mm: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Up to `n` distinct (u, v, Z) [n, 3] whose pixels lie in `mask` with valid depth (fewer if the mask is small)."""
    h, w = mask.shape
    rows, cols = np.nonzero(mask & (depth_mm > 0))
    u, v = pts.uv_of_pixel(cols, rows, w, h)
    # For W > 1000 some columns have no u of their own (u steps over them): drop those.
    back_rows, back_cols = pts.pixel_of_uv(u, v, w, h)
    idx = np.flatnonzero((back_cols == cols) & (back_rows == rows))
    pick = rng.choice(idx, size=min(n, idx.size), replace=False)
    return np.stack([u[pick], v[pick], depth_mm[rows[pick], cols[pick]].astype(np.int64)], axis=-1)


def _qa(qid: str, subtype: str, question: str, uvz: np.ndarray, mask: np.ndarray) -> QA:
    return QA(
        id=qid,
        kind="touchable",
        subtype=subtype,
        question=question,
        answer=pts.format_points(uvz.tolist()),
        points=uvz,
        meta={"category": CATEGORY[subtype], "mask": mask},
    )


# ---------------------------------------------------------------------------------------------- synthetic scenes

_POINT = ("Point to the {x}.", "Where is the {x}? Answer with points.", "Locate the {x} in the image.")
_DETECT = ("Point to every {x} in the image.", "Locate all the {xs}.", "Mark each {x} on the table.")
_REFER = ("Point to the {x}.", "Which object is the {x}? Point to it.", "Find the {x}.")
_REGION = (
    "Point to the free table area between the {a} and the {b}.",
    "Mark some vacant spots on the table between the {a} and the {b}.",
)
_VACANT = ("Point to empty spots on the table.", "Where is there free space on the table to put something down?")
_PART = {
    ("box", scenes.PART_TOP): ("Point to the top face of the {x}.", "Where would you press down on the {x}?"),
    ("cylinder", scenes.PART_TOP): ("Point to the top of the {x}.", "Mark the upper end of the {x}."),
    ("cylinder", scenes.PART_SIDE): (
        "Where would you grasp the {x}? Point to its side.",
        "Point to the side of the {x}.",
    ),
}


def _plural(word: str) -> str:
    return word + "es" if word == "box" else word + "s"


def _table_xy(scene: scenes.Scene, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """World (x, y) [N, 2] of table pixels (from depth, as a sensor would see them)."""
    fx, fy, cx, cy = scene.intrinsics
    z = scene.depth_mm[rows, cols] / 1000.0
    cam = np.stack([(cols - cx) * z / fx, (rows - cy) * z / fy, z], axis=-1)
    return (cam @ scene.cam_to_world[:3, :3].T + scene.cam_to_world[:3, 3])[:, :2]


def scene_queries(scene: scenes.Scene, rng: np.random.Generator, prefix: str) -> list[QA]:
    """At most one query of each subtype on `scene` (a subtype is left out when the scene offers no clear target)."""
    h, w = scene.depth_mm.shape
    visible = [k for k in range(len(scene.objects)) if scene.mask(k).sum() >= MIN_PIXELS]
    out: list[QA] = []

    def add(subtype: str, templates: tuple[str, ...], mask: np.ndarray, uvz: np.ndarray, **names: str) -> None:
        if len(uvz):
            question = templates[int(rng.integers(len(templates)))].format(**names)
            out.append(_qa(f"{prefix}-{subtype}", subtype, question, uvz, mask))

    n_pts: Callable[[], int] = lambda: int(rng.integers(1, 5))
    if visible:  # pointing: one object by its caption
        k = visible[int(rng.integers(len(visible)))]
        add(
            "object_pointing",
            _POINT,
            scene.mask(k),
            sample_in_mask(scene.mask(k), scene.depth_mm, n_pts(), rng),
            x=scene.objects[k].caption,
        )

    by_shape: dict[str, list[int]] = {}
    for k in visible:
        by_shape.setdefault(scene.objects[k].shape, []).append(k)
    multi = [s for s, ks in by_shape.items() if len(ks) >= 2]
    if multi:  # detection: one point on every instance of a shape
        shape = multi[int(rng.integers(len(multi)))]
        mask = np.isin(scene.object_id, by_shape[shape])
        uvz = np.concatenate([sample_in_mask(scene.mask(k), scene.depth_mm, 1, rng) for k in by_shape[shape]])
        add("object_detection", _DETECT, mask, uvz, x=shape, xs=_plural(shape))

    # Reference: a superlative among the visible objects (of one shape when it repeats), only with a clear winner.
    candidates = []
    for group, noun in [(visible, "object")] + [(by_shape[s], s) for s in multi]:
        cols = np.array([np.nonzero(scene.mask(k))[1].mean() for k in group]) if group else np.zeros(0)
        z = np.array([np.median(scene.depth_mm[scene.mask(k)]) for k in group]) if group else np.zeros(0)
        phrases = (
            (f"leftmost {noun}", cols, 0.1 * w),
            (f"rightmost {noun}", -cols, 0.1 * w),
            (f"{noun} nearest to the camera", z, 60),  # mm
            (f"{noun} farthest from the camera", -z, 60),
        )
        for phrase, key, gap in phrases:
            if len(group) >= 2:
                order = np.argsort(key)
                if key[order[1]] - key[order[0]] >= gap:
                    candidates.append((phrase, group[order[0]]))
    if candidates:
        name, k = candidates[int(rng.integers(len(candidates)))]
        add(
            "object_reference",
            _REFER,
            scene.mask(k),
            sample_in_mask(scene.mask(k), scene.depth_mm, n_pts(), rng),
            x=name,
        )

    parts = [
        (k, p)
        for k in visible
        for p in (scenes.PART_TOP, scenes.PART_SIDE)
        if (scene.objects[k].shape, p) in _PART and (scene.mask(k) & (scene.part == p)).sum() >= MIN_PIXELS
    ]
    if parts:  # affordance: a part of one object
        k, p = parts[int(rng.integers(len(parts)))]
        mask = scene.mask(k) & (scene.part == p)
        add(
            "object_affordance",
            _PART[(scene.objects[k].shape, p)],
            mask,
            sample_in_mask(mask, scene.depth_mm, n_pts(), rng),
            x=scene.objects[k].caption,
        )

    # Region: visible table between two objects (a corridor of 4 cm around the middle half of their base segment),
    # or, failing that, table at least 5 cm from every object.
    rows, cols = np.nonzero(scene.table & (scene.depth_mm > 0))
    if rows.size:
        xy = _table_xy(scene, rows, cols)
        bases = np.array([p.base_xy for p in scene.objects])
        clearance = (
            np.linalg.norm(xy[:, None] - bases[None], axis=-1)
            - np.array([np.hypot(p.half[0], p.half[1]) for p in scene.objects])[None]
        )
        pairs = [(a, b) for i, a in enumerate(visible) for b in visible[i + 1 :]]
        rng.shuffle(pairs)
        for a, b in pairs:
            seg = bases[b] - bases[a]
            t = (xy - bases[a]) @ seg / (seg @ seg)
            off = np.linalg.norm(xy - bases[a] - t[:, None] * seg, axis=-1)
            keep = (t >= 0.25) & (t <= 0.75) & (off <= 0.04) & (clearance.min(axis=1) >= 0.01)
            if keep.sum() >= MIN_PIXELS:
                mask = np.zeros((h, w), bool)
                mask[rows[keep], cols[keep]] = True
                add(
                    "region_reference",
                    _REGION,
                    mask,
                    sample_in_mask(mask, scene.depth_mm, n_pts(), rng),
                    a=scene.objects[a].caption,
                    b=scene.objects[b].caption,
                )
                break
        else:
            keep = clearance.min(axis=1) >= 0.05
            if keep.sum() >= MIN_PIXELS:
                mask = np.zeros((h, w), bool)
                mask[rows[keep], cols[keep]] = True
                add("region_reference", _VACANT, mask, sample_in_mask(mask, scene.depth_mm, n_pts(), rng))
    return out


def frame_of(scene: scenes.Scene, frame_id: str) -> Frame:
    return Frame(frame_id, scene.rgb, scene.depth_mm, scene.intrinsics)
