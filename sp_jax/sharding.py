"""Device mesh `('data', 'fsdp', 'tensor')` and the one logical-axis rules table.

Every parameter and the main activations carry logical axis names (docs/architecture.md). `LOGICAL_RULES` maps them
onto the mesh in flax's format (a priority-ordered list of `(logical name, mesh axes)`), so the same table drives both
`nn.with_logical_constraint` inside the model (under `nn.logical_axis_rules(LOGICAL_RULES)`) and the parameter
shardings built here.

The constraints act only while a function is traced under `logical_rules(mesh)` (the abstract mesh and this table);
the train step, the model's logits and generation enter it inside their jitted bodies, so their activations are laid
out as the table says rather than as XLA would guess from the parameter shardings.

Resolution follows flax (rules are tried in order; a mesh axis is used at most once per array) with one addition for
parameters: a rule applies to a dimension only if the dimension's size is divisible by the mesh axes' total size. A
dimension that no rule can take stays replicated, and later "fallback" rules give its mesh axis to another dimension
(e.g. a vision width that does not divide `fsdp` leaves `fsdp` to the position-table rows). So any mesh works for any
config, and `replicated_fraction` reports what that costs.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from sp_jax.models.batch import VISION_FIELDS, Batch, batch_axes, vision_per_row

MESH_AXES = ("data", "fsdp", "tensor")
BATCH_AXES = ("data", "fsdp")

MeshAxes = str | tuple[str, ...] | None

# Priority-ordered. Tensor parallelism takes the head / MLP / vocab dimensions, FSDP the model-width dimensions; the
# trailing fallbacks only fire when a primary dimension does not divide its mesh axis.
LOGICAL_RULES: tuple[tuple[str, MeshAxes], ...] = (
    # activations
    ("batch", BATCH_AXES),
    ("length", None),
    ("act_embed", None),
    ("act_heads", "tensor"),
    ("act_vocab", "tensor"),
    ("vit_tokens", None),
    # parameters: tensor parallel
    ("vocab", "tensor"),
    ("heads", "tensor"),
    ("kv_heads", "tensor"),
    ("mlp", "tensor"),
    ("vit_heads", "tensor"),
    ("vit_mlp", "tensor"),
    # parameters: fully sharded data parallel
    ("embed", "fsdp"),
    ("vit_embed", "fsdp"),
    ("vit_merge", "fsdp"),
    # fallbacks, tried only when the primary dimension above did not divide its mesh axis
    ("vocab", "fsdp"),
    ("mlp", "fsdp"),
    ("vit_mlp", "fsdp"),
    ("vit_pos", "fsdp"),
    ("vit_patch", "fsdp"),
    # never sharded
    ("layers", None),
    ("deepstack", None),
    ("head_dim", None),
    ("vit_head_dim", None),
    ("vit_qkv", None),
    ("norm", None),
)


def make_mesh(data: int = 1, fsdp: int = -1, tensor: int = 1, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A `jax.sharding.Mesh` over `('data', 'fsdp', 'tensor')`; one axis may be -1 (= all remaining devices).

    Built with `jax.sharding.Mesh` (Auto axes) on purpose: `jax.make_mesh`'s default Explicit axes break Linen's
    logical sharding.
    """
    devices = list(jax.devices() if devices is None else devices)
    sizes = [data, fsdp, tensor]
    if sizes.count(-1) > 1:
        raise ValueError(f"make_mesh: at most one axis may be -1, got data={data} fsdp={fsdp} tensor={tensor}")
    if any(s == 0 or s < -1 for s in sizes):
        raise ValueError(f"make_mesh: axis sizes must be positive or -1, got data={data} fsdp={fsdp} tensor={tensor}")
    known = int(np.prod([s for s in sizes if s != -1]))
    if -1 in sizes:
        if len(devices) % known:
            raise ValueError(f"make_mesh: {len(devices)} devices not divisible by data*tensor*fsdp(known) = {known}")
        sizes[sizes.index(-1)] = len(devices) // known
    if int(np.prod(sizes)) != len(devices):
        raise ValueError(f"make_mesh: data*fsdp*tensor = {int(np.prod(sizes))} but {len(devices)} devices given")
    return Mesh(np.asarray(devices).reshape(sizes), MESH_AXES)


