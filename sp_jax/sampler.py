"""The one inference path: a model's processor + parameters + compiled forward and generation.

    sampler = Sampler.from_folder(path)                   # an HF Qwen3-VL / SpatialPoint folder or an sp-jax folder
    answers = sampler.answer([Request(rgb, depth_mm, "point to the mug", intrinsics)], max_new_tokens=64)
    answers[0].text, answers[0].points, answers[0].xyz_m  # `sp_jax.points.Prediction`

Requests go through the input pipeline's `Processor` (resize, depth encoding, patches, chat template, M-RoPE
positions: computed once, on the host) and a left-padded `collate` into a `models.batch.Batch`; `generate(batch)` runs
the jitted prefill + decode loop (`sp_jax.generate`) on it. Every client is thin: `hf.api.Model` (HF-style processor
outputs → a Batch), `sp-jax eval run` and the trainer's periodic evaluation (bench queries → requests), `sp-jax
predict` (one frame) and the image-dependence check (teacher-forced batches from `batch`).

Shapes are bucketed so repeated calls reuse compiled programs: the sequence is padded to a bucket, the patches to a
bucket of whole merge blocks; the padding is cut off the results. A run of batches (a bench's generation) passes one
`GrowingShapes`, so that a batch is padded up to the largest before it and compiles nothing new.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sp_jax import depth as depth_lib
from sp_jax import generate as gen
from sp_jax import points as points_lib
from sp_jax import sharding
from sp_jax.hf import checkpoint
from sp_jax.input_pipeline.processor import Processor, check_rgb, collate
from sp_jax.models.batch import Batch
from sp_jax.models.config import ModelConfig
from sp_jax.models.model import SpatialPointModel, init_params

GREEDY = gen.SamplingConfig()
DEFAULT_MAX_NEW_TOKENS = 128


def bucket(n: int, minimum: int = 16) -> int:
    """Round `n` up to a compile bucket: 4 buckets per power of two (<= 25% padding), at least `minimum`."""
    if n <= minimum:
        return minimum
    step = 2 ** max(n.bit_length() - 3, 0)
    return -(-n // step) * step


@dataclasses.dataclass
class GrowingShapes:
    """The largest (tokens, patches) of the batches built with it so far. `request_batch` pads a smaller batch up to
    them, so a run of batches compiles a program only for a batch larger than all before it, not for every bucket."""

    length: int = 0
    patches: int = 0


@dataclasses.dataclass(frozen=True)
class Request:
    """One query: RGB uint8 `[H, W, 3]`, depth uint16 mm `[H, W]` or None, the instruction, the camera intrinsics
    (fx, fy, cx, cy; needed for XYZ and the `xyz` depth encoding) and, for teacher forcing, the answer."""

    rgb: np.ndarray
    depth_mm: np.ndarray | None
    instruction: str
    intrinsics: Sequence[float] | None = None
    answer: str | None = None


def eos_and_pad_ids(generation_config: dict[str, Any], config: ModelConfig) -> tuple[tuple[int, ...], int]:
    """(eos ids, pad id) of a model: its `generation_config.json` values, else the config's eos (pad = first eos)."""
    eos = generation_config.get("eos_token_id", config.text.eos_token_id)
    eos_ids = tuple(int(e) for e in (eos if isinstance(eos, list | tuple) else [eos]))
    return eos_ids, int(generation_config.get("pad_token_id", eos_ids[0]))


def load_folder(
    path: str | os.PathLike, dtype: Any = jnp.float32, mesh: jax.sharding.Mesh | None = None
) -> tuple[ModelConfig, Any, dict[str, Any] | None]:
    """(config, params, generation_config or None) of an HF or sp-jax folder. With `mesh`, parameters land sharded
    by the logical-axis rules of `sp_jax.sharding` (each tensor placed straight into its shards)."""
    folder = Path(path)
    shardings = None
    if mesh is not None:
        config = ModelConfig.from_json(folder)
        abstract = jax.eval_shape(lambda: init_params(config, jax.random.key(0)))
        shardings = sharding.param_shardings(abstract, mesh)
    if checkpoint.is_sp_jax_folder(folder):
        config, params = checkpoint.load_sp_jax_folder(folder, shardings)
        params = jax.tree.map(lambda x: x.astype(dtype), params)
    else:
        config, params = checkpoint.load_hf_folder(folder, shardings, dtype)
    gen_file = folder / "generation_config.json"
    return config, params, json.loads(gen_file.read_text()) if gen_file.exists() else None


