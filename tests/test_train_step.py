"""The sharded train step on 8 simulated devices, on a small Linen model with the canonical top-level groups.

The step only sees `ModelFns` (hidden states + LM head), so its semantics (frozen groups, accumulation, sharding,
answer-only loss) are tested here on a model that compiles in a second; test_trainer.py runs the real SpatialPoint.
"""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sp_jax import sharding
from sp_jax.configs import common
from sp_jax.models import batch as batch_lib
from sp_jax.models.adapter import ModelFns
from sp_jax.models.batch import Batch
from sp_jax.train import metrics, optim
from sp_jax.train import state as state_lib
from sp_jax.train import step as st

# Compared with HF / PyTorch / float64 references at float32 tolerances (tests/conftest.py).
pytestmark = pytest.mark.highest_precision

V, H, P, C = 512, 32, 4, 12  # vocab, width, patches per image, patch dim
box = nn.with_logical_partitioning
OPTIM = dict(lr=1e-2, warmup_frac=0.0, end_lr_frac=0.0, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.0, clip_norm=1.0)


class Tower(nn.Module):
    @nn.compact
    def __call__(self, pixels):  # [B*P, C] packed -> [B, 1, H] one feature per sample
        w = self.param("kernel", box(nn.initializers.normal(0.3), ("vit_patch", "vit_embed")), (C, H))
        return jnp.tanh(pixels @ w).reshape(-1, P, H).mean(1)[:, None]


class Toy(nn.Module):
    @nn.compact
    def __call__(self, batch):
        emb = self.param("embedding", box(nn.initializers.normal(1.0), ("vocab", "embed")), (V, H))
        h = emb[batch.input_ids] + Tower(name="visual")(batch.rgb["pixel_values"])
        h = h + Tower(name="depth_visual")(batch.depth["pixel_values"])
        w = self.param("mlp", box(nn.initializers.normal(0.2), ("embed", "mlp")), (H, 4 * H))
        return h + jnp.tanh(h @ w) @ w.T

    def lm_head(self, h):
        return h @ self.variables["params"]["embedding"].T


MODEL = Toy()
FNS = ModelFns(
    init=lambda rng: MODEL.init(rng, micro_batch(0))["params"],
    hidden=lambda p, b: MODEL.apply({"params": p}, b),
    head=lambda p: {"embedding": p["embedding"]},
    vocab_major_logits=lambda head, h: MODEL.apply({"params": head}, h, method=Toy.lm_head).T,
)


def micro_batch(seed, b=8, t=16, answers=None):
    """`answers`: supervised tokens per row (default 2, 3, 4, 5, 2, ...)."""
    r = np.random.default_rng(seed)
    ids = r.integers(0, V, (b, t)).astype(np.int32)
    loss_mask = np.zeros((b, t), np.float32)
    answers = [2 + i % 4 for i in range(b)] if answers is None else answers
    for i, n in enumerate(answers):  # the answer sits at the end, before the last token
        loss_mask[i, t - 1 - n : t - 1] = 1
    return Batch(
        input_ids=ids,
        attention_mask=np.ones((b, t), np.int32),
        positions=np.broadcast_to(np.arange(t, dtype=np.int32), (3, b, t)).copy(),
        rgb={"pixel_values": r.normal(size=(b * P, C)).astype(np.float32)},
        depth={"pixel_values": r.normal(size=(b * P, C)).astype(np.float32)},
        loss_mask=loss_mask,
        targets=np.roll(ids, -1, axis=1),
    )


def stack(*micros):
    return batch_lib.stack(micros)


def setup(mesh, rules, total_steps=10):
    """The trainer's state setup (`sp_jax.train.state`) for the toy model, and the stack's batch shardings."""
    layout = state_lib.state_layout(FNS.init, mesh, OPTIM, rules, total_steps)
    state = state_lib.fresh_state(layout, state_lib.random_params(layout, FNS.init, 0))
    bsh = sharding.batch_shardings(stack(micro_batch(0)), mesh, stacked=True)
    return layout, state, bsh


def host(tree):
    return jax.tree.map(np.asarray, tree)