@contextlib.contextmanager
def logical_rules(mesh: Mesh | None, rules: Sequence[tuple[str, MeshAxes]] = LOGICAL_RULES) -> Iterator[None]:
    """Trace-time context under which the models' `nn.with_logical_constraint` calls act: `mesh` as the abstract
    mesh (allowed inside `jax.jit`, unlike `jax.set_mesh`) and the logical-axis `rules`. `mesh=None`: no constraints.

    Enter it inside the jitted function, so that the constraints are part of the traced program whatever context the
    caller has.
    """
    if mesh is None:
        yield
        return
    with jax.sharding.use_abstract_mesh(mesh.abstract_mesh), nn.logical_axis_rules(rules):
        yield


def _axes_size(mesh: Mesh, axes: MeshAxes) -> int:
    if axes is None:
        return 1
    axes = (axes,) if isinstance(axes, str) else axes
    return int(np.prod([mesh.shape[a] for a in axes]))


def _flat(axes: MeshAxes) -> tuple[str, ...]:
    if axes is None:
        return ()
    return (axes,) if isinstance(axes, str) else tuple(axes)


def logical_to_spec(
    names: Sequence[str | None],
    shape: Sequence[int],
    mesh: Mesh,
    rules: Sequence[tuple[str, MeshAxes]] = LOGICAL_RULES,
) -> PartitionSpec:
    """The PartitionSpec of one array with logical `names` and `shape` (divisibility-aware, see module doc)."""
    if len(names) != len(shape):
        raise ValueError(f"logical names {tuple(names)} do not match shape {tuple(shape)}")
    known = {rule for rule, _ in rules}
    unknown = [n for n in names if n is not None and n not in known]
    if unknown:
        raise ValueError(f"logical axis names {unknown} have no rule in the sharding table")
    result: list[MeshAxes] = [None] * len(names)
    assigned = [n is None for n in names]
    used: set[str] = set()
    for rule_name, mesh_axes in rules:
        for pos, name in enumerate(names):
            if assigned[pos] or name != rule_name:
                continue
            if mesh_axes is None:
                assigned[pos] = True
                continue
            axes = _flat(mesh_axes)
            if used.intersection(axes) or shape[pos] % _axes_size(mesh, axes):
                continue
            result[pos] = mesh_axes
            assigned[pos] = True
            used.update(axes)
    return PartitionSpec(*result)


def _is_box(x: Any) -> bool:
    return isinstance(x, nn.Partitioned)


def param_shardings(abstract: Any, mesh: Mesh, rules: Sequence[tuple[str, MeshAxes]] = LOGICAL_RULES) -> Any:
    """NamedShardings for a parameter tree whose leaves are flax `Partitioned` boxes (e.g. from
    `jax.eval_shape(model.init, ...)` with `nn.with_logical_partitioning`). Returns the unboxed tree structure."""

    def one(path: tuple[Any, ...], leaf: Any) -> NamedSharding:
        if not _is_box(leaf):
            raise ValueError(f"parameter {jax.tree_util.keystr(path)} carries no logical axis names")
        shape = leaf.value.shape
        try:
            spec = logical_to_spec(leaf.names, shape, mesh, rules)
        except ValueError as e:
            raise ValueError(f"parameter {jax.tree_util.keystr(path)}: {e}") from e
        return NamedSharding(mesh, spec)

    return jax.tree_util.tree_map_with_path(one, abstract, is_leaf=_is_box)


def unbox(tree: Any) -> Any:
    """Drop the logical-axis boxes: the plain nested dict of arrays (or ShapeDtypeStructs)."""
    return nn.meta.unbox(tree)


# XLA:CPU generates code at LLVM level 3 by default. A random init runs once, and at level 2 the mini model's init
# compiles in half the time (18.2 -> 8.7 s, the demo's 17.5 -> 7.5 s) with the same run time and the same parameters
# bit for bit (docs/performance.md). Other backends keep their defaults (not measured).
INIT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 2}


