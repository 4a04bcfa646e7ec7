"""Parameter groups, frozen groups without optimiser state, schedules, trainable-only clipping."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sp_jax.configs import common
from sp_jax.train import optim

OPTIM = dict(lr=1e-2, warmup_frac=0.1, end_lr_frac=0.0, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.1, clip_norm=1.0)


def tree():
    r = np.random.default_rng(0)
    leaf = lambda *s: jnp.asarray(r.normal(size=s), jnp.float32)
    return {
        "visual": {"blocks": {"fc1": {"kernel": leaf(2, 4, 8), "bias": leaf(2, 8)}}},
        "depth_visual": {"blocks": {"fc1": {"kernel": leaf(2, 4, 8), "bias": leaf(2, 8)}}},
        "language_model": {"embed_tokens": {"embedding": leaf(16, 4)}, "norm": {"scale": leaf(4)}},
    }


def test_stage1_groups_label_every_param_and_freeze_the_rest():
    params = tree()
    opt = optim.make_optimizer(params, OPTIM, common.STAGE1_DUAL, total_steps=10)
    labels = dict(zip(optim.flat_paths(params), jax.tree.leaves(opt.labels), strict=True))
    assert labels["depth_visual/blocks/fc1/kernel"] == "depth_tower"
    assert labels["visual/blocks/fc1/kernel"].startswith(optim.FROZEN)
    assert labels["language_model/norm/scale"].startswith(optim.FROZEN)
    table = opt.table(params)
    assert "depth_tower" in table and "frozen" in table and f"{2 * 4 * 8 + 2 * 8:,}" in table


def test_frozen_groups_hold_no_optimizer_state():
    params = tree()
    opt = optim.make_optimizer(params, OPTIM, common.STAGE1_DUAL, total_steps=10)
    state = opt.tx.init(params)
    depth_size = sum(x.size for x in jax.tree.leaves(params["depth_visual"]))
    moments = sum(x.size for x in jax.tree.leaves(state) if x.ndim > 0)
    assert moments == 2 * depth_size  # Adam mu + nu for the depth tower only


@pytest.mark.parametrize(
    "rules, message",
    [
        ((("visual/.*", None), ("language_model/.*", {})), "match no rule: ['depth_visual/blocks/fc1/bias'"),
        (((".*", None), ("visual/.*", {})), "match several rules"),
    ],
)
def test_grouping_assertion_names_offending_params(rules, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[")):
        optim.make_optimizer(tree(), OPTIM, rules, total_steps=10)


def test_all_frozen_and_bad_settings_are_errors():
    with pytest.raises(ValueError, match="every parameter is frozen"):
        optim.make_optimizer(tree(), OPTIM, ((".*", None),), total_steps=10)
    with pytest.raises(ValueError, match="unknown settings"):
        optim.make_optimizer(tree(), OPTIM, ((".*", {"lr": 1.0}),), total_steps=10)


def test_warmup_then_cosine_to_end():
    sched = optim.make_schedule(1.0, "cosine", warmup_steps=10, total_steps=110, end_frac=0.1)
    np.testing.assert_allclose(
        [sched(0), sched(5), sched(10), sched(60), sched(110)], [0, 0.5, 1, 0.55, 0.1], atol=1e-6
    )
    const = optim.make_schedule(2.0, "constant", warmup_steps=4, total_steps=100, end_frac=0.0)
    np.testing.assert_allclose([const(2), const(4), const(99)], [1.0, 2.0, 2.0], atol=1e-6)


def test_lr_multiplier_and_clip_over_trainable_only():
    params = tree()
    rules = (("depth_visual/.*", {"lr_mult": 10.0, "name": "d"}), ("(?!depth_visual/).*", {"name": "rest"}))
    opt = optim.make_optimizer(params, dict(OPTIM, warmup_frac=0.0, clip_norm=0.0), rules, total_steps=100)
    assert float(opt.schedules["d"](0)) == pytest.approx(10 * float(opt.schedules["rest"](0)))

    # Huge gradients on a frozen group must not shrink the trainable group's clipped update.
    frozen_rules = common.STAGE1_DUAL
    opt = optim.make_optimizer(params, dict(OPTIM, clip_norm=1.0), frozen_rules, total_steps=100)
    grads = jax.tree.map(jnp.ones_like, params)
    grads["visual"] = jax.tree.map(lambda g: 1e6 * g, grads["visual"])
    clip = optim.clip_trainable_by_global_norm(1.0, opt.trainable)
    clipped, _ = clip.update(grads, clip.init(params))
    depth = optax.tree.norm(clipped["depth_visual"])
    assert float(depth) == pytest.approx(1.0, rel=1e-5)
    assert float(optim.trainable_global_norm(grads, opt.trainable)) == pytest.approx(np.sqrt(2 * 4 * 8 + 2 * 8))


def test_weight_decay_skips_biases_and_norm_scales():
    params = tree()
    opt = optim.make_optimizer(params, dict(OPTIM, warmup_frac=0.0, clip_norm=0.0), common.STAGE2, total_steps=100)
    zero = jax.tree.map(jnp.zeros_like, params)
    updates, _ = opt.tx.update(zero, opt.tx.init(params), params)
    assert not np.any(np.asarray(updates["language_model"]["norm"]["scale"]))
    assert not np.any(np.asarray(updates["visual"]["blocks"]["fc1"]["bias"]))
    np.testing.assert_allclose(
        updates["visual"]["blocks"]["fc1"]["kernel"],
        -1e-2 * 0.1 * params["visual"]["blocks"]["fc1"]["kernel"],
        rtol=1e-5,
    )
