"""sp-jax: SpatialPoint (Qwen3-VL + a depth tower) in JAX/Flax."""

__version__ = "0.1.0"
