"""Does a model use its images? Answer cross-entropy with own vs another scene's image; feature scales; location probes.

A pointing model that reads the image predicts a query's reference answer better from that query's own image than
from an unrelated one; a model that only learned the answer format and the data set's priors does equally well with
either. `image_dependence` measures the gap in nats per answer token: the training loss (`sp_jax.train.loss`, the same
chunked cross-entropy), teacher-forced on the bench's reference answers, once with each query's image (and depth) and
once with those of a query from a different image. `HeldOut` builds those batches once and evaluates any parameters
(the demo's learning curves every N steps).

Three diagnostics say *why* a model does not read its image, or reads it too coarsely:
- `feature_rms`: the scale of the image / depth features where they enter the LM vs the text embeddings around them.
- `location_probe`: whether each merged image token's place in the image (and, for depth, its depth) is linearly
  decodable from the tower's merged features, by ridge regression fitted on half the images, R² on the other half.
  The LM's rotary positions rotate queries and keys only, so an answer can copy a location from the image only if
  the features themselves carry it.
- `cell_oracle_answers`: the touchable score of an oracle that resolves the image only to cells of a given size (a
  merged image token's), the bound on Acc2D for a model that finds the right token and points at its centre.
- `localisation`: where a model's touchable points land when they miss: how their place follows the target's
  (correlation, spread) and how far from the mask they fall, beside the same numbers of the centre baseline.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from sp_jax import points, sharding
from sp_jax.eval import bench as bench_lib
from sp_jax.eval.bench import Query
from sp_jax.eval.metrics import QueryResult
from sp_jax.eval.run import filled, model_input
from sp_jax.input_pipeline import processor as processor_lib
from sp_jax.models import model as model_lib
from sp_jax.models.adapter import build_model
from sp_jax.models.batch import Batch
from sp_jax.sampler import Request, request_batch
from sp_jax.train.loss import loss_sums


def other_image_index(queries: Sequence[Query]) -> list[int]:
    """For query i, the first query at or after i + N/2 (cyclically) whose image file differs from i's."""
    n = len(queries)
    out = []
    for i, q in enumerate(queries):
        order = [(i + n // 2 + k) % n for k in range(n)]
        j = next((j for j in order if queries[j].image != q.image), None)
        if j is None:
            raise ValueError(f"image dependence needs queries on at least two images; all use {q.image}")
        out.append(j)
    return out


def paired_batches(
    model_config: Any, queries: Sequence[Query], processor_config: Any, batch_size: int = 8, fill: bool = False
) -> list[tuple[Batch, Batch]]:
    """(own, other) batches of `batch_size` queries: each query's reference answer with its own image (and depth),
    then with the image of `other_image_index`. Every image must have the processor's fixed size, so both batches
    of a pair have identical token sequences. With `fill`, a last partial batch is `filled` up to `batch_size` rows
    with copies of its last query whose loss mask is zero: every batch has one shape and the copies add to no loss."""
    if processor_config.image_size is None:
        raise ValueError("processor_config.image_size: image dependence needs one fixed image size")
    processor = processor_lib.Processor(model_config, processor_config)
    h, w = processor_config.image_size
    patches = (h // model_config.vision.patch_size) * (w // model_config.vision.patch_size)
    inputs = [model_input(q) for q in queries]

    def request(i: int, image_of: int) -> Request:
        q, img = queries[i], inputs[image_of]
        if q.answer is None:
            raise ValueError(f"bench query {q.id!r}: no reference answer to score the image dependence with")
        return Request(img.rgb, img.depth_mm, q.question, img.intrinsics, q.answer)

    def collate(requests: list[Request], real: int) -> Batch:
        batch = request_batch(processor, requests, "right", processor_config.max_length, len(requests) * patches)
        return batch.replace(loss_mask=np.where(np.arange(len(requests))[:, None] < real, batch.loss_mask, 0))

    others = other_image_index(queries)
    pairs = []
    for start in range(0, len(queries), batch_size):
        idx = list(range(start, min(start + batch_size, len(queries))))
        real = len(idx)
        if fill:
            idx = filled(idx, batch_size)
        own = collate([request(i, i) for i in idx], real)
        pairs.append((own, collate([request(i, others[i]) for i in idx], real)))
    return pairs


@functools.cache
def _loss_sums_fn(
    model_config: Any, logits_chunk: int, mesh: Mesh | None
) -> Callable[[Any, Batch], tuple[jax.Array, dict]]:
    """The jitted teacher-forced loss sums. On a mesh it is traced under the logical-axis rules, as the train step
    is (the models' activation constraints act), with the supervised rows gathered within each batch shard."""
    fns = build_model(model_config)
    groups = 1 if mesh is None else sharding.batch_shard_count(mesh)

    def sums(params: Any, batch: Batch) -> tuple[jax.Array, dict]:
        with sharding.logical_rules(mesh):
            return loss_sums(fns, params, batch, groups=groups, chunk=logits_chunk)

    return jax.jit(sums)


class HeldOut:
    """Teacher-forced answer loss of fixed queries with own vs other images, for any parameters. The batches are
    built once (`paired_batches`, filled: every batch `batch_size` rows), and one jitted program per (model config,
    chunk, mesh) serves every `HeldOut` of that model: the demo's learning curves and its final evaluation compile it
    once. Parameters sharded over a mesh (a training state's) are evaluated there: the batches split over its batch
    axes (`batch_size` must divide them) and the loss traced under its logical rules (`_loss_sums_fn`,
    `sharding.params_mesh`)."""

    def __init__(
        self,
        model_config: Any,
        queries: Sequence[Query],
        processor_config: Any,
        batch_size: int = 8,
        logits_chunk: int = 64,
    ):
        self.pairs = paired_batches(model_config, queries, processor_config, batch_size, fill=True)
        self._model_config, self._logits_chunk = model_config, logits_chunk
        self._placed: dict[Mesh, list[tuple[Batch, Batch]]] = {}

    def __call__(self, params: Any) -> dict[str, float]:
        """own_ce / other_ce (nats per answer token), gap = other - own, token_accuracy (own images), tokens."""
        mesh = sharding.params_mesh(params)
        sums = _loss_sums_fn(self._model_config, self._logits_chunk, mesh)
        pairs = self.pairs
        if mesh is not None:
            if mesh not in self._placed:
                self._placed[mesh] = [tuple(sharding.shard_batch(b, mesh) for b in pair) for pair in self.pairs]
            pairs = self._placed[mesh]
        totals = {"own": 0.0, "other": 0.0, "correct": 0.0, "tokens": 0.0}
        for own, other in pairs:
            ce, aux = sums(params, own)
            totals["own"] += float(ce)
            totals["correct"] += float(aux["correct"])
            totals["tokens"] += float(aux["tokens"])
            totals["other"] += float(sums(params, other)[0])
        n = totals["tokens"]
        own, other = totals["own"] / n, totals["other"] / n
        return {
            "own_ce": own,
            "other_ce": other,
            "gap": other - own,
            "token_accuracy": totals["correct"] / n,
            "tokens": n,
        }


def image_dependence(
    model_config: Any,
    params: Any,
    queries: Sequence[Query],
    processor_config: Any,
    batch_size: int = 8,
    logits_chunk: int = 64,
) -> dict[str, float]:
    """Mean answer-token cross-entropy (nats) with own vs other images, their gap (other - own), the own images'
    token accuracy and the token and query counts."""
    held_out = HeldOut(model_config, queries, processor_config, batch_size, logits_chunk)
    return held_out(params) | {"queries": len(queries)}


def summary(result: dict[str, float]) -> str:
    """One line for a report."""
    return (
        f"answer CE {result['own_ce']:.4f} nats/token with each query's own image, {result['other_ce']:.4f} with "
        f"another scene's: gap {result['gap']:+.5f} over {result['tokens']:.0f} tokens"
    )


# ----------------------------------------------------------------------------------------------------------------------
# Why (not): feature scales and linear probes.


@functools.cache
def _embed_fn(model_config: Any) -> Callable[[Any, Batch], jax.Array]:
    module = model_lib.SpatialPointModel(model_config)
    return jax.jit(lambda p, b: module.apply({"params": p}, b, method="embed")[0])


@functools.cache
def _merged_fn(model_config: Any, tower: str) -> Callable[[Any, Batch], jax.Array]:
    module = model_lib.SpatialPointModel(model_config)
    return jax.jit(lambda p, x: module.apply({"params": p}, x, method=lambda m, x: getattr(m, tower)(x)[0]))


def feature_rms(model_config: Any, params: Any, batch: Batch) -> dict[str, float]:
    """RMS of the LM's input rows [B, T, D]: image features (`rgb_rms`), depth features (`depth_rms`, with depth),
    and the text token embeddings around them (`text_rms`), over the real tokens of the rows with a supervised token
    (a filled batch's copies are left out), so `batch` must be teacher-forced (`paired_batches`): a prompt-only batch
    has none."""
    embeds = np.asarray(_embed_fn(model_config)(params, batch))
    ids, real = np.asarray(batch.input_ids), np.asarray(batch.attention_mask) > 0
    if batch.loss_mask is not None:
        real &= (np.asarray(batch.loss_mask) > 0).any(-1, keepdims=True)
    kinds = {"rgb_rms": ids == model_config.image_token_id}
    if model_config.depth.enabled:
        kinds["depth_rms"] = ids == model_config.depth.pad_token_id
    kinds["text_rms"] = real & ~np.logical_or.reduce(list(kinds.values()))
    return {k: float(np.sqrt(np.mean(np.square(embeds[m].astype(np.float64))))) for k, m in kinds.items() if m.any()}


def merged_features(model_config: Any, params: Any, batch: Batch, key: str = "rgb") -> np.ndarray:
    """The tower's merged tokens of `batch.<key>`'s real images, [M, D] in image order (row-major per image)."""
    tower = "depth_visual" if key == "depth" and model_config.depth.tower == "dual" else "visual"
    images = getattr(batch, key)
    merged = _merged_fn(model_config, tower)(params, images)
    real = np.asarray(images["segment_ids"])[:: model_config.vision.merge_unit] != 0
    return np.asarray(merged, np.float64)[real]


def ridge_r2(features: np.ndarray, targets: np.ndarray, groups: np.ndarray, alpha: float = 1e-2) -> np.ndarray:
    """Held-out R² per target column of a ridge regression: fitted on the rows of even `groups` (images), scored on
    odd ones, so a probe cannot memorise an image. features [N, D], targets [N, K] -> [K]."""
    fit, test = groups % 2 == 0, groups % 2 == 1
    mean, std = features[fit].mean(0), features[fit].std(0) + 1e-8
    x = (features - mean) / std
    x = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    a = x[fit].T @ x[fit] + alpha * fit.sum() * np.eye(x.shape[1])
    w = np.linalg.solve(a, x[fit].T @ targets[fit])
    residual = ((x[test] @ w - targets[test]) ** 2).sum(0)
    total = ((targets[test] - targets[test].mean(0)) ** 2).sum(0)
    return 1.0 - residual / np.maximum(total, 1e-12)


def location_probe(model_config: Any, params: Any, batches: Sequence[Batch]) -> dict[str, float]:
    """Linear decodability (held-out R²) from each merged token's features of its column and row in the image
    (`rgb_col`, `rgb_row`) and, with depth, from the depth tower's features of the same (`depth_col`, `depth_row`)
    and of the token's mean depth-image value (`depth_value`: the mean of its normalised depth pixels)."""
    unit = model_config.vision.merge_unit
    m = model_config.vision.spatial_merge_size
    out: dict[str, float] = {}
    for key in ("rgb", "depth") if model_config.depth.enabled else ("rgb",):
        feats, targets, groups = [], [], []
        for b, batch in enumerate(batches):
            feats.append(merged_features(model_config, params, batch, key))
            images = getattr(batch, key)
            segments = np.asarray(images["segment_ids"])
            real = segments[::unit] != 0
            block = np.asarray(images["positions"])[::unit][real] // m  # (row, col) of each merged token
            value = np.asarray(images["pixel_values"]).reshape(len(segments) // unit, -1)[real].mean(1)
            image = segments[::unit][real] + 1000 * b
            span = np.stack(
                [np.maximum.reduceat(block[:, i], np.unique(image, return_index=True)[1]) for i in (0, 1)], 1
            )
            span = np.maximum(span[np.unique(image, return_inverse=True)[1]], 1)
            targets.append(np.stack([block[:, 1] / span[:, 1], block[:, 0] / span[:, 0], value], 1))
            groups.append(image)
        r2 = ridge_r2(np.concatenate(feats), np.concatenate(targets), np.concatenate(groups))
        out |= {f"{key}_col": float(r2[0]), f"{key}_row": float(r2[1])}
        if key == "depth":
            out["depth_value"] = float(r2[2])
    return out


def cell_oracle_answers(queries: Sequence[Query], cell: int) -> dict[str, str]:
    """{query id: answer} of an oracle that sees each touchable query's image only as `cell` x `cell`-pixel cells: it
    points at the centre pixel of the cell its target mask covers most, at that pixel's reference depth (no Z where
    the reference has none). Air queries get no answer.

    Scored by `metrics.score`, its Acc2D bounds a model whose image tokens each cover one cell (`patch_size x
    spatial_merge_size` pixels of the model's input image) and that localises to the right token but no finer: a
    target smaller than a cell, or off its centre, needs sub-token precision from the features. Exact for benches at
    the model's input size with the "floor" pixel rule (the synthetic bench)."""
    answers = {}
    for q in queries:
        if q.kind != "touchable":
            continue
        mask = bench_lib.load_mask(q)
        h, w = mask.shape
        rows, cols = -(-h // cell), -(-w // cell)
        padded = np.zeros((rows * cell, cols * cell), bool)
        padded[:h, :w] = mask
        i, j = np.unravel_index(padded.reshape(rows, cell, cols, cell).sum((1, 3)).argmax(), (rows, cols))
        row, col = min(int(i) * cell + cell // 2, h - 1), min(int(j) * cell + cell // 2, w - 1)
        u, v = points.uv_of_pixel(col, row, w, h)
        z = int(bench_lib.load_depth(q)[row, col]) if q.depth_ref is not None else 0
        answers[q.id] = points.format_points([(int(u), int(v), z if z > 0 else None)])
    return answers


def _correlation(a: np.ndarray, b: np.ndarray) -> float | None:
    """Pearson correlation; None where either side is constant (a model that gives one place for every query)."""
    if len(a) < 2 or a.std() == 0 or b.std() == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def localisation(results: Sequence[QueryResult]) -> dict[str, Any]:
    """How a model's touchable points follow their targets, over the touchable queries of scored `results`.

    Per query, the mean (u, v) of its predicted points against the mean of its reference answer's points:
    - `u_corr`, `v_corr`: their Pearson correlation over the queries (None for a constant answer such as the centre);
    - `spread`: the predicted means' standard deviation over the reference means', per axis, averaged. 1 where the
      answers range as widely as the targets, 0 for one answer everywhere: an unsure model that hedges towards the
      middle of the targets has a correlation above 0 and a spread well below 1;
    - `median_px_to_mask`, `mean_px_to_mask`: per predicted point inside the image, the distance in pixels from the
      pixel it is scored at (`PointResult.pixel`) to the nearest pixel of the target mask (0 inside).
    `queries` counts the queries with a reference point and at least one predicted point.
    """
    predicted, reference, distances = [], [], []
    for r in results:
        q = r.query
        if q.kind != "touchable":
            continue
        ys, xs = np.nonzero(bench_lib.load_mask(q))
        for p in r.points:  # the parsed points at the pixels `metrics.score` scored them at
            if p.pixel is not None and not p.z_out_of_range and len(ys):
                distances.append(float(np.sqrt(np.min((ys - p.pixel[0]) ** 2 + (xs - p.pixel[1]) ** 2))))
        ref = points.parse(q.answer).points if q.answer is not None else []
        if r.parsed.points and ref:
            predicted.append(np.mean([p[:2] for p in r.parsed.points], axis=0))
            reference.append(np.mean([p[:2] for p in ref], axis=0))
    pred, ref = np.reshape(predicted, (-1, 2)), np.reshape(reference, (-1, 2))
    spread = None
    if len(ref) >= 2 and (ref.std(axis=0) > 0).all():
        spread = float(np.mean(pred.std(axis=0) / ref.std(axis=0)))
    return {
        "u_corr": _correlation(pred[:, 0], ref[:, 0]),
        "v_corr": _correlation(pred[:, 1], ref[:, 1]),
        "spread": spread,
        "median_px_to_mask": float(np.median(distances)) if distances else None,
        "mean_px_to_mask": float(np.mean(distances)) if distances else None,
        "queries": len(pred),
        "points": len(distances),
    }
