"""Packed native-resolution batches (issue 13): whole samples per row, their own positions and segments, budgets,
named errors, and exactness: a packed batch gives the per-sample losses, total loss and gradients of the same
samples run one by one unpacked (fp32, <= 1e-5 relative), with and without depth, with grad accumulation and on an
8-device mesh."""

import json

import flax.linen as nn
import grain
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tiny_lm
from jax.sharding import NamedSharding, PartitionSpec

from sp_jax import sharding
from sp_jax import tokenizer as tk
from sp_jax.configs import common, mini
from sp_jax.input_pipeline import packing, pipeline, tfds_builder
from sp_jax.input_pipeline import processor as proc
from sp_jax.models import adapter
from sp_jax.models import batch as batch_lib
from sp_jax.models import model as model_lib
from sp_jax.train import metrics, trainer
from sp_jax.train import step as st

SEQ_LEN, PATCHES, ROWS, CHUNK = 96, 64, 8, 16
# Native sizes (H, W): smart-resize keeps them (multiples of 32 within the pixel bounds), so grids differ per sample.
SIZES = [(64, 64), (64, 96), (96, 64), (32, 128), (64, 32), (32, 64), (96, 32), (32, 32)]
PCFG = proc.ProcessorConfig(image_size=None, min_pixels=32 * 32, max_pixels=96 * 96, max_length=SEQ_LEN)
DEPTH_CFG = common.model_config_from(mini.get_config())
RGB_CFG = common.model_config_from(mini.get_config("rgb_only"))


def record(i: int) -> dict:
    rng = np.random.default_rng(i)
    h, w = SIZES[i % len(SIZES)]
    return {
        "id": f"s{i}",
        "index": i,
        "rgb": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        "depth_mm": rng.integers(300, 5000, (h, w), dtype=np.uint16),
        "intrinsics": np.float32([30.0, 30.0, w / 2, h / 2]),
        "question": f"Point at object {i}." + " Far." * (i % 3),
        "answer": f"[({100 * i + 7}, {50 * i + 3}, {1000 + i})]" + " ok" * (i % 4),
    }


RECORDS = [record(i) for i in range(24)]


@pytest.fixture(scope="module")
def tokenizer():
    return tk.load_tokenizer()


def processor(cfg, tokenizer):
    return proc.Processor(cfg, PCFG, tokenizer)


def examples(cfg, tokenizer):
    p = processor(cfg, tokenizer)
    return [pipeline.ProcessRecord(p).map(r) for r in RECORDS]


def packed_rows(cfg, tokenizer, rows=ROWS):
    """The first `rows` packed rows of the records (in order, first fit over `rows` bins)."""
    p = processor(cfg, tokenizer)
    ds = grain.MapDataset.source(RECORDS).map(pipeline.ProcessRecord(p, PATCHES)).to_iter_dataset()
    ds = packing.pack(
        ds, seq_len=SEQ_LEN, patches_per_row=PATCHES, num_bins=rows, pad_token_id=p.pad_id, depth=p.depth_enabled
    )
    ds = ds.batch(rows, drop_remainder=True, batch_fn=packing.PackedCollate(cfg.vision, PATCHES))
    return next(iter(ds))


def segments_of(batch, exs):
    """{example index: (row, segment)} for every sample packed in `batch`, found by its token ids."""
    where = {}
    for b in range(batch.input_ids.shape[0]):
        for seg in np.unique(batch.attention_mask[b]):
            if seg == 0:
                continue
            ids = batch.input_ids[b][batch.attention_mask[b] == seg]
            (i,) = [i for i, e in enumerate(exs) if np.array_equal(e["input_ids"], ids)]
            where[i] = (b, seg)
    return where


