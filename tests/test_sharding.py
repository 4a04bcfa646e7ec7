"""Mesh, the rules table (divisibility fallback), the 4B replication budget, sharded forward = unsharded, and live
activation sharding: the compiled train step on fsdp 4 x tensor 2 lays its named activations out as the rules say."""

from __future__ import annotations

import re

import flax.linen as nn
import jax
import numpy as np
import pytest
from helpers import XLA_DEFAULT_LEVEL
from hf_reference import tiny_config
from jax.sharding import PartitionSpec
from paths import REFERENCE_4B, needs_reference_4b

from sp_jax import sharding
from sp_jax.configs.common import STAGE2
from sp_jax.hf import checkpoint
from sp_jax.models.adapter import build_model
from sp_jax.models.batch import Batch, stack
from sp_jax.models.config import ModelConfig
from sp_jax.models.model import SpatialPointModel, init_params
from sp_jax.train import state as state_lib
from sp_jax.train import step as st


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


def test_init_program_compiles_for_one_run_and_gives_the_default_levels_values(monkeypatch):
    def init(rng):
        a, b = jax.random.split(rng)
        boxed = nn.with_logical_partitioning(nn.initializers.truncated_normal(0.02), ("embed", "mlp"))
        return {"w": boxed(a, (64, 48)), "b": jax.random.uniform(b, (48,))}

    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=8")  # no level of its own
    program = sharding.init_program(init)
    rng = jax.random.key(7)
    # The options reach XLA (a private field of the lowering: no public accessor); only compile time can tell
    # otherwise, and tests never time.
    assert dict(program.lower(rng)._lowering._compiler_options_kvs) == sharding.INIT_COMPILER_OPTIONS
    got = program(rng)
    want = jax.jit(lambda r: sharding.unbox(init(r)), compiler_options=XLA_DEFAULT_LEVEL)(rng)
    assert jax.tree.map(lambda x, y: np.array_equal(x, y), got, want) == {"w": True, "b": True}  # bit for bit
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0")  # the user's own level is kept
    assert dict(sharding.init_program(init).lower(rng)._lowering._compiler_options_kvs) == {}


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


def _text_batch(b: int = 4, t: int = 12) -> dict[str, np.ndarray]:
    ids = np.random.default_rng(0).integers(0, 400, (b, t)).astype(np.int32)
    mask = np.ones((b, t), np.int32)
    mask[1, :5] = 0  # left padding in one row
    return Batch(
        input_ids=ids,
        attention_mask=mask,
        positions=(np.cumsum(mask, axis=1) - 1).clip(0)[None].repeat(3, 0).astype(np.int32),
    )


def test_sharded_forward_with_activation_constraints_equals_unsharded():
    """The decoder traced under `sharding.logical_rules` (params and batch sharded, activations constrained) =
    single-device, and the constraints are in the traced program."""
    config = tiny_config(tie_word_embeddings=False)
    model = SpatialPointModel(config)
    boxed = jax.jit(lambda key: init_params(config, key))(jax.random.key(0))  # jitted: eager init is slow
    params = sharding.unbox(boxed)
    batch = _text_batch()
    mesh = sharding.make_mesh(data=2, fsdp=2, tensor=2)

    def forward(p, x, mesh=None):
        with sharding.logical_rules(mesh):
            return model.apply({"params": p}, model.apply({"params": p}, x), method="logits")

    want = np.asarray(jax.jit(forward)(params, batch))
    sharded = jax.jit(lambda p, x: forward(p, x, mesh))
    args = jax.device_put(params, sharding.param_shardings(boxed, mesh)), sharding.shard_batch(batch, mesh)
    assert "sharding_constraint" in sharded.lower(*args).as_text()
    got = sharded(*args)
    assert got.sharding.spec[0] == ("data", "fsdp")
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5, rtol=0)
    assert np.abs(want).max() > 0.1


# --- live activation sharding in the compiled train step --------------------------------------------------------------

