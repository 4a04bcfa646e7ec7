"""QA pairs -> TFDS samples and bench lines; the synthetic data set (scenes -> touchable + air QA)."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from sp_jax.data_engine import air, scenes, touchable
from sp_jax.data_engine import report as rep
from sp_jax.data_engine.frames import QA, Frame, rle_encode
from sp_jax.eval import bench as bench_lib


def to_sample(frame: Frame, qa: QA) -> dict[str, Any]:
    """The TFDS sample of `qa` (input_pipeline.tfds_builder): the touchable mask goes into meta as COCO RLE."""
    meta = dict(qa.meta)
    if "mask" in meta:  # touchable queries with a valid-region mask (lifted external data has none)
        meta["mask"] = rle_encode(meta["mask"])
    return {
        "id": qa.id,
        "rgb": frame.rgb,
        "depth_mm": frame.depth_mm,
        "intrinsics": np.asarray(frame.intrinsics, np.float32),
        "kind": qa.kind,
        "subtype": qa.subtype,
        "question": qa.question,
        "answer": qa.answer,
        "points": np.asarray(qa.points, np.int32).reshape(-1, 3),
        "meta": json.dumps(meta, sort_keys=True),
    }


_SAFE_STEM = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,100}")


def file_stem(record_id: str) -> str:
    """A file name for `record_id` that stays inside its folder: the id itself when it is plain (letters, digits,
    `_.-`, not starting with a dot), else the id with every other character replaced by `_` plus a hash of the id (so
    two different ids never share a file)."""
    if _SAFE_STEM.fullmatch(record_id) and ".." not in record_id:
        return record_id
    plain = re.sub(r"[^A-Za-z0-9_-]", "_", record_id)[:80].strip("_") or "id"
    return f"{plain}-{hashlib.sha256(record_id.encode()).hexdigest()[:10]}"


class BenchWriter:
    """Writes `bench.jsonl` (issue 5's format) plus its images/, depth/ and masks/ files under `root`; the file
    names come from `file_stem` of the frame and query ids, so every file lands under `root`."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        for sub in ("images", "depth", "masks"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        self.records: list[dict[str, Any]] = []

    def add(self, frame: Frame, qas: list[QA]) -> None:
        image, depth = f"images/{file_stem(frame.id)}.png", f"depth/{file_stem(frame.id)}.png"
        bench_lib.save_depth(self.root / depth, frame.depth_mm)
        Image.fromarray(frame.rgb).save(self.root / image)
        w, h = frame.image_size
        for qa in qas:
            line: dict[str, Any] = {"id": qa.id, "kind": qa.kind}
            if qa.kind == "touchable":
                mask = f"masks/{file_stem(qa.id)}.png"
                bench_lib.save_mask(self.root / mask, qa.meta["mask"])
                line |= {
                    "category": qa.meta["category"],
                    "subtype": qa.subtype,
                    "image": image,
                    "image_size": [w, h],
                    "mask": mask,
                    "depth_ref": depth,
                }
            else:
                line |= {
                    "subtype": qa.subtype,
                    "image": image,
                    "image_size": [w, h],
                    "depth": depth,
                    "intrinsics": list(frame.intrinsics),
                    **qa.meta,
                }
            line |= {"question": qa.question, "answer": qa.answer}
            self.records.append(line)

    def close(self) -> Path:
        """Validate every line with the evaluation's own loader and write the file."""
        path = self.root / "bench.jsonl"
        bench_lib.write_bench(path, self.records)
        return path


def scene_qas(scene_seed: int, size: tuple[int, int], report: rep.BuildReport | None = None) -> tuple[Frame, list[QA]]:
    """The frame and all QA pairs of one synthetic scene: touchable queries from its exact masks and parts, air
    queries from its object masks treated as detections (the same path real detections take)."""
    scene = scenes.make_scene(scene_seed, size)
    frame = touchable.frame_of(scene, f"scene{scene_seed}")
    rng = np.random.default_rng(np.random.SeedSequence([scene_seed, 0xA1]))
    report = report if report is not None else rep.BuildReport()
    qas = touchable.scene_queries(scene, rng, frame.id)
    detections = [air.Detection(p.caption, scene.mask(k)) for k, p in enumerate(scene.objects)]
    objects = air.lift_objects(frame, detections, report)
    qas += air.frame_queries(frame, objects, rng, frame.id, report)
    return frame, qas


def scene_samples(scene_seed: int, size: tuple[int, int]) -> list[dict[str, Any]]:
    """TFDS samples of one scene (module-level, so a Beam worker can run it through functools.partial)."""
    frame, qas = scene_qas(scene_seed, size)
    return [to_sample(frame, qa) for qa in qas]
