"""The train step on the real SpatialPoint mini model (configs/mini.py), one device, one small real batch.

Stage 1 trains only its tower for both tower layouts (dual: `depth_visual/`; shared: `visual/`, which then encodes
depth too), and the bf16 + remat "full" + scanned step's gradients match the float32, no-remat, unrolled step's.
test_trainer.py runs the whole two-stage recipe on this model (slow); test_train_step.py the step's semantics on a toy.
"""

import jax
import numpy as np
import pytest
from helpers import mini_batch

from sp_jax import sharding
from sp_jax.configs import common, mini
from sp_jax.models.adapter import build_model
from sp_jax.train import optim
from sp_jax.train import state as state_lib
from sp_jax.train import step as st

MESH = sharding.make_mesh(1, 1, 1, devices=jax.devices()[:1])


@pytest.fixture(scope="module")
def batch():
    return mini_batch()


def setup(c, rules):
    """(model fns, state layout, fresh train state) of config `c` with parameter groups `rules`, set up like the
    trainer (`sp_jax.train.state`, seed 0)."""
    model = build_model(common.model_config_from(c))
    layout = state_lib.state_layout(model.init, MESH, c.optim, rules, 10)
    return model, layout, state_lib.fresh_state(layout, state_lib.random_params(layout, model.init, 0))


def flat(tree) -> dict[str, np.ndarray]:
    return dict(zip(optim.flat_paths(tree), (np.asarray(x) for x in jax.tree.leaves(tree)), strict=True))


@pytest.mark.parametrize("variant, tower", [(None, "depth_visual/"), ("shared", "visual/")])
def test_stage1_trains_only_its_tower(batch, variant, tower):
    c = mini.get_config(variant)
    assert ("depth_visual" in str(c.stage1.groups)) == (variant is None)
    model, layout, state = setup(c, c.stage1.groups)
    before = flat(state.params)
    assert ("depth_visual/patch_embed/kernel" in before) == (variant is None)
    bsh = sharding.batch_shardings(batch, MESH, stacked=True)
    step = st.make_train_step(model, layout, bsh, c.train.logits_chunk)
    state, metrics = step(state, batch)
    after = flat(state.params)
    assert metrics["tokens"] > 0 and np.isfinite(metrics["loss"])
    moved = {k for k in before if not np.array_equal(before[k], after[k])}
    in_tower = {k for k in before if k.startswith(tower)}
    assert moved <= in_tower, sorted(moved - in_tower)  # everything else bit-identical
    assert len(moved) >= 0.8 * len(in_tower) and f"{tower}patch_embed/kernel" in moved, sorted(in_tower - moved)
    # Adam moments exist for the tower only (2 per trainable value).
    moments = sum(x.size for x in jax.tree.leaves(state.opt_state) if x.ndim > 0)
    assert moments == 2 * sum(before[k].size for k in in_tower)


# bf16 compute (float32 master weights and float32 cross-entropy) against float32: the gradient of each top-level
# parameter group agrees to this relative L2 error, and the loss to this relative error (docs/testing.md).
BF16_GRAD_RTOL, BF16_LOSS_RTOL = 0.05, 0.01


def test_bf16_remat_scanned_gradients_match_float32(batch):
    grads, losses, params = {}, {}, None
    for name, runtime in {
        "f32": dict(dtype="float32", remat_policy="none", scan_layers=False),
        "bf16": dict(dtype="bfloat16", remat_policy="full", scan_layers=True),
    }.items():
        c = mini.get_config()
        c.model.runtime.update(runtime)
        model = build_model(common.model_config_from(c))
        layout = state_lib.state_layout(model.init, MESH, c.optim, common.STAGE2, 10)
        # One initialisation for both (the runtime settings leave the parameter tree alone): the same weights.
        params = state_lib.random_params(layout, model.init, 0) if params is None else params
        fn = jax.jit(st.accumulated_grads(model, layout.opt.trainable, chunk=c.train.logits_chunk))
        g, m = fn(params, batch)
        grads[name], losses[name] = jax.tree.map(np.asarray, g), float(m["loss"])
    assert losses["bf16"] == pytest.approx(losses["f32"], rel=BF16_LOSS_RTOL)
    assert losses["bf16"] != losses["f32"]  # bf16 really ran
    for group in grads["f32"]:
        want, got = flat(grads["f32"][group]), flat(grads["bf16"][group])
        num = np.sqrt(sum(((got[k] - want[k]) ** 2).sum() for k in want))
        den = np.sqrt(sum((want[k] ** 2).sum() for k in want))
        assert den > 0 and num / den < BF16_GRAD_RTOL, (group, num / den)
