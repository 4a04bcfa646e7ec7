"""Does a model use its images? The answer cross-entropy of bench queries with their own image vs another scene's.

A pointing model that reads the image predicts a query's reference answer better from that query's own image than
from an unrelated one; a model that only learned the answer format and the data set's priors does equally well with
either. `image_dependence` measures the gap in nats per answer token: the training loss (`sp_jax.train.loss`, the same
chunked cross-entropy), teacher-forced on the bench's reference answers, once with each query's image (and depth) and
once with those of a query from a different image.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sp_jax.eval.bench import Query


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


def image_dependence(
    model_config: Any,
    params: Any,
    queries: Sequence[Query],
    processor_config: Any,
    batch_size: int = 8,
    logits_chunk: int = 64,
) -> dict[str, float]:
    """Mean answer-token cross-entropy (nats) with own vs other images, their gap (other - own) and the token count.

    Every query's image must have the processor's fixed size, so both variants have identical token sequences.
    """
    import jax  # noqa: PLC0415  (the model stack is only needed here, not for scoring)

    from sp_jax.eval.run import model_input  # noqa: PLC0415
    from sp_jax.input_pipeline import processor as processor_lib  # noqa: PLC0415
    from sp_jax.models.adapter import build_model  # noqa: PLC0415
    from sp_jax.train.loss import loss_sums  # noqa: PLC0415

    if processor_config.image_size is None:
        raise ValueError("processor_config.image_size: image dependence needs one fixed image size")
    processor = processor_lib.Processor(model_config, processor_config)
    fns = build_model(model_config)
    sums = jax.jit(lambda p, b: loss_sums(fns, p, b, groups=1, chunk=logits_chunk))
    h, w = processor_config.image_size
    patches = (h // model_config.vision.patch_size) * (w // model_config.vision.patch_size)
    depth_on = model_config.depth.enabled

    def example(q: Query, image_of: Query) -> dict[str, Any]:
        if q.answer is None:
            raise ValueError(f"bench query {q.id!r}: no reference answer to score the image dependence with")
        img = model_input(image_of)
        return processor(img.rgb, img.depth_mm if depth_on else None, q.question, q.answer, img.intrinsics)

    others = other_image_index(queries)
    totals = {"own": 0.0, "other": 0.0}
    tokens = 0.0
    for start in range(0, len(queries), batch_size):
        idx = range(start, min(start + batch_size, len(queries)))
        for key, images in (("own", [queries[i] for i in idx]), ("other", [queries[others[i]] for i in idx])):
            examples = [example(queries[i], im) for i, im in zip(idx, images, strict=True)]
            batch = processor_lib.collate(
                examples, model_config.vision, processor_config.max_length, len(examples) * patches, "right",
                pad_token_id=processor.pad_id,
            )  # fmt: skip
            ce, aux = sums(params, batch)
            totals[key] += float(ce)
            if key == "own":
                tokens += float(aux["tokens"])
    own, other = totals["own"] / tokens, totals["other"] / tokens
    return {"own_ce": own, "other_ce": other, "gap": other - own, "tokens": tokens, "queries": len(queries)}


def summary(result: dict[str, float]) -> str:
    """One line for a report."""
    return (
        f"answer CE {result['own_ce']:.4f} nats/token with each query's own image, {result['other_ce']:.4f} with "
        f"another scene's: gap {result['gap']:+.5f} over {result['tokens']:.0f} tokens"
    )
