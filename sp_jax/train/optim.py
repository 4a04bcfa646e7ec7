"""Parameter groups and the optimiser: regex rules → AdamW groups with warm-up + cosine decay, or frozen.

A rule is `(regex, settings)`; `settings` is `None` for a frozen group or a dict with `lr_mult` (default 1.0),
`schedule` (`"cosine"` | `"constant"`, default cosine) and optional `name`. A parameter's path is its keys joined by
`/` (e.g. `depth_visual/blocks/attn/qkv/kernel`) and must `re.fullmatch` exactly one rule: overlapping rules are an
error rather than first-match-wins, so a config can never silently train (or freeze) a tensor it did not mean to.

Frozen groups get `optax.set_to_zero()` inside `optax.partition`, so they hold no optimiser state at all; clipping and
the reported gradient norm cover trainable parameters only.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax

FROZEN = "frozen"
Rule = tuple[str, Mapping[str, Any] | None]
# Leaves that AdamW does not decay (HF Trainer's convention: biases and norm scales).
_NO_DECAY = ("bias", "scale")


def path_str(path: tuple[Any, ...]) -> str:
    """`('visual', 'blocks', 'norm1', 'scale')` key path → `'visual/blocks/norm1/scale'`."""
    return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)


def flat_paths(tree: Any) -> list[str]:
    return [path_str(p) for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


@dataclasses.dataclass(frozen=True)
class Group:
    name: str
    regex: str
    lr_mult: float | None  # None = frozen
    schedule: str = "cosine"

    @property
    def frozen(self) -> bool:
        return self.lr_mult is None


def parse_rules(rules: Sequence[Rule]) -> list[Group]:
    groups = []
    for i, rule in enumerate(rules):
        if len(rule) != 2:
            raise ValueError(f"optim.groups[{i}] = {rule!r}: expected (regex, settings | None)")
        regex, settings = rule
        re.compile(regex)
        if settings is None:
            groups.append(Group(name=f"{FROZEN}:{regex}", regex=regex, lr_mult=None))
            continue
        settings = dict(settings)
        unknown = set(settings) - {"lr_mult", "schedule", "name"}
        if unknown:
            raise ValueError(f"optim.groups[{i}] ({regex!r}): unknown settings {sorted(unknown)}")
        schedule = settings.get("schedule", "cosine")
        if schedule not in ("cosine", "constant"):
            raise ValueError(f"optim.groups[{i}] ({regex!r}): schedule {schedule!r} not in ('cosine', 'constant')")
        groups.append(Group(settings.get("name", regex), regex, float(settings.get("lr_mult", 1.0)), schedule))
    names = [g.name for g in groups]
    if len(set(names)) != len(names):
        raise ValueError(f"optim.groups: duplicate group names {names}")
    return groups


def assign_groups(params: Any, groups: Sequence[Group]) -> Any:
    """Tree of group names, one per parameter. Raises naming every uncovered or doubly covered parameter."""
    uncovered, doubly = [], []

    def label(path, _):
        name = path_str(path)
        hits = [g.name for g in groups if re.fullmatch(g.regex, name)]
        if not hits:
            uncovered.append(name)
        elif len(hits) > 1:
            doubly.append(f"{name} -> {hits}")
        return hits[0] if hits else None

    labels = jax.tree_util.tree_map_with_path(label, params)
    problems = []
    if uncovered:
        problems.append(f"{len(uncovered)} parameter(s) match no rule: {uncovered}")
    if doubly:
        problems.append(f"{len(doubly)} parameter(s) match several rules: {doubly}")
    if problems:
        raise ValueError("optim.groups must cover every parameter exactly once; " + "; ".join(problems))
    return labels


def grouping_table(params: Any, labels: Any, groups: Sequence[Group]) -> str:
    """Human-readable table: group, regex, lr multiplier, tensors, parameters."""
    counts = {g.name: [0, 0] for g in groups}
    for leaf, name in zip(jax.tree.leaves(params), jax.tree.leaves(labels), strict=True):
        counts[name][0] += 1
        counts[name][1] += int(leaf.size)
    rows = [f"{'group':<28} {'regex':<34} {'lr_mult':>8} {'tensors':>8} {'params':>14}"]
    for g in groups:
        mult = "frozen" if g.frozen else f"{g.lr_mult:g}"
        rows.append(f"{g.name[:28]:<28} {g.regex[:34]:<34} {mult:>8} {counts[g.name][0]:>8} {counts[g.name][1]:>14,}")
    return "\n".join(rows)


def make_schedule(base_lr: float, kind: str, warmup_steps: int, total_steps: int, end_frac: float) -> optax.Schedule:
    """Linear warm-up from 0 to `base_lr`, then cosine decay to `end_frac * base_lr` at `total_steps` (or constant)."""
    if kind == "constant":
        return optax.join_schedules(
            [optax.linear_schedule(0.0, base_lr, max(warmup_steps, 1)), optax.constant_schedule(base_lr)],
            [warmup_steps],
        )
    return optax.warmup_cosine_decay_schedule(
        0.0, base_lr, warmup_steps, max(total_steps, warmup_steps + 1), end_value=base_lr * end_frac
    )


def trainable_global_norm(tree: Any, trainable: Any) -> jax.Array:
    """Global L2 norm over the leaves whose `trainable` mask entry is True."""
    leaves = [x for x, t in zip(jax.tree.leaves(tree), jax.tree.leaves(trainable), strict=True) if t]
    return optax.tree.norm(leaves) if leaves else jnp.zeros((), jnp.float32)


def clip_trainable_by_global_norm(max_norm: float, trainable: Any) -> optax.GradientTransformation:
    """`optax.clip_by_global_norm`, but the norm is taken over trainable leaves only (frozen grads do not count)."""

    def update(updates, state, params=None):
        del params
        norm = trainable_global_norm(updates, trainable)
        scale = jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-30))
        return jax.tree.map(lambda u: (u * scale).astype(u.dtype), updates), state

    return optax.GradientTransformation(lambda _: optax.EmptyState(), update)


@dataclasses.dataclass(frozen=True)
class Optimizer:
    tx: optax.GradientTransformation
    labels: Any  # tree of group names, like params
    trainable: Any  # tree of bools, like params
    groups: tuple[Group, ...]
    schedules: dict[str, optax.Schedule]  # trainable group name -> lr schedule (multiplier applied)

    def table(self, params: Any) -> str:
        return grouping_table(params, self.labels, self.groups)


def make_optimizer(params: Any, optim: Mapping[str, Any], rules: Sequence[Rule], total_steps: int) -> Optimizer:
    """AdamW per group of `rules` on `params` (arrays or `ShapeDtypeStruct`s), hyper-parameters from `optim`.

    Keys used: lr, warmup_frac (of `total_steps`), end_lr_frac, b1, b2, eps, weight_decay, clip_norm (0 = off).
    """
    groups = tuple(parse_rules(rules))
    warmup_steps = round(optim["warmup_frac"] * total_steps)
    labels = assign_groups(params, groups)
    trainable = jax.tree.map(lambda name: name is not None and not name.startswith(FROZEN), labels)
    if not any(jax.tree.leaves(trainable)):
        raise ValueError("optim.groups: every parameter is frozen; nothing would train")

    def decay_mask(tree):  # a callable, so it also works on partition's masked sub-trees
        return jax.tree_util.tree_map_with_path(lambda p, _: path_str(p).rsplit("/", 1)[-1] not in _NO_DECAY, tree)

    transforms, schedules = {}, {}
    for g in groups:
        if g.frozen:
            transforms[g.name] = optax.set_to_zero()
            continue
        sched = make_schedule(optim["lr"] * g.lr_mult, g.schedule, warmup_steps, total_steps, optim["end_lr_frac"])
        schedules[g.name] = sched
        transforms[g.name] = optax.adamw(
            sched, b1=optim["b1"], b2=optim["b2"], eps=optim["eps"], weight_decay=optim["weight_decay"], mask=decay_mask
        )
    chain = [optax.partition(transforms, labels)]
    if optim["clip_norm"]:
        chain.insert(0, clip_trainable_by_global_norm(optim["clip_norm"], trainable))
    return Optimizer(optax.chain(*chain), labels, trainable, groups, schedules)