def run_steps(mesh, rules, n=3):
    layout, state, bsh = setup(mesh, rules)
    before = host(state.params)
    fn = st.make_train_step(FNS, layout, bsh, logits_chunk=4)
    history = []
    for i in range(n):
        state, m = fn(state, jax.device_put(stack(micro_batch(i)), bsh))
        history.append(metrics.to_host(m))
    return before, state, history


def reference_loss(params, micro_batches) -> float:
    """The token-weighted mean answer cross-entropy over all micro-batches, from full logits in numpy."""
    nll_sum = tokens = 0.0
    for b in micro_batches:
        logits = np.asarray(MODEL.apply({"params": params}, b, method=lambda mdl, x: mdl.lm_head(mdl(x))), np.float64)
        top = logits.max(-1, keepdims=True)
        logp = logits - top - np.log(np.exp(logits - top).sum(-1, keepdims=True))
        nll = -np.take_along_axis(logp, b.targets[..., None], -1)[..., 0]
        nll_sum += (nll * b.loss_mask).sum()
        tokens += b.loss_mask.sum()
    return nll_sum / tokens


def test_loss_is_answer_only_cross_entropy():
    b = micro_batch(0)
    layout, state, _ = setup(sharding.make_mesh(1, 1, 1, devices=jax.devices()[:1]), common.STAGE2)
    grads_fn = st.accumulated_grads(FNS, layout.opt.trainable, chunk=4)
    _, m = grads_fn(state.params, stack(b))
    assert float(m["loss"]) == pytest.approx(reference_loss(host(state.params), [b]), rel=1e-5)
    assert float(m["tokens"]) == b.loss_mask.sum()


def test_stage1_moves_only_the_depth_tower():
    before, state, history = run_steps(sharding.make_mesh(2, 2, 2), common.STAGE1_DUAL)
    after = host(state.params)
    assert not np.array_equal(before["depth_visual"]["kernel"], after["depth_visual"]["kernel"])
    for path, a, b in zip(optim.flat_paths(before), jax.tree.leaves(before), jax.tree.leaves(after), strict=True):
        if not path.startswith("depth_visual/"):
            assert np.array_equal(a, b), path  # bit-identical
    moments = [x for x in jax.tree.leaves(state.opt_state) if x.ndim > 0]
    assert sum(x.size for x in moments) == 2 * before["depth_visual"]["kernel"].size
    assert history[-1]["loss"] < history[0]["loss"]
    assert history[0]["lr/depth_tower"] == pytest.approx(10 * OPTIM["lr"])


def test_stage2_moves_everything():
    before, state, _ = run_steps(sharding.make_mesh(2, 2, 2), common.STAGE2)
    for path, a, b in zip(
        optim.flat_paths(before), jax.tree.leaves(before), jax.tree.leaves(host(state.params)), strict=True
    ):
        assert not np.array_equal(a, b), path


def test_group_norms_only_on_logged_steps():
    """The per-group norms are computed on every `log_every`-th step and the last, NaN on the others; the update
    itself does not depend on them."""
    mesh = sharding.make_mesh(1, 1, 1, devices=jax.devices()[:1])
    runs = []
    for every in (1, 2):
        layout, state, bsh = setup(mesh, common.STAGE2, total_steps=3)
        fn = st.make_train_step(FNS, layout, bsh, logits_chunk=4, log_every=every, total_steps=3)
        history = []
        for i in range(3):
            state, m = fn(state, jax.device_put(stack(micro_batch(i)), bsh))
            history.append(metrics.to_host(m))
        runs.append((host(state.params), history))
    (p1, every_step), (p2, every_other) = runs
    keys = [k for k in every_step[0] if k.startswith(("grad_norm/", "update_norm/"))]
    assert keys
    for k in keys:
        assert all(np.isfinite(m[k]) and m[k] > 0 for m in every_step), k
        assert np.isnan(every_other[0][k]), k  # step 1: not logged
        assert every_other[1][k] == pytest.approx(every_step[1][k], rel=1e-6), k  # step 2: a multiple of 2
        assert every_other[2][k] == pytest.approx(every_step[2][k], rel=1e-6), k  # step 3: the last
    jax.tree.map(np.testing.assert_array_equal, p1, p2)