def test_rows_hold_whole_samples_with_their_own_positions_and_image_segments(tokenizer):
    exs = examples(DEPTH_CFG, tokenizer)
    batch = packed_rows(DEPTH_CFG, tokenizer)
    where = segments_of(batch, exs)
    assert len(where) > ROWS  # several samples per row
    assert sorted(where) == list(range(len(where)))  # first fit in order: a prefix of the records, none split
    for i, (b, seg) in where.items():
        cols = batch.attention_mask[b] == seg
        assert np.ptp(np.flatnonzero(cols)) + 1 == cols.sum()  # contiguous
        np.testing.assert_array_equal(batch.positions[:, b, cols], exs[i]["positions"])  # as if alone
        np.testing.assert_array_equal(batch.loss_mask[b, cols], exs[i]["loss_mask"])
        np.testing.assert_array_equal(batch.targets[b, cols], exs[i]["targets"])
        for key in ("rgb", "depth"):
            pix = (
                getattr(batch, key)["segment_ids"][b] == seg
            )  # the sample's image is its own vision segment in the row
            np.testing.assert_array_equal(getattr(batch, key)["pixel_values"][b, pix], exs[i][key]["pixel_values"])
    assert batch.input_ids.shape == (ROWS, SEQ_LEN) and batch.rgb["pixel_values"].shape[:2] == (ROWS, PATCHES)
    padding = batch.attention_mask == 0
    assert (batch.positions[:, padding] == 0).all() and (batch.loss_mask[padding] == 0).all()
    model_lib.check_batch(batch, DEPTH_CFG)
    u = metrics.utilisation(batch)
    assert u["token_utilisation"] == pytest.approx(1 - padding.mean())
    seg = batch.rgb["segment_ids"]
    assert u["patch_utilisation"] == pytest.approx((seg != 0).mean())  # depth has the same patches


def test_a_sample_over_a_row_budget_is_an_error_naming_the_record(tokenizer):
    p = proc.Processor(RGB_CFG, PCFG, tokenizer)
    long = [dict(RECORDS[0], question="word " * 100)]
    with pytest.raises(tfds_builder.RecordError, match=r"record 's0' \(index 0\): instruction.*max_length = 96"):
        next(iter(pipeline.make_packed_dataset(long, p, batch_size=1, seq_len=SEQ_LEN, patches_per_row=8, seed=0)))
    big = [RECORDS[1]]  # 64x96: 24 patches
    with pytest.raises(tfds_builder.RecordError, match=r"record 's1' \(index 1\): rgb: .*24 patches.*= 16"):
        next(iter(pipeline.make_packed_dataset(big, p, batch_size=1, seq_len=SEQ_LEN, patches_per_row=16, seed=0)))


# ------------------------------------------------------------------------------------------------------ exactness


def fns_for(cfg):
    return model_lib.SpatialPointModel(cfg), adapter.build_model(cfg)


stack = batch_lib.stack


def per_sample_ce(module, params, batch, segments):
    """{key: summed answer cross-entropy} of each (row, segment) in `segments` ({key: (row, segment)})."""
    hidden = np.asarray(jax.jit(lambda p, b: module.apply({"params": p}, b))(params, batch))
    rows = np.nonzero(batch.loss_mask > 0)
    logits = module.apply({"params": params}, jnp.asarray(hidden[rows]), method="logits")
    nll = np.asarray(-jax.nn.log_softmax(logits)[np.arange(len(rows[0])), batch.targets[rows]])
    owner = batch.attention_mask[rows]
    return {k: float(nll[(rows[0] == b) & (owner == seg)].sum()) for k, (b, seg) in segments.items()}


def rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / max(np.linalg.norm(np.asarray(b)), 1e-30))


def assert_grads_close(g, want):
    errs = jax.tree.leaves(jax.tree.map(rel, g, want))
    assert max(errs) <= 1e-5, max(errs)