# eps 1e-6: AdamW's first update lr·g/(|g| + eps) turns a gradient's rounding difference δ into up to lr·δ/eps of a
# parameter, and the sharded step sums its gradients in another order; at eps 1e-8 one near-zero gradient of 24576
# once moved a parameter by 1.23e-5 against the 1e-5 bound below (CI, 2026-12-22).
OPTIM = dict(lr=1e-3, warmup_frac=0.0, end_lr_frac=0.0, b1=0.9, b2=0.999, eps=1e-6, weight_decay=0.0, clip_norm=1.0)
# Named intermediates of the decoder, with the logical axes the models constrain them to (models/text.py): the
# attention output entering o_proj [B, T, N, H] and every decoder layer's output [B, T, D].
NAMED_ACTIVATIONS = {
    "o_proj input": ("batch", "length", "act_heads", None),
    "decoder layer output": ("batch", "length", "act_embed"),
}


def _spec_of(spec: PartitionSpec, ndim: int, mesh, keep_trivial: bool = False) -> tuple:
    """A spec as a full-length tuple of mesh-axis tuples, size-1 mesh axes dropped unless `keep_trivial` (the
    partitioner reports P('fsdp') for P(('data', 'fsdp'), None, None) when data = 1)."""
    spec = list(spec) + [None] * (ndim - len(spec))
    axes = [() if a is None else (a,) if isinstance(a, str) else tuple(a) for a in spec]
    return tuple(tuple(a for a in dim if keep_trivial or mesh.shape[a] > 1) for dim in axes)


COLLECTIVES = ("all-reduce", "reduce-scatter", "all-gather", "all-to-all", "collective-permute")


def _head_loop_collectives(hlo: str) -> list[list[tuple[int, ...]]]:
    """For each while loop of a compiled module whose own body (its fusions and calls, not nested loops) runs the LM
    head (a dot from `SpatialPointModel.vocab_major_logits`): the shapes of the arrays its collectives produce."""
    computations, name = {}, None
    for line in hlo.splitlines():
        if line and not line.startswith(" ") and line.rstrip().endswith("{"):
            name = line.split()[1 if line.startswith("ENTRY") else 0].lstrip("%")
            computations[name] = []
        elif name is not None:
            computations[name].append(line)

    def own(comp: str) -> list[str]:
        """The lines of `comp` and of the computations it calls, except the bodies / conditions of its loops."""
        lines, todo, seen = [], [comp], set()
        while todo:
            c = todo.pop()
            if c in seen or c not in computations:
                continue
            seen.add(c)
            lines += computations[c]
            for line in computations[c]:
                for group in re.findall(r"(?:calls|to_apply|branch_computations)=\{?([%\w.\-, ]+)", line):
                    todo += [n.strip().lstrip("%") for n in group.split(",")]
        return lines

    found = []
    for lines in computations.values():
        for line in lines:
            body = re.search(r" while\(.*body=%([\w.\-]+)", line)
            if body and any(" dot(" in x and "SpatialPointModel.vocab_major_logits" in x for x in own(body.group(1))):
                moved = []
                for x in own(body.group(1)):
                    op = next((k for k in COLLECTIVES if f" {k}(" in x or f" {k}-start(" in x), None)
                    if op:
                        result = x.split("=", 1)[1].split(f" {op}")[0]
                        moved += [
                            tuple(int(d) for d in dims.split(",") if d) for dims in re.findall(r"\[([\d,]*)\]", result)
                        ]
                found.append(moved)
    return found


def _capture_activations(seen: dict):
    """A flax method interceptor recording the shape and the compiled sharding of the named intermediates (via
    `jax.debug.inspect_array_sharding`, which reports the partitioner's choice for that value)."""

    def record(name, x):
        jax.debug.inspect_array_sharding(x, callback=lambda s: seen.setdefault(name, (x.shape, s.spec)))

    def interceptor(next_fun, args, kwargs, context):
        module = context.module
        if context.method_name == "__call__" and module.name == "o_proj":
            record("o_proj input", args[0])
        out = next_fun(*args, **kwargs)
        if context.method_name == "__call__" and type(module).__name__ == "_DecoderLayer":
            record("decoder layer output", out[0])
        return out

    return nn.intercept_methods(interceptor)


