"""Building blocks shared by the vision tower and the text decoder.

Norms compute their statistics in float32 (as HF does) and return the input dtype. Attention is one wrapper over
`jax.nn.dot_product_attention` (XLA on CPU, cuDNN on GPU; softmax in float32) taking a boolean mask built from
segment ids and/or positions. Einsum letters: B batch, T query length, S key length, N query heads, K kv heads,
H head dim.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

REMAT_POLICIES = ("none", "full", "dots", "dots_with_no_batch_dims")


class LayerNorm(nn.Module):
    """LayerNorm over the last axis with a learned scale and bias (torch `nn.LayerNorm`)."""

    epsilon: float = 1e-6
    axis_name: str = "norm"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        scale = self.param("scale", nn.with_logical_partitioning(nn.initializers.ones, (self.axis_name,)), (d,))
        bias = self.param("bias", nn.with_logical_partitioning(nn.initializers.zeros, (self.axis_name,)), (d,))
        x32 = x.astype(jnp.float32)
        mean = x32.mean(-1, keepdims=True)
        var = jnp.square(x32 - mean).mean(-1, keepdims=True)
        y = (x32 - mean) * jax.lax.rsqrt(var + self.epsilon)
        return (y * scale + bias).astype(x.dtype)


class RMSNorm(nn.Module):
    """Qwen3 RMSNorm: normalise in float32, cast back to the input dtype, then multiply by the scale (no offset)."""

    epsilon: float = 1e-6
    axis_name: str = "norm"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        scale = self.param("scale", nn.with_logical_partitioning(nn.initializers.ones, (self.axis_name,)), (d,))
        x32 = x.astype(jnp.float32)
        y = (x32 * jax.lax.rsqrt(jnp.square(x32).mean(-1, keepdims=True) + self.epsilon)).astype(x.dtype)
        return y * scale.astype(x.dtype)


class Einsum(nn.Module):
    """A projection `einsum(eqn, x, kernel) [+ bias]` whose kernel keeps its multi-axis shape and logical names.

    flax's `DenseGeneral` initialises a flattened 2-D kernel, so multi-axis logical names (e.g. `[D, 3, nv, dv]`)
    break under `nn.logical_axis_rules`; this module creates the parameter in its final shape.
    """

    eqn: str
    shape: tuple[int, ...]
    axes: tuple[str, ...]
    bias_axes: tuple[str, ...] | None = None  # None: no bias; else the bias has the output axes' names
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal()
    dtype: jnp.dtype = jnp.float32
    param_dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        init = nn.with_logical_partitioning(self.kernel_init, self.axes)
        kernel = self.param("kernel", init, self.shape, self.param_dtype)
        y = jnp.einsum(self.eqn, x.astype(self.dtype), kernel.astype(self.dtype))
        if self.bias_axes is None:
            return y
        bias_shape = y.shape[y.ndim - len(self.bias_axes) :]
        bias_init = nn.with_logical_partitioning(nn.initializers.zeros, self.bias_axes)
        return y + self.param("bias", bias_init, bias_shape, self.param_dtype).astype(self.dtype)


def rotate_half(x: jax.Array) -> jax.Array:
    """`[x1, x2] -> [-x2, x1]` over the last axis (dim d pairs with d + H/2)."""
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([-x2, x1], axis=-1)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """`x * cos + rotate_half(x) * sin`, in the dtype of `cos`/`sin`; `cos`, `sin` broadcast against `x`."""
    x = x.astype(cos.dtype)
    return x * cos + rotate_half(x) * sin


def segment_mask(q_segment_ids: jax.Array, kv_segment_ids: jax.Array) -> jax.Array:
    """`[B, T]`, `[B, S]` int ids → `[B, 1, T, S]` bool: a query sees the keys of its own segment only."""
    return (q_segment_ids[:, :, None] == kv_segment_ids[:, None, :])[:, None]


def causal_mask(q_positions: jax.Array, kv_positions: jax.Array) -> jax.Array:
    """`[B, T]`, `[B, S]` int positions → `[B, 1, T, S]` bool: a query sees keys at positions <= its own."""
    return (kv_positions[:, None, :] <= q_positions[:, :, None])[:, None]


def attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Scaled dot-product attention, scale H^-0.5, float32 softmax, grouped-query when K < N.

    Args:
      q: `[B, T, N, H]`. k, v: `[B, S, K, H]` with N a multiple of K (query head j uses kv head j // (N/K)).
      mask: bool, broadcastable to `[B, N, T, S]`; True = may attend. Every query row needs at least one True.

    Returns:
      `[B, T, N, H]` in the dtype of `q`.
    """
    return jax.nn.dot_product_attention(q, k, v, mask=mask)


def remat(module: type[nn.Module], policy: str, prevent_cse: bool = True) -> type[nn.Module]:
    """Wrap a Linen module class for rematerialisation under `policy` (one of REMAT_POLICIES).

    `none` keeps every activation (no wrapper), `full` recomputes everything in the backward pass, `dots` saves
    matmul outputs, `dots_with_no_batch_dims` saves only matmuls without batch dimensions (weights x activations).
    Pass `prevent_cse=False` inside `nn.scan`, where the loop already keeps XLA from merging the recomputation away.
    """
    if policy == "none":
        return module
    policies = {
        "full": None,
        "dots": jax.checkpoint_policies.checkpoint_dots,
        "dots_with_no_batch_dims": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
    }
    if policy not in policies:
        raise ValueError(f"runtime.remat_policy = {policy!r}; expected one of {REMAT_POLICIES}")
    return nn.remat(module, policy=policies[policy], prevent_cse=prevent_cse)


def unrolled_scan(
    module: nn.Module, stacked_params: Any, carry: Any, xs: Any, *broadcast: Any, method: Callable | None = None
) -> tuple[Any, Any]:
    """What `nn.scan(..., variable_axes={"params": 0}, in_axes=(0, nn.broadcast, ...))` computes, as a Python loop
    over the leading `layers` axis of `stacked_params` (`runtime.scan_layers=False`: one tree for both).

    `module` is detached (`parent=None`) and applied functionally to each slice: `(carry, xs[i], *broadcast) ->
    (carry, y_i)` (its `__call__`, or `method(module, ...)`). Returns the last carry and the `y_i` stacked.
    """
    n = jax.tree.leaves(stacked_params)[0].shape[0]
    ys = []
    for i in range(n):
        take = lambda a, i=i: a[i]
        params = jax.tree.map(take, stacked_params)
        carry, y = module.apply({"params": params}, carry, jax.tree.map(take, xs), *broadcast, method=method)
        ys.append(y)
    return carry, jax.tree.map(lambda *a: jnp.stack(a), *ys)