# Supervised tokens per row, uneven across rows, micro-batches and batch shards: on the (2, 2, 2) mesh the 4 batch
# shards of micro-batch 0 hold 1 + 9, 2 + 2, 13 + 1, 5 + 3 tokens, and the two micro-batches 36 and 15 in all. A
# per-shard or per-micro-batch mean (instead of one token-weighted mean) gives another loss and other gradients.
UNEVEN = ([1, 9, 2, 2, 13, 1, 5, 3], [1, 1, 4, 1, 2, 1, 1, 4])


def test_sharded_step_equals_single_device():
    micros = [micro_batch(i, answers=a) for i, a in enumerate(UNEVEN)]
    batch = stack(*micros)  # grad_accum 2
    results = []
    for mesh in (sharding.make_mesh(1, 1, 1, devices=jax.devices()[:1]), sharding.make_mesh(2, 2, 2)):
        layout, state, bsh = setup(mesh, common.STAGE2)
        initial = host(state.params)
        groups = sharding.batch_shard_count(mesh)
        grads_fn = jax.jit(
            st.accumulated_grads(FNS, layout.opt.trainable, groups, chunk=4),
            in_shardings=(layout.shardings.params, bsh),
        )
        g, m = grads_fn(state.params, jax.device_put(batch, bsh))
        fn = st.make_train_step(FNS, layout, bsh, logits_chunk=4)
        state, m2 = fn(state, jax.device_put(batch, bsh))
        results.append((host(g), metrics.to_host(m), host(state.params)))
    (g1, m1, p1), (g8, m8, p8) = results
    assert m1["tokens"] == m8["tokens"] == sum(map(sum, UNEVEN))
    assert m1["loss"] == pytest.approx(reference_loss(initial, micros), rel=1e-5)  # one mean over all tokens
    assert m1["loss"] == pytest.approx(m8["loss"], rel=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), g1, g8)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), p1, p8)


def test_grad_accumulation_equals_one_big_batch():
    mesh = sharding.make_mesh(1, 1, 1, devices=jax.devices()[:1])
    layout, state, _ = setup(mesh, common.STAGE2)
    grads_fn = jax.jit(st.accumulated_grads(FNS, layout.opt.trainable, chunk=4))
    big = micro_batch(5, b=8, answers=[13, 9, 11, 12, 1, 2, 1, 1])  # 45 and 5 supervised tokens in the two halves
    # Split the way the pipeline emits micro-batches: positions on axis 1, packed vision patches per sample.
    halves = [
        big.replace(
            **{k: getattr(big, k)[lo : lo + 4] for k in ("input_ids", "attention_mask", "loss_mask", "targets")},
            positions=big.positions[:, lo : lo + 4],
            rgb={"pixel_values": big.rgb["pixel_values"][lo * P : (lo + 4) * P]},
            depth={"pixel_values": big.depth["pixel_values"][lo * P : (lo + 4) * P]},
        )
        for lo in (0, 4)
    ]
    g1, m1 = grads_fn(state.params, stack(big))
    g2, m2 = grads_fn(state.params, stack(*halves))
    assert float(m1["tokens"]) == float(m2["tokens"]) == 50
    assert float(m2["loss"]) == pytest.approx(reference_loss(host(state.params), [big]), rel=1e-5)
    assert float(m1["loss"]) == pytest.approx(float(m2["loss"]), rel=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), host(g1), host(g2))


def test_fsdp8_state_bytes_per_device_from_compiled_step():
    mesh = sharding.make_mesh(1, 8, 1)
    layout, state, bsh = setup(mesh, common.STAGE2)
    batch = jax.device_put(stack(micro_batch(0)), bsh)
    compiled = st.make_train_step(FNS, layout, bsh).lower(state, batch).compile()
    batch_bytes = sum(x.addressable_shards[0].data.nbytes for x in jax.tree.leaves(batch))
    per_device = compiled.memory_analysis().argument_size_in_bytes - batch_bytes
    unsharded = sum(x.nbytes for x in jax.tree.leaves(host(state)))
    assert per_device <= 1.1 * unsharded / 8, (per_device, unsharded)