class Case:
    """One model config's packed batch, its samples one by one unpacked, and the unpacked reference: per-sample
    losses (the samples as the rows of an unpacked batch) and gradients (one sample per accumulated micro-batch)."""

    def __init__(self, cfg, params, tokenizer):
        self.cfg, self.params = cfg, params
        self.module, self.fns = fns_for(cfg)
        self.trainable = jax.tree.map(lambda _: True, params)
        exs = examples(cfg, tokenizer)
        self.packed = packed_rows(cfg, tokenizer)
        self.where = segments_of(self.packed, exs)
        alone = [exs[i] for i in sorted(self.where)]
        most = max(len(e["rgb"]["pixel_values"]) for e in alone)
        self.singles = [proc.collate([e], cfg.vision, SEQ_LEN, most) for e in alone]
        self.unpacked = proc.collate(alone, cfg.vision, SEQ_LEN)
        self.unpacked_rows = {i: (row, 1) for row, i in enumerate(sorted(self.where))}
        grads = jax.jit(st.accumulated_grads(self.fns, self.trainable, chunk=CHUNK))
        self.want_grads, self.want = grads(self.params, stack(self.singles))


@pytest.fixture(scope="module")
def depth_case(tokenizer):
    params = jax.jit(lambda: nn.unbox(model_lib.init_params(DEPTH_CFG, jax.random.key(1))))()
    return Case(DEPTH_CFG, params, tokenizer)


@pytest.fixture(scope="module")
def rgb_case(depth_case, tokenizer):
    # The RGB-only model is the SpatialPoint one without its depth tower (one initialisation for both).
    params = {k: v for k, v in depth_case.params.items() if k != "depth_visual"}
    return Case(RGB_CFG, params, tokenizer)


def test_packed_per_sample_losses_equal_unpacked(depth_case):
    c = depth_case
    got = per_sample_ce(c.module, c.params, c.packed, c.where)
    want = per_sample_ce(c.module, c.params, c.unpacked, c.unpacked_rows)
    for i in want:
        assert got[i] == pytest.approx(want[i], rel=1e-5), i
    assert sum(got.values()) / float(c.want["tokens"]) == pytest.approx(float(c.want["loss"]), rel=1e-5)


def test_packed_gradients_equal_one_by_one_unpacked_without_depth(rgb_case):
    c = rgb_case
    grads, m = jax.jit(st.accumulated_grads(c.fns, c.trainable, chunk=CHUNK))(c.params, stack([c.packed]))
    assert float(m["tokens"]) == float(c.want["tokens"])
    assert float(m["loss"]) == pytest.approx(float(c.want["loss"]), rel=1e-5)
    assert_grads_close(grads, c.want_grads)


