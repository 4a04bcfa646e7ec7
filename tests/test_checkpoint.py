"""orbax checkpoints: round trip with the grain iterator, restore onto another mesh, shape errors, params only."""

import grain
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import NamedSharding, PartitionSpec

from sp_jax import sharding
from sp_jax.configs import common
from sp_jax.train import checkpoint, optim
from sp_jax.train import state as st

OPTIM = dict(lr=1e-2, warmup_frac=0.0, end_lr_frac=0.0, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.0, clip_norm=1.0)


def params(width=16):
    r = np.random.default_rng(0)
    return {
        "visual": {"kernel": jnp.asarray(r.normal(size=(8, width)), jnp.float32)},
        "depth_visual": {"kernel": jnp.asarray(r.normal(size=(8, width)), jnp.float32)},
        "language_model": {"embedding": jnp.asarray(r.normal(size=(32, width)), jnp.float32)},
    }


def shardings_on(mesh, tree):
    # Shard the last dimension over fsdp, the first over tensor: a layout that differs between meshes.
    return jax.tree.map(lambda _: NamedSharding(mesh, PartitionSpec("tensor", "fsdp")), tree)


def state_on(mesh, p, rules=common.STAGE1_DUAL):
    opt = optim.make_optimizer(p, OPTIM, rules, total_steps=10)
    abstract = jax.eval_shape(lambda x: st.init_state(x, opt), p)
    ssh = st.state_shardings(abstract, shardings_on(mesh, p), opt, mesh)
    target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, ssh)
    return opt, jax.jit(lambda x: st.init_state(x, opt), out_shardings=ssh)(p), target


def data_iter():
    return iter(grain.MapDataset.range(100).shuffle(seed=3).batch(4).to_iter_dataset())


def test_round_trip_onto_another_mesh_with_data_position(tmp_path):
    opt, state, _ = state_on(sharding.make_mesh(1, 4, 2), params())
    grads = jax.tree.map(jnp.ones_like, state.params)
    updates, opt_state = opt.tx.update(grads, state.opt_state, state.params)
    state = state.replace(step=state.step + 1, opt_state=opt_state, params=jax.tree.map(jnp.add, state.params, updates))
    it = data_iter()
    next(it), next(it)
    ckpt = checkpoint.Checkpointer(tmp_path, keep=2, async_save=True)
    ckpt.save(1, state, it, {"train": {"stage": 1}})
    ckpt.wait()
    expected_next = next(it)

    _, _, target = state_on(sharding.make_mesh(2, 2, 2), params())
    restored_it = data_iter()
    restored = checkpoint.Checkpointer(tmp_path).restore(target, restored_it)
    np.testing.assert_array_equal(next(restored_it), expected_next)
    assert int(restored.step) == 1
    for a, b, t in zip(jax.tree.leaves(state), jax.tree.leaves(restored), jax.tree.leaves(target), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert b.sharding == t.sharding
    assert checkpoint.Checkpointer(tmp_path).saved_config(1) == {"train": {"stage": 1}}


def test_keep_n(tmp_path):
    _, state, _ = state_on(sharding.make_mesh(1, 8, 1), params())
    ckpt = checkpoint.Checkpointer(tmp_path, keep=2, async_save=False)
    for s in (1, 2, 3):
        ckpt.save(s, state, data_iter(), {})
    ckpt.wait()
    assert sorted(int(p.name) for p in tmp_path.iterdir() if p.name.isdigit()) == [2, 3]


def test_shape_mismatch_names_the_parameter(tmp_path):
    _, state, _ = state_on(sharding.make_mesh(1, 8, 1), params())
    ckpt = checkpoint.Checkpointer(tmp_path, async_save=False)
    ckpt.save(5, state, data_iter(), {})
    ckpt.wait()
    _, _, wider = state_on(sharding.make_mesh(1, 8, 1), params(width=24))
    with pytest.raises(ValueError, match=r"visual/kernel: saved \(8, 16\), config \(8, 24\)"):
        checkpoint.Checkpointer(tmp_path).restore(wider, data_iter())
    with pytest.raises(ValueError, match=r"do not match the config"):
        checkpoint.restore_params(tmp_path, wider.params)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        checkpoint.Checkpointer(tmp_path / "empty").restore(wider, data_iter())


def test_params_only_restore_ignores_the_other_stage_optimizer(tmp_path):
    _, state, _ = state_on(sharding.make_mesh(1, 8, 1), params(), rules=common.STAGE1_DUAL)
    ckpt = checkpoint.Checkpointer(tmp_path, async_save=False)
    ckpt.save(3, state, data_iter(), {})
    ckpt.wait()
    _, _, stage2 = state_on(sharding.make_mesh(2, 2, 2), params(), rules=common.STAGE2)
    restored = checkpoint.restore_params(tmp_path, stage2.params)
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), state.params, restored)
    assert jax.tree.leaves(restored)[0].sharding == jax.tree.leaves(stage2.params)[0].sharding