def _train_setup(config, mesh, batch: Batch, state: state_lib.TrainState | None = None):
    """(compiled-on-call train step, state, stacked batch) on `mesh`: a fresh state, or a copy of `state` on the mesh
    (through the host: `device_put` alone may share buffers that the other step's donation deletes)."""
    model = build_model(config)
    layout = state_lib.state_layout(model.init, mesh, OPTIM, STAGE2, total_steps=10)
    if state is None:
        state = state_lib.fresh_state(layout, state_lib.random_params(layout, model.init, 0))
    else:
        state = jax.device_put(jax.tree.map(np.asarray, state), layout.shardings)
    stacked = stack([batch])
    batch_sh = sharding.batch_shardings(stacked, mesh, stacked=True)
    step = st.make_train_step(model, layout, batch_sh, logits_chunk=8)
    return step, state, jax.device_put(stacked, batch_sh)


def test_train_step_activations_follow_the_rules_and_match_unsharded():
    """fsdp 4 x tensor 2: the compiled step's named activations are sharded as the rules table resolves their logical
    axes (batch over fsdp, heads over tensor), the traced program carries the constraints, the LM head's chunk loop
    moves nothing vocabulary-sized between devices, and the loss and updated parameters equal a one-device run."""
    config = tiny_config()
    batch = _text_batch(b=4, t=12)
    targets = np.roll(batch.input_ids, -1, axis=1)
    loss_mask = np.zeros(targets.shape, np.float32)
    loss_mask[:, 6:-1] = 1
    batch = batch.replace(targets=targets, loss_mask=loss_mask)

    single = sharding.make_mesh(data=1, fsdp=1, tensor=1, devices=jax.devices()[:1])
    one_step, one_state, one_stacked = _train_setup(config, single, batch)
    mesh = sharding.make_mesh(data=1, fsdp=4, tensor=2)
    # The same initial state, copied onto the mesh before the one-device step consumes it (donated): no second init.
    step, state, stacked = _train_setup(config, mesh, batch, state=one_state)
    want_state, want = one_step(one_state, one_stacked)
    want_params = jax.tree.map(np.asarray, want_state.params)

    seen: dict = {}
    with _capture_activations(seen):
        lowered = step.lower(state, stacked)
        sharded_step = lowered.compile()  # run below too: one compile of the sharded step (the probes are compile-only)
    text = lowered.as_text()
    compiled = {}
    for name, logical in NAMED_ACTIVATIONS.items():
        shape, spec = seen[name]
        expected = sharding.logical_to_spec(logical, shape, mesh)  # the rules table's resolution
        compiled[name] = _spec_of(spec, len(shape), mesh)
        assert compiled[name] == _spec_of(expected, len(shape), mesh), (name, spec, expected)
        # The constraint itself is in the traced program (not merely inferred from the parameter shardings).
        dims = _spec_of(expected, len(shape), mesh, keep_trivial=True)
        constraint = ", ".join("{" + ", ".join(f'"{a}"' for a in axes) + "}" for axes in dims)
        assert "sharding_constraint %" in text and f"[{constraint}]>" in text, (name, constraint)
    assert compiled["o_proj input"] == (("fsdp",), (), ("tensor",), ())
    assert compiled["decoder layer output"] == (("fsdp",), (), ())
    # The LM head's chunk loop works on each shard's own rows against the gathered table (sp_jax/train/loss.py):
    # across `tensor` it reduces per-row values ([chunk] log-sum-exp terms, [chunk, D] row gradients), and nothing
    # vocabulary-sized (logits, their gradient, the head gradient) moves between devices per chunk.
    (moved,) = _head_loop_collectives(sharded_step.as_text())
    vocab_sizes = {config.text.vocab_size, config.text.vocab_size // mesh.shape["tensor"]}
    assert moved and not [shape for shape in moved if vocab_sizes & set(shape)], moved

    got_state, got = sharded_step(state, stacked)
    np.testing.assert_allclose(float(got["loss"]), float(want["loss"]), rtol=1e-6)
    np.testing.assert_allclose(float(got["grad_norm"]), float(want["grad_norm"]), rtol=1e-5)
    assert float(got["tokens"]) == float(want["tokens"]) == loss_mask.sum()
    # AdamW's first update is ~lr * sign(g) (lr 1e-3): 1e-5 is 1% of it (a wrong step moves parameters by ~lr).
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(np.asarray(a), b, atol=1e-5, rtol=0), got_state.params, want_params
    )