def _vision_block_shardings(seen: list):
    """Records the compiled sharding of every vision block's output `[N, D]` (both towers) into `seen`."""

    def interceptor(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        if context.method_name == "__call__" and type(context.module).__name__ == "_Block":
            jax.debug.inspect_array_sharding(out, callback=lambda s: seen.append(s.spec))
        return out

    return nn.intercept_methods(interceptor)


def test_packed_grad_accumulation_on_an_8_device_mesh_equals_one_by_one_unpacked(depth_case):
    """Traced under the mesh and the logical rules, as the train step is: the towers run on each shard's own rows
    (their patch activations are sharded with the rows, not gathered onto every device), and the gradients are the
    one-by-one unpacked ones."""
    c = depth_case
    rows = (slice(0, ROWS // 2), slice(ROWS // 2, ROWS))
    halves = [jax.tree.map(lambda x, s=s: x[s], c.packed).replace(positions=c.packed.positions[:, s]) for s in rows]
    mesh = sharding.make_mesh(data=4, fsdp=1, tensor=2)  # 4 rows per micro-batch over 4, heads over 2
    bsh = sharding.batch_shardings(stack(halves), mesh, stacked=True)
    replicated = NamedSharding(mesh, PartitionSpec())
    grads_fn = st.accumulated_grads(c.fns, c.trainable, groups=sharding.batch_shard_count(mesh), chunk=CHUNK)

    def under_rules(params, batch):
        with sharding.logical_rules(mesh):
            return grads_fn(params, batch)

    fn = jax.jit(under_rules, in_shardings=(jax.tree.map(lambda _: replicated, c.params), bsh))
    seen: list = []
    with _vision_block_shardings(seen):
        compiled = fn.lower(c.params, stack(halves)).compile()
    first = [spec[0] if len(spec) else None for spec in seen]  # the flat patch axis; P() when replicated
    row_axes = [(a,) if isinstance(a, str) else tuple(a or ()) for a in first]
    assert row_axes and all(axes == ("data",) for axes in row_axes), seen
    grads, m = compiled(c.params, stack(halves))
    assert float(m["tokens"]) == float(c.want["tokens"])
    assert float(m["loss"]) == pytest.approx(float(c.want["loss"]), rel=1e-5)
    assert_grads_close(grads, c.want_grads)


# ------------------------------------------------------------------------------------------- pipeline and trainer


@pytest.fixture(scope="module")
def packed_config(tmp_path_factory):
    samples = [dict(r, kind="touchable", subtype="object pointing", points=[[1, 2, 3]], meta={}) for r in RECORDS[:12]]
    for s in samples:
        s.pop("index")
    path = tfds_builder.write_dataset(tmp_path_factory.mktemp("data"), {"train": tfds_builder.samples_source(samples)})
    c = mini.get_config("rgb_only")
    c.data.update(
        path=str(path),
        seq_len=SEQ_LEN,
        image_size=0,
        min_pixels=PCFG.min_pixels,
        max_pixels=PCFG.max_pixels,
        packing=True,
        patches_per_row=PATCHES,
    )
    c.train.update(stage=2, batch_size=2, log_every=1, ckpt_every=2)
    c.mesh.update(data=2, fsdp=1, tensor=4)  # 2 rows per step over the 8 test devices
    return c


def test_packed_iterator_resumes_exactly(packed_config, tokenizer):
    it, n = pipeline.make_iterator(packed_config.data, RGB_CFG, batch_size=2, tokenizer=tokenizer)
    assert n == 12
    next(it)
    state = it.get_state()
    want = [next(it) for _ in range(3)]  # crosses the end of the first epoch (12 records, ~3 per row)
    again, _ = pipeline.make_iterator(packed_config.data, RGB_CFG, batch_size=2, tokenizer=tokenizer)
    again.set_state(state)
    for a, b in zip(want, [next(again) for _ in range(3)], strict=True):
        jax.tree.map(np.testing.assert_array_equal, a, b)


def test_grain_workers_give_the_rows_of_one_process(packed_config, tokenizer):
    """Workers process records; packing stays in the main process (packing per worker would pack each worker's share
    of the records into different rows). Two workers: with one, per-worker packing would look the same."""
    want, _ = pipeline.make_iterator(packed_config.data, RGB_CFG, batch_size=2, tokenizer=tokenizer)
    data = packed_config.data.copy_and_resolve_references()
    data.num_workers = 2
    got, _ = pipeline.make_iterator(data, RGB_CFG, batch_size=2, tokenizer=tokenizer)
    for _ in range(3):
        jax.tree.map(np.testing.assert_array_equal, next(got), next(want))


def test_trainer_logs_utilisation_and_counts_epochs_in_packed_rows(packed_config, tmp_path):
    c = packed_config.copy_and_resolve_references()
    c.stage2.update(num_steps=-1, epochs=1.0)
    data = trainer.pipeline_data(c, RGB_CFG, 2)
    assert data.samples_per_row >= 2  # measured: several samples per row
    total = trainer.stage_steps(c, data.num_records, data.samples_per_row)
    assert total == int(np.ceil(12 / (2 * data.samples_per_row)))
    result = trainer.train(c, tmp_path, model=tiny_lm(), data=data)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, total + 1)) and result.history
    probe, _ = pipeline.make_iterator(c.data, RGB_CFG, batch_size=2)
    for r in rows:
        want = metrics.utilisation(next(probe))
        assert r["token_utilisation"] == pytest.approx(want["token_utilisation"])
        assert r["patch_utilisation"] == pytest.approx(want["patch_utilisation"])
        assert 0.5 < r["token_utilisation"] <= 1 and 0 < r["patch_utilisation"] <= 1