def init_program(init: Callable[[jax.Array], Any], out_shardings: Any = None) -> Callable[[jax.Array], Any]:
    """`rng -> unbox(init(rng))` jitted for a single run (`INIT_COMPILER_OPTIONS` on CPU, unless `XLA_FLAGS` sets a
    level of its own), each leaf created straight in `out_shardings` when given."""
    own_level = "xla_backend_optimization_level" in os.environ.get("XLA_FLAGS", "")
    options = INIT_COMPILER_OPTIONS if jax.default_backend() == "cpu" and not own_level else None
    return jax.jit(lambda rng: unbox(init(rng)), out_shardings=out_shardings, compiler_options=options)


def replicated_fraction(abstract: Any, shardings: Any) -> float:
    """Fraction of parameter bytes held in full on every device (leaves whose sharding splits nothing)."""
    leaves = jax.tree.leaves(unbox(abstract))
    shards = jax.tree.leaves(shardings, is_leaf=lambda x: isinstance(x, NamedSharding))
    if len(leaves) != len(shards):
        raise ValueError(f"replicated_fraction: {len(leaves)} parameters but {len(shards)} shardings")
    total = replicated = 0
    for leaf, sharding in zip(leaves, shards, strict=True):
        nbytes = int(np.prod(leaf.shape)) * np.dtype(leaf.dtype).itemsize
        total += nbytes
        if sharding.is_fully_replicated:
            replicated += nbytes
    return replicated / max(total, 1)


# --- batches ---------------------------------------------------------------------------------------------------------


def batch_sharding(mesh: Mesh, ndim: int, batch_axis: int = 0) -> NamedSharding:
    """Sharding of an array whose `batch_axis` is split over `('data', 'fsdp')`, everything else replicated."""
    spec = [None] * ndim
    spec[batch_axis] = BATCH_AXES
    return NamedSharding(mesh, PartitionSpec(*spec))


def params_mesh(params: Any) -> Mesh | None:
    """The mesh a parameter tree is sharded over, from its first leaf (one layout places every leaf on one mesh);
    None for host arrays or a one-device placement."""
    placement = getattr(jax.tree.leaves(params)[0], "sharding", None)
    return placement.mesh if isinstance(placement, NamedSharding) and placement.mesh.size > 1 else None


def batch_shard_count(mesh: Mesh) -> int:
    """How many ways a batch is split: the size of the batch mesh axes `('data', 'fsdp')`."""
    return _axes_size(mesh, BATCH_AXES)


def batch_shardings(batch: Batch, mesh: Mesh, stacked: bool = False) -> Batch:
    """Shardings for a host `Batch` (this process's rows), from its fields' `batch_axis` (models/batch.py): sequence
    fields and per-row vision inputs split over `('data', 'fsdp')`, a flat vision patch list replicated, absent fields
    None. `stacked`: the `[A, ...]` accumulation stack (a replicated leading axis). The global batch size (the host
    batch's times the process count) must divide `data * fsdp` (a silent replication would hide a misconfigured
    run)."""
    n = batch_shard_count(mesh)
    replicated = NamedSharding(mesh, PartitionSpec())
    out: dict[str, Any] = {}
    for name, axis in batch_axes().items():
        value = getattr(batch, name)
        if value is None:
            out[name] = None
        elif axis is None or (name in VISION_FIELDS and not vision_per_row(value, stacked)):
            out[name] = jax.tree.map(lambda _: replicated, value)
        else:
            axis += int(stacked)
            size = np.shape(jax.tree.leaves(value)[0])[axis] * jax.process_count()
            if size % n:
                raise ValueError(f"batch.{name}: batch size {size} not divisible by data*fsdp = {n}")
            out[name] = jax.tree.map(lambda x, axis=axis: batch_sharding(mesh, np.ndim(x), axis), value)
    return Batch(**out)


def shard_batch(batch: Batch, mesh: Mesh) -> Batch:
    """`jax.device_put` a host batch onto the mesh with `batch_shardings`."""
    return jax.device_put(batch, batch_shardings(batch, mesh))
