"""Flax modules: Qwen3-VL vision tower, Qwen3 text decoder, SpatialPoint fusion."""
