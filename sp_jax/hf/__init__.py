"""HF interop: `from_pretrained` (HF or sp-jax folders) → a `Model` with `logits` / `generate` / `predict` /
`save_pretrained`.

The folder ⇄ parameter-tree mapping is `sp_jax.hf.checkpoint`; `sp-jax convert` is `sp_jax.hf.cli`; the PyTorch
SpatialPoint module is `sp_jax.hf.torch_spatialpoint`.
"""

from typing import Any

__all__ = ["Model", "from_pretrained"]


def __getattr__(name: str) -> Any:
    # Resolved lazily, so `sp_jax.hf.torch_spatialpoint` (PyTorch only) imports without jax.
    if name in __all__:
        from sp_jax.hf import api

        return getattr(api, name)
    raise AttributeError(f"module 'sp_jax.hf' has no attribute {name!r}")
