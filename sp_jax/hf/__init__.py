"""HF interop: `from_pretrained` (HF or sp-jax folders) → a `Model` with `logits` / `generate` / `save_pretrained`.

The folder ⇄ parameter-tree mapping is `sp_jax.hf.checkpoint`; `sp-jax convert` is `sp_jax.hf.cli`.
"""

from sp_jax.hf.api import Model, from_pretrained

__all__ = ["Model", "from_pretrained"]