def request_batch(
    processor: Processor,
    requests: Sequence[Request],
    padding_side: str = "left",
    pad_to_length: int | None = None,
    pad_patches_to: int | None = None,
    grow: GrowingShapes | None = None,
) -> Batch:
    """Requests → a Batch through `processor` (prompts, or prompt + answer where `Request.answer` is set): the one
    batching path of inference, also used without parameters (the image-dependence check's teacher-forced batches).
    Shapes default to buckets, with `grow` at least its shapes (which it then records). Depth goes to the model only
    when its config has a depth input."""
    p = processor
    examples = [
        p(r.rgb, r.depth_mm if p.depth_enabled else None, r.instruction, r.answer, r.intrinsics) for r in requests
    ]
    length = pad_to_length or bucket(max(len(e["input_ids"]) for e in examples))
    patches = pad_patches_to or bucket(sum(len(e["rgb"]["pixel_values"]) for e in examples))
    if grow is not None:
        grow.length = length = max(length, grow.length)
        grow.patches = patches = max(patches, grow.patches)
    return collate(examples, p.model_config.vision, length, patches, padding_side, pad_token_id=p.pad_id)


class Sampler:
    """Processor + parameters + compiled programs of one model.

    `processor` defaults to `folder`'s (`Processor.from_folder`: its tokenizer and preprocessor config when it has
    them), else `Processor(config)` (the packaged tokenizer and Qwen3-VL-4B preprocessing), built on first use;
    `generation_config` (eos / pad ids) to the one `checkpoint.generation_config_dict` writes. With `mesh`, inputs
    are replicated over it and XLA propagates the parameter shardings.
    """

    def __init__(
        self,
        config: ModelConfig,
        params: Any,
        processor: Processor | None = None,
        generation_config: dict[str, Any] | None = None,
        mesh: jax.sharding.Mesh | None = None,
        folder: str | os.PathLike | None = None,
    ):
        self.config, self.params, self.mesh = config, params, mesh
        self.folder = None if folder is None else Path(folder)
        self._processor = processor
        self.generation_config = dict(generation_config or checkpoint.generation_config_dict(config))
        self.eos_ids, self.pad_id = eos_and_pad_ids(self.generation_config, config)
        module = SpatialPointModel(config)

        def logits(p: dict[str, Any], b: Batch) -> jax.Array:
            with sharding.logical_rules(mesh):  # the model's activation constraints act on a mesh
                return module.apply({"params": p}, module.apply({"params": p}, b), method="logits")

        self._logits = jax.jit(logits)

    @classmethod
    def from_folder(
        cls, path: str | os.PathLike, dtype: Any = jnp.float32, mesh: jax.sharding.Mesh | None = None
    ) -> Sampler:
        """The model of an HF or sp-jax folder (its processor: the folder's tokenizer and preprocessor config)."""
        config, params, generation_config = load_folder(path, dtype, mesh)
        return cls(config, params, None, generation_config, mesh, path)

    @property
    def processor(self) -> Processor:
        if self._processor is None:  # built on first use: loading the tokenizer takes a moment
            folder = self.folder
            self._processor = Processor(self.config) if folder is None else Processor.from_folder(folder, self.config)
        return self._processor

    def with_processor(self, processor: Processor) -> Sampler:
        """The same model and compiled programs with another host preprocessing."""
        other = copy.copy(self)
        other._processor = processor
        return other

    # --- requests -> batches ---------------------------------------------------------------------------------------

    def batch(
        self,
        requests: Sequence[Request],
        padding_side: str = "left",
        pad_to_length: int | None = None,
        pad_patches_to: int | None = None,
        grow: GrowingShapes | None = None,
    ) -> Batch:
        """Requests → a Batch (prompts, or prompt + answer where `Request.answer` is set). Shapes default to buckets
        (`request_batch`: with `grow`, at least the largest batch built with it).

        Depth goes to the model only when its config has a depth input; an RGB-only model ignores a request's depth.
        """
        return request_batch(self.processor, requests, padding_side, pad_to_length, pad_patches_to, grow)

    def _put(self, batch: Batch) -> Batch:
        if self.mesh is None:
            return jax.device_put(batch)
        return jax.device_put(batch, jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec()))

    # --- the compiled programs -------------------------------------------------------------------------------------

    def logits(self, batch: Batch) -> jax.Array:
        """float32 logits [B, T, V] of a batch (rows at padding positions mean nothing)."""
        return self._logits(self.params, self._put(batch.without_training_fields()))

    def generate(
        self,
        batch: Batch,
        max_new_tokens: int,
        sampling: gen.SamplingConfig = GREEDY,
        rng: jax.Array | None = None,
        eos_ids: Sequence[int] | None = None,
        pad_id: int | None = None,
        log_probs: bool = False,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """New token ids [B, n] (n <= max_new_tokens: as long as the longest row) for a left-padded prompt batch;
        rows that stopped early are padded with `pad_id`. `batch.rope_deltas` continue the M-RoPE positions. With
        `log_probs`, (ids, their log-probabilities [B, n] float32: `sp_jax.generate.decode_loop`)."""
        if max_new_tokens < 1:
            raise ValueError(f"max_new_tokens must be >= 1, got {max_new_tokens}")
        if batch.rope_deltas is None:
            raise ValueError("batch.rope_deltas: needed to continue the M-RoPE positions (collate sets them)")
        if (np.asarray(batch.attention_mask)[:, -1] == 0).any():
            raise ValueError("generate expects left padding: the last column of attention_mask must be 1 in every row")
        out = gen.generate_jit(
            self.params,
            self._put(batch.without_training_fields().replace(rope_deltas=None)),
            jnp.asarray(batch.rope_deltas, jnp.int32),
            jax.random.key(0) if rng is None else rng,
            config=self.config,
            max_new_tokens=int(max_new_tokens),
            eos_ids=tuple(int(e) for e in (self.eos_ids if eos_ids is None else eos_ids)),
            pad_id=int(self.pad_id if pad_id is None else pad_id),
            sampling=sampling,
            mesh=self.mesh,
            log_probs=log_probs,
        )
        n = int(out[1])
        tokens = np.asarray(out[0])[:, :n]
        return (tokens, np.asarray(out[2])[:, :n]) if log_probs else tokens

    # --- requests -> answers ---------------------------------------------------------------------------------------

    def decode(self, tokens: np.ndarray) -> list[str]:
        """New token ids [B, n] → answer texts (special tokens skipped)."""
        return self.processor.tokenizer.batch_decode(np.asarray(tokens), skip_special_tokens=True)

    def answer(
        self,
        requests: Sequence[Request],
        max_new_tokens: int,
        sampling: gen.SamplingConfig = GREEDY,
        rng: jax.Array | None = None,
    ) -> list[points_lib.Prediction]:
        """Generate for every request: the answer texts, their parsed (u, v, Z) points and camera XYZ in metres."""
        texts = self.decode(self.generate(self.batch(requests), max_new_tokens, sampling, rng))
        return [
            points_lib.Prediction.of_answer(text.strip(), (r.rgb.shape[1], r.rgb.shape[0]), r.intrinsics)
            for text, r in zip(texts, requests, strict=True)
        ]

    def predict(
        self,
        rgb: np.ndarray,
        depth_mm: np.ndarray | None,
        instruction: str,
        intrinsics: Sequence[float],
        *,
        depth_scale_mm: float = 1.0,
        max_new_tokens: int = DEFAULT_MAX_NEW_TOKENS,
        do_sample: bool = False,
        seed: int = 0,
    ) -> points_lib.Prediction:
        """Answer `instruction` on one frame: `rgb` uint8 [H, W, 3] + `depth_mm` [H, W] (uint16 mm, or integer
        sensor units with `depth_scale_mm` mm per unit) seen by a camera with `intrinsics` (fx, fy, cx, cy) pixels.

        Greedy by default; `do_sample=True` uses the paper's sampling (`sp_jax.generate.PAPER_SAMPLING`, seeded by
        `seed`). An RGB-only model is given the RGB image only; the depth map is then optional (validated if given).
        Raises ValueError naming the argument for bad input; never for an answer without points.
        """
        k = depth_lib.check_intrinsics(intrinsics, "intrinsics")
        check_rgb(rgb)
        if depth_mm is not None:
            depth_mm = depth_lib.units_to_mm(depth_mm, depth_scale_mm, "depth_mm")
            if depth_mm.shape != rgb.shape[:2]:
                raise ValueError(f"depth_mm: size {depth_mm.shape} (H, W) differs from the rgb image's {rgb.shape[:2]}")
        if self.config.depth.enabled and depth_mm is None:
            raise ValueError(f"depth_mm: required by this model (depth.input = {self.config.depth.input!r})")
        if max_new_tokens < 1:
            raise ValueError(f"max_new_tokens: must be >= 1, got {max_new_tokens}")
        sampling = gen.PAPER_SAMPLING if do_sample else GREEDY
        return self.answer([Request(rgb, depth_mm, instruction, k)], max_new_tokens, sampling, jax.random.key(seed))[0]
