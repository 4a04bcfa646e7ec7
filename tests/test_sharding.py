"""Mesh, the rules table (divisibility fallback), the 4B replication budget, sharded forward = unsharded."""

from __future__ import annotations

import flax.linen as nn
import jax
import numpy as np
import pytest
from hf_reference import tiny_config
from jax.sharding import PartitionSpec
from paths import REFERENCE_4B, needs_reference_4b

from sp_jax import sharding
from sp_jax.hf import checkpoint
from sp_jax.models.batch import Batch, stack
from sp_jax.models.config import ModelConfig
from sp_jax.models.model import SpatialPointModel, init_params


def _abstract(config: ModelConfig):
    return jax.eval_shape(lambda: init_params(config, jax.random.key(0)))


def test_make_mesh():
    mesh = sharding.make_mesh(data=1, fsdp=-1, tensor=2)
    assert mesh.axis_names == ("data", "fsdp", "tensor") and dict(mesh.shape) == {"data": 1, "fsdp": 4, "tensor": 2}
    assert sharding.make_mesh().shape["fsdp"] == 8
    with pytest.raises(ValueError, match="8 devices given"):
        sharding.make_mesh(data=2, fsdp=2, tensor=1)
    with pytest.raises(ValueError, match="at most one axis may be -1"):
        sharding.make_mesh(data=-1, fsdp=-1)


def test_rules_fall_back_when_a_dimension_does_not_divide():
    mesh = sharding.make_mesh(data=1, fsdp=4, tensor=2)
    spec = lambda names, shape: sharding.logical_to_spec(names, shape, mesh)
    assert spec(("layers", "embed", "heads", "head_dim"), (3, 64, 4, 16)) == PartitionSpec(None, "fsdp", "tensor", None)
    # One kv head cannot split over tensor=2: that dim stays whole, the rest still shards.
    assert spec(("layers", "embed", "kv_heads", "head_dim"), (3, 64, 1, 16)) == PartitionSpec(None, "fsdp", None, None)
    # A vocabulary that does not divide tensor=2 stays whole; the width still takes fsdp.
    assert spec(("vocab", "embed"), (7, 8)) == PartitionSpec(None, "fsdp")
    # A vision width that does not divide fsdp=4 hands fsdp to the fallback rule of the position-table rows.
    assert spec(("vit_pos", "vit_embed"), (64, 6)) == PartitionSpec("fsdp", None)
    assert spec(("vit_pos", "vit_embed"), (64, 8)) == PartitionSpec(None, "fsdp")
    with pytest.raises(ValueError, match=r"\['nonsense'\] have no rule"):
        spec(("nonsense",), (4,))


@needs_reference_4b
def test_4b_fits_the_replication_budget():
    config = ModelConfig.from_json(REFERENCE_4B)
    abstract = _abstract(config)
    leaves = jax.tree.leaves(sharding.unbox(abstract))
    assert sum(int(np.prod(x.shape)) for x in leaves) == 4_437_815_808
    # The checkpoint mapping covers exactly the model's tree.
    specs = {spec.path: spec.leaf_shape for spec in checkpoint.tensor_specs(config)}
    flat = {
        tuple(k.key for k in p): v.shape for p, v in jax.tree_util.tree_flatten_with_path(sharding.unbox(abstract))[0]
    }
    assert flat == specs
    for shape in ((1, 8, 1), (2, 2, 2), (1, 2, 4)):
        mesh = sharding.make_mesh(*shape)
        frac = sharding.replicated_fraction(abstract, sharding.param_shardings(abstract, mesh))
        assert frac <= 0.02, (shape, frac)
    mesh = sharding.make_mesh(1, 8, 1)
    shards = sharding.param_shardings(abstract, mesh)
    per_device = sum(int(np.prod(s.shard_shape(x.shape))) for x, s in zip(leaves, jax.tree.leaves(shards), strict=True))
    assert per_device * 8 < 1.02 * sum(int(np.prod(x.shape)) for x in leaves)


def test_shard_batch():
    mesh = sharding.make_mesh(data=2, fsdp=2, tensor=2)
    batch = Batch(
        input_ids=np.zeros((4, 8), np.int32),
        attention_mask=np.ones((4, 8), np.int32),
        positions=np.zeros((3, 4, 8), np.int32),
        rgb={"segment_ids": np.zeros(16, np.int32)},
    )
    out = sharding.shard_batch(batch, mesh)
    assert out.input_ids.sharding.spec == PartitionSpec(("data", "fsdp"), None)
    assert out.positions.sharding.spec == PartitionSpec(None, ("data", "fsdp"), None)
    assert out.rgb["segment_ids"].sharding.is_fully_replicated
    assert out.depth is None and out.loss_mask is None
    stacked = sharding.batch_shardings(stack([batch, batch]), mesh, stacked=True)
    assert stacked.positions.spec == PartitionSpec(None, None, ("data", "fsdp"), None)
    with pytest.raises(ValueError, match=r"batch.input_ids: batch size 3 not divisible by data\*fsdp = 4"):
        sharding.shard_batch(Batch(np.zeros((3, 8), np.int32), np.zeros((3, 8), np.int32), np.zeros((3, 3, 8))), mesh)


def test_sharded_forward_with_activation_constraints_equals_unsharded():
    """The decoder under the rules table (params and batch sharded, activations constrained) = single-device.

    Text only: the vision tower's multi-dim `DenseGeneral` kernels cannot take their logical constraint under a global
    mesh yet (flax constrains the flattened init shape); the sharded vision path is covered by test_hf_api (params
    sharded, no activation constraints).
    """
    config = tiny_config(tie_word_embeddings=False)
    model = SpatialPointModel(config)
    boxed = jax.jit(lambda key: init_params(config, key))(jax.random.key(0))  # jitted: eager init is slow
    params = sharding.unbox(boxed)
    b, t = 4, 12
    ids = np.random.default_rng(0).integers(0, 400, (b, t)).astype(np.int32)
    mask = np.ones((b, t), np.int32)
    mask[1, :5] = 0  # left padding in one row
    batch = Batch(
        input_ids=ids,
        attention_mask=mask,
        positions=(np.cumsum(mask, axis=1) - 1).clip(0)[None].repeat(3, 0).astype(np.int32),
    )
    forward = jax.jit(lambda p, x: model.apply({"params": p}, model.apply({"params": p}, x), method="logits"))
    want = np.asarray(forward(params, batch))
    mesh = sharding.make_mesh(data=2, fsdp=2, tensor=2)
    shards = sharding.param_shardings(boxed, mesh)
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.LOGICAL_RULES):
        got = forward(jax.device_put(params, shards), sharding.shard_batch(batch, mesh))
    assert got.sharding.spec[0] == ("data", "fsdp")
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5, rtol=0)
    assert np.abs(want).max() > 0.1
