"""HF safetensors folders ⇄ the sp-jax parameter tree, tensor by tensor.

The name/shape mapping is one table of `TensorSpec`s built from the config (`tensor_specs`): each spec ties one HF
tensor name (with `{i}` for a layer index) to a leaf of the canonical tree of docs/architecture.md, plus the reshape /
transpose between the two layouts. Loading and saving both walk that table, so they are inverses by construction.
A vision tower is described once (`vision_specs`) and placed by prefix, so SpatialPoint's depth tower
(`model.depth_visual.*` ⇄ `depth_visual/*`) is the same table under another prefix.

Loading never holds the whole state dict: every leaf is built from its own tensors (one layer at a time for stacked
leaves), straight into its target sharding. Saving writes safetensors shards of at most `max_shard_bytes` into a
temporary folder that is renamed into place only when complete, so a killed save never leaves a half-written folder.

The sp-jax format (`save_sp_jax_folder` / `load_sp_jax_folder`) is `config.json` (the HF config, same as an HF folder)
plus an orbax checkpoint of the parameter tree under `params/`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

from sp_jax.errors import UserError
from sp_jax.files import atomic_folder
from sp_jax.models.config import ModelConfig, VisionConfig

INDEX_NAME = "model.safetensors.index.json"
SINGLE_NAME = "model.safetensors"
# Files save_hf_folder writes itself; `write_extra` may not create them.
_RESERVED = ("config.json", "generation_config.json", INDEX_NAME, SINGLE_NAME)


@dataclasses.dataclass(frozen=True)
class TensorSpec:
    """One HF tensor (or a family `{i}` of per-layer tensors) ⇄ one parameter leaf.

    `shape` is the leaf's shape for ONE HF tensor (without the stacked `layers` axis). Linear weights (`n_in` set) are
    HF `[out, in...]`, flattened to `[out, in]`, transposed, and reshaped so the first `n_in` leaf dims are the input;
    other tensors are only reshaped (e.g. the qkv bias `[3D] → [3, nv, dv]`).
    """

    hf_name: str
    path: tuple[str, ...]
    hf_shape: tuple[int, ...]
    shape: tuple[int, ...]
    n_in: int | None = None
    layers: int | None = None  # stacked leaf of `layers` HF tensors; None: a single tensor

    def names(self) -> list[str]:
        if self.layers is None:
            return [self.hf_name]
        return [self.hf_name.format(i=i) for i in range(self.layers)]

    @property
    def leaf_shape(self) -> tuple[int, ...]:
        return self.shape if self.layers is None else (self.layers, *self.shape)

    def to_param(self, w: np.ndarray) -> np.ndarray:
        if self.n_in is None:
            return w.reshape(self.shape)
        return w.reshape(self.hf_shape[0], -1).T.reshape(self.shape)

    def to_hf(self, p: np.ndarray) -> np.ndarray:
        if self.n_in is None:
            return p.reshape(self.hf_shape)
        return p.reshape(math.prod(self.shape[: self.n_in]), -1).T.reshape(self.hf_shape)


def _linear(hf: str, path: tuple[str, ...], n_in_dims: tuple[int, ...], out_dims: tuple[int, ...], **kw: Any):
    """A Linear layer: HF weight `[prod(out), prod(in)]` (or `hf_shape` given) ⇄ kernel `[*in, *out]`."""
    hf_shape = kw.pop("hf_shape", (math.prod(out_dims), math.prod(n_in_dims)))
    return TensorSpec(hf, path, hf_shape, (*n_in_dims, *out_dims), n_in=len(n_in_dims), **kw)


def _vector(hf: str, path: tuple[str, ...], shape: tuple[int, ...], **kw: Any) -> TensorSpec:
    return TensorSpec(hf, path, (math.prod(shape),) if len(shape) > 1 else shape, shape, **kw)


def _merger_specs(hf: str, path: tuple[str, ...], width: int, norm_width: int, out: int, **kw: Any) -> list[TensorSpec]:
    return [
        _vector(f"{hf}.norm.weight", (*path, "norm", "scale"), (norm_width,), **kw),
        _vector(f"{hf}.norm.bias", (*path, "norm", "bias"), (norm_width,), **kw),
        _linear(f"{hf}.linear_fc1.weight", (*path, "fc1", "kernel"), (width,), (width,), **kw),
        _vector(f"{hf}.linear_fc1.bias", (*path, "fc1", "bias"), (width,), **kw),
        _linear(f"{hf}.linear_fc2.weight", (*path, "fc2", "kernel"), (width,), (out,), **kw),
        _vector(f"{hf}.linear_fc2.bias", (*path, "fc2", "bias"), (out,), **kw),
    ]


def vision_specs(v: VisionConfig, hf_prefix: str = "model.visual", tree_prefix: str = "visual") -> list[TensorSpec]:
    """One vision tower: `{hf_prefix}.*` ⇄ `{tree_prefix}/*` (the RGB tower, or SpatialPoint's depth tower)."""
    d, nv, dv, iv, o = v.hidden_size, v.num_heads, v.head_dim, v.intermediate_size, v.out_hidden_size
    m4 = v.merge_unit * d  # width of one merged 2x2 block
    b, p = f"{hf_prefix}.blocks.{{i}}", (tree_prefix, "blocks")
    blk = dict(layers=v.depth)
    patch_hf = (d, v.in_channels, v.temporal_patch_size, v.patch_size, v.patch_size)
    specs = [
        _linear(
            f"{hf_prefix}.patch_embed.proj.weight",
            (tree_prefix, "patch_embed", "kernel"),
            (v.patch_dim,),
            (d,),
            hf_shape=patch_hf,
        ),
        _vector(f"{hf_prefix}.patch_embed.proj.bias", (tree_prefix, "patch_embed", "bias"), (d,)),
        TensorSpec(
            f"{hf_prefix}.pos_embed.weight",
            (tree_prefix, "pos_embed", "embedding"),
            (v.num_position_embeddings, d),
            (v.num_position_embeddings, d),
        ),
    ]
    for norm in ("norm1", "norm2"):
        specs += [
            _vector(f"{b}.{norm}.weight", (*p, norm, "scale"), (d,), **blk),
            _vector(f"{b}.{norm}.bias", (*p, norm, "bias"), (d,), **blk),
        ]
    specs += [
        _linear(f"{b}.attn.qkv.weight", (*p, "attn", "qkv", "kernel"), (d,), (3, nv, dv), **blk),
        _vector(f"{b}.attn.qkv.bias", (*p, "attn", "qkv", "bias"), (3, nv, dv), **blk),
        _linear(f"{b}.attn.proj.weight", (*p, "attn", "proj", "kernel"), (nv, dv), (d,), **blk),
        _vector(f"{b}.attn.proj.bias", (*p, "attn", "proj", "bias"), (d,), **blk),
        _linear(f"{b}.mlp.linear_fc1.weight", (*p, "mlp", "fc1", "kernel"), (d,), (iv,), **blk),
        _vector(f"{b}.mlp.linear_fc1.bias", (*p, "mlp", "fc1", "bias"), (iv,), **blk),
        _linear(f"{b}.mlp.linear_fc2.weight", (*p, "mlp", "fc2", "kernel"), (iv,), (d,), **blk),
        _vector(f"{b}.mlp.linear_fc2.bias", (*p, "mlp", "fc2", "bias"), (d,), **blk),
    ]
    specs += _merger_specs(f"{hf_prefix}.merger", (tree_prefix, "merger"), m4, d, o)
    k = len(v.deepstack_visual_indexes)
    if k:
        specs += _merger_specs(
            f"{hf_prefix}.deepstack_merger_list.{{i}}", (tree_prefix, "deepstack_mergers"), m4, m4, o, layers=k
        )
    return specs


def text_specs(config: ModelConfig) -> list[TensorSpec]:
    """The Qwen3 decoder `model.language_model.*` ⇄ `language_model/*`, plus `lm_head.weight` when untied."""
    t = config.text
    h, i, v = t.hidden_size, t.intermediate_size, t.vocab_size
    nh, nkv, hd = t.num_attention_heads, t.num_key_value_heads, t.head_dim
    b, p = "model.language_model.layers.{i}", ("language_model", "layers")
    lay = dict(layers=t.num_hidden_layers)
    specs = [
        TensorSpec(
            "model.language_model.embed_tokens.weight", ("language_model", "embed_tokens", "embedding"), (v, h), (v, h)
        ),
        _vector(f"{b}.input_layernorm.weight", (*p, "input_layernorm", "scale"), (h,), **lay),
        _vector(f"{b}.post_attention_layernorm.weight", (*p, "post_attention_layernorm", "scale"), (h,), **lay),
        _linear(f"{b}.self_attn.q_proj.weight", (*p, "self_attn", "q_proj", "kernel"), (h,), (nh, hd), **lay),
        _linear(f"{b}.self_attn.k_proj.weight", (*p, "self_attn", "k_proj", "kernel"), (h,), (nkv, hd), **lay),
        _linear(f"{b}.self_attn.v_proj.weight", (*p, "self_attn", "v_proj", "kernel"), (h,), (nkv, hd), **lay),
        _linear(f"{b}.self_attn.o_proj.weight", (*p, "self_attn", "o_proj", "kernel"), (nh, hd), (h,), **lay),
        _vector(f"{b}.self_attn.q_norm.weight", (*p, "self_attn", "q_norm", "scale"), (hd,), **lay),
        _vector(f"{b}.self_attn.k_norm.weight", (*p, "self_attn", "k_norm", "scale"), (hd,), **lay),
        _linear(f"{b}.mlp.gate_proj.weight", (*p, "mlp", "gate_proj", "kernel"), (h,), (i,), **lay),
        _linear(f"{b}.mlp.up_proj.weight", (*p, "mlp", "up_proj", "kernel"), (h,), (i,), **lay),
        _linear(f"{b}.mlp.down_proj.weight", (*p, "mlp", "down_proj", "kernel"), (i,), (h,), **lay),
        _vector("model.language_model.norm.weight", ("language_model", "norm", "scale"), (h,)),
    ]
    if not config.tie_word_embeddings:
        specs.append(_linear("lm_head.weight", ("lm_head", "kernel"), (h,), (v,)))
    return specs


def tensor_specs(config: ModelConfig) -> list[TensorSpec]:
    """Every tensor of a Qwen3-VL (or SpatialPoint, dual depth tower) checkpoint for `config`."""
    specs = vision_specs(config.vision) + text_specs(config)
    if config.depth.enabled and config.depth.tower == "dual":
        specs += vision_specs(config.vision, "model.depth_visual", "depth_visual")
    return specs


# Tolerated extra tensor: a tied model's `lm_head.weight` (HF >= 5 omits it, older writers store the copy).
def _tolerated(config: ModelConfig) -> set[str]:
    return {"lm_head.weight"} if config.tie_word_embeddings else set()


# --- reading ---------------------------------------------------------------------------------------------------------


def _weight_map(folder: Path) -> dict[str, Path]:
    """HF tensor name → the safetensors file holding it (from the index json, or every `*.safetensors` file)."""
    index = folder / INDEX_NAME
    if index.exists():
        try:
            wmap = json.loads(index.read_text())["weight_map"]
        except (json.JSONDecodeError, KeyError) as e:
            raise ValueError(f"{index}: not a safetensors index ({e})") from e
        files = {name: folder / f for name, f in wmap.items()}
        for f in sorted(set(files.values())):
            if not f.exists():
                raise FileNotFoundError(f"{index} names shard {f.name}, which is missing from {folder}")
        return files
    shards = sorted(folder.glob("*.safetensors"))
    if not shards:
        raise FileNotFoundError(f"{folder}: no *.safetensors files and no {INDEX_NAME}")
    files: dict[str, Path] = {}
    for shard in shards:
        with _open_shard(shard) as f:
            for name in f.keys():  # noqa: SIM118 (safe_open is not a mapping)
                if name in files:
                    raise ValueError(f"tensor {name!r} appears in both {files[name].name} and {shard.name}")
                files[name] = shard
    return files


def _open_shard(shard: Path) -> Any:
    """`safe_open(shard)`; a truncated or foreign file is a UserError naming it (not a raw SafetensorError)."""
    try:
        return safe_open(shard, framework="numpy")
    except Exception as e:  # safetensors raises its own SafetensorError (and OSError) for a damaged file
        raise UserError(f"{shard}: not a readable safetensors file ({e})") from e


def _listed(names: list[str], limit: int = 8) -> str:
    return ", ".join(names[:limit]) + (f" ... (+{len(names) - limit} more)" if len(names) > limit else "")


def _check_names(specs: list[TensorSpec], present: set[str], config: ModelConfig, folder: Path) -> None:
    expected = {n for s in specs for n in s.names()}
    missing = sorted(expected - present)
    unexpected = sorted(present - expected - _tolerated(config))
    problems = [
        f"{what} tensors ({len(names)}): {_listed(names)}"
        for what, names in (("missing", missing), ("unexpected", unexpected))
        if names
    ]
    if problems:
        raise ValueError(f"{folder}: checkpoint does not match the model config: " + "; ".join(problems))


class _Reader:
    """Open safetensors shards (memory-mapped headers), reading one tensor at a time with a shape check."""

    def __init__(self, files: Mapping[str, Path], stack: contextlib.ExitStack):
        self._files = files
        self._handles = {f: stack.enter_context(_open_shard(f)) for f in sorted(set(files.values()))}

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self._handles[self._files[name]].get_slice(name).get_shape())

    def check_shape(self, name: str, expected: tuple[int, ...]) -> None:
        got = self.shape(name)
        if got != expected:
            raise ValueError(
                f"tensor {name!r} in {self._files[name].name} has shape {list(got)}, expected {list(expected)}"
            )

    def read(self, name: str) -> np.ndarray:
        try:
            return self._handles[self._files[name]].get_tensor(name)
        except Exception as e:  # a header that promises more bytes than the file holds
            raise UserError(f"{self._files[name]}: tensor {name!r} cannot be read ({e})") from e


def _index_key(index: tuple[slice, ...], shape: tuple[int, ...]) -> tuple[tuple[int, int, int], ...]:
    return tuple(s.indices(n) for s, n in zip(index, shape, strict=True))


def _build_leaf(
    spec: TensorSpec, reader: _Reader, dtype: np.dtype, sharding: jax.sharding.Sharding | None
) -> jax.Array:
    """One leaf, each distinct device shard assembled layer by layer from its HF tensors.

    Peak host memory is one leaf (its distinct shards); a stacked leaf's tensors are re-read (memory-mapped) once per
    distinct shard along the non-layer axes, the price of never materialising more than that.
    """

    def host_slice(index: tuple[slice, ...]) -> np.ndarray:
        if spec.layers is None:
            return np.asarray(spec.to_param(reader.read(spec.hf_name))[index], dtype=dtype)
        layers = range(*index[0].indices(spec.layers))
        return np.stack(
            [np.asarray(spec.to_param(reader.read(spec.hf_name.format(i=i)))[index[1:]], dtype=dtype) for i in layers]
        )

    shape = spec.leaf_shape
    if sharding is None:
        return jax.device_put(host_slice(tuple(slice(None) for _ in shape)))
    per_device = sharding.addressable_devices_indices_map(shape)
    cache: dict[Any, np.ndarray] = {}  # replicated devices share one host read
    arrays = []
    for device, index in per_device.items():
        key = _index_key(index, shape)
        if key not in cache:
            cache[key] = host_slice(index)
        arrays.append(jax.device_put(cache[key], device))
    return jax.make_array_from_single_device_arrays(shape, sharding, arrays)


def _get_path(tree: Mapping[str, Any], path: tuple[str, ...], what: str) -> Any:
    node: Any = tree
    for key in path:
        if not isinstance(node, Mapping) or key not in node:
            raise ValueError(f"{what}: no entry {'/'.join(path)}")
        node = node[key]
    return node


def _set_path(tree: dict[str, Any], path: tuple[str, ...], value: Any) -> None:
    for key in path[:-1]:
        tree = tree.setdefault(key, {})
    tree[path[-1]] = value


def load_hf_folder(
    path: str | os.PathLike,
    shardings: Any = None,
    dtype: Any = np.float32,
    config: ModelConfig | None = None,
) -> tuple[ModelConfig, dict[str, Any]]:
    """An HF Qwen3-VL folder (config.json + one or many safetensors shards) → (config, params).

    Args:
      path: the folder.
      shardings: a tree of `jax.sharding.Sharding` shaped like the params (e.g. `sharding.param_shardings`); every
        leaf is placed straight into its target sharding. None puts everything on the default device.
      dtype: parameter dtype.
      config: load into this config instead of the folder's `config.json` (e.g. a SpatialPoint config over a plain
        Qwen3-VL folder). A dual depth tower missing from the folder is initialised as a copy of the RGB tower.
    """
    folder = Path(path)
    folder_config = ModelConfig.from_json(folder)
    config = folder_config if config is None else config
    files = _weight_map(folder)
    specs = tensor_specs(config)
    if any(s.path[0] == "depth_visual" for s in specs) and not any(n.startswith("model.depth_visual.") for n in files):
        specs = [s for s in specs if s.path[0] != "depth_visual"]
        specs += [dataclasses.replace(s, path=("depth_visual", *s.path[1:])) for s in vision_specs(config.vision)]
    _check_names(specs, set(files), config, folder)
    dtype = np.dtype(dtype)
    params: dict[str, Any] = {}
    with contextlib.ExitStack() as stack:
        reader = _Reader(files, stack)
        for spec in specs:  # all shapes first: a bad tensor fails before anything is read
            for name in spec.names():
                reader.check_shape(name, spec.hf_shape)
        for spec in specs:
            sharding = None if shardings is None else _get_path(shardings, spec.path, "shardings")
            _set_path(params, spec.path, _build_leaf(spec, reader, dtype, sharding))
    return config, params


# --- writing ---------------------------------------------------------------------------------------------------------


def generation_config_dict(config: ModelConfig) -> dict[str, Any]:
    """`generation_config.json`: greedy by default; stop at `<|im_end|>` (the config's eos) or `<|endoftext|>`."""
    t = config.text
    eos = [t.eos_token_id] + ([t.bos_token_id] if t.bos_token_id != t.eos_token_id else [])
    return {"bos_token_id": t.bos_token_id, "eos_token_id": eos, "pad_token_id": t.bos_token_id, "do_sample": False}


def _hf_tensors(specs: list[TensorSpec], params: Mapping[str, Any], dtype: Any) -> Iterator[tuple[str, np.ndarray]]:
    for spec in specs:
        leaf = _get_path(params, spec.path, "params")
        if tuple(leaf.shape) != spec.leaf_shape:
            raise ValueError(
                f"params/{'/'.join(spec.path)} has shape {list(leaf.shape)}, expected {list(spec.leaf_shape)}"
            )
        host = np.asarray(jax.device_get(leaf))
        host = host.astype(dtype if dtype is not None else host.dtype)
        if spec.layers is None:
            yield spec.hf_name, np.ascontiguousarray(spec.to_hf(host))
        else:
            for i, name in enumerate(spec.names()):
                yield name, np.ascontiguousarray(spec.to_hf(host[i]))


def save_hf_folder(
    config: ModelConfig,
    params: Mapping[str, Any],
    path: str | os.PathLike,
    max_shard_bytes: int = 5 * 2**30,
    dtype: Any = None,
    generation_config: Mapping[str, Any] | None = None,
    write_extra: Callable[[Path], None] | None = None,
) -> Path:
    """params → an HF folder (`config.json`, `generation_config.json`, safetensors shards + index), atomically.

    `dtype` casts on the way out (None keeps the params' dtype). `generation_config` replaces the default
    `generation_config_dict(config)`. `write_extra(folder)` adds files (tokenizer, processor configs, e.g.
    `sp_jax.tokenizer.save_tokenizer_files`) inside the same atomic write; it may not create the files written here.
    """
    specs = tensor_specs(config)
    with atomic_folder(path) as tmp:
        if write_extra is not None:
            write_extra(tmp)
            clash = sorted(p.name for p in tmp.iterdir() if p.name in _RESERVED or p.name.endswith(".safetensors"))
            if clash:
                raise ValueError(f"write_extra created {clash}, which save_hf_folder writes itself")
        shards: list[dict[str, np.ndarray]] = [{}]
        size, total = 0, 0
        written: list[Path] = []

        def flush() -> None:
            part = tmp / f"part-{len(written):05d}.safetensors"
            save_file(shards[0], part, metadata={"format": "pt"})
            written.append(part)
            shards[0] = {}

        for name, tensor in _hf_tensors(specs, params, dtype):
            if shards[0] and size + tensor.nbytes > max_shard_bytes:
                flush()
                size = 0
            shards[0][name] = tensor
            size += tensor.nbytes
            total += tensor.nbytes
        flush()
        weight_map: dict[str, str] = {}
        if len(written) == 1:
            os.replace(written[0], tmp / SINGLE_NAME)
        else:
            for k, part in enumerate(written):
                final = f"model-{k + 1:05d}-of-{len(written):05d}.safetensors"
                with safe_open(part, framework="numpy") as f:
                    weight_map.update({n: final for n in f.keys()})  # noqa: SIM118
                os.replace(part, tmp / final)
            index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
            (tmp / INDEX_NAME).write_text(json.dumps(index, indent=2) + "\n")
        (tmp / "config.json").write_text(json.dumps(config.to_hf_dict(), indent=2) + "\n")
        gen = generation_config_dict(config) if generation_config is None else dict(generation_config)
        (tmp / "generation_config.json").write_text(json.dumps(gen, indent=2) + "\n")
    return Path(path)


# --- the sp-jax folder (config.json + orbax params) -------------------------------------------------------------------


def is_hf_folder(path: str | os.PathLike) -> bool:
    """`path` holds an HF model: config.json and its safetensors (one file or an index)."""
    folder = Path(path)
    return (folder / "config.json").is_file() and any((folder / n).is_file() for n in (SINGLE_NAME, INDEX_NAME))


def is_sp_jax_folder(path: str | os.PathLike) -> bool:
    return (Path(path) / "params").is_dir() and (Path(path) / "config.json").exists()


def save_sp_jax_folder(
    config: ModelConfig,
    params: Mapping[str, Any],
    path: str | os.PathLike,
    write_extra: Callable[[Path], None] | None = None,
) -> Path:
    """params → `path/config.json` + an orbax checkpoint `path/params`, atomically (`write_extra` as in
    `save_hf_folder`). The calling process writes it alone (in a multi-process job: host arrays, e.g. from
    `multihost_utils.process_allgather`)."""
    import orbax.checkpoint as ocp

    alone = ocp.options.MultiprocessingOptions(primary_host=jax.process_index(), active_processes={jax.process_index()})

    with atomic_folder(path) as tmp:
        if write_extra is not None:
            write_extra(tmp)
            if (tmp / "config.json").exists() or (tmp / "params").exists():
                raise ValueError("write_extra created config.json or params/, which save_sp_jax_folder writes itself")
        (tmp / "config.json").write_text(json.dumps(config.to_hf_dict(), indent=2) + "\n")
        with ocp.StandardCheckpointer(multiprocessing_options=alone) as ckptr:
            ckptr.save((tmp / "params").absolute(), dict(params))
    return Path(path)


def load_sp_jax_folder(path: str | os.PathLike, shardings: Any = None) -> tuple[ModelConfig, dict[str, Any]]:
    """An sp-jax folder → (config, params); `shardings` restores onto a (possibly different) mesh."""
    import orbax.checkpoint as ocp

    folder = Path(path)
    config = ModelConfig.from_json(folder)
    expected = {spec.path: spec.leaf_shape for spec in tensor_specs(config)}
    params_dir = (folder / "params").absolute()
    with ocp.StandardCheckpointer() as ckptr:
        try:
            meta = ckptr.metadata(params_dir)
        except Exception as e:  # orbax/tensorstore raise many types for a damaged checkpoint
            raise UserError(f"{params_dir}: unreadable orbax checkpoint ({type(e).__name__}: {_first_line(e)})") from e
        if meta is None or meta.item_metadata is None:
            raise UserError(f"{params_dir}: unreadable orbax checkpoint (no parameter metadata: truncated or damaged)")
        tree = meta.item_metadata.tree  # nested dict of ArrayMetadata (shape, dtype)
        flat = {tuple(k.key for k in kp): v for kp, v in jax.tree_util.tree_flatten_with_path(tree)[0]}
        problems = [f"missing params/{'/'.join(p)}" for p in expected if p not in flat]
        problems += [f"unexpected params/{'/'.join(p)}" for p in flat if p not in expected]
        problems += [
            f"params/{'/'.join(p)} has shape {list(flat[p].shape)}, expected {list(s)}"
            for p, s in expected.items()
            if p in flat and tuple(flat[p].shape) != s
        ]
        if problems:
            raise ValueError(f"{folder}: parameters do not match config.json: " + "; ".join(problems[:8]))
        default = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        target: dict[str, Any] = {}
        for p, shape in expected.items():
            sharding = default if shardings is None else _get_path(shardings, p, "shardings")
            _set_path(target, p, jax.ShapeDtypeStruct(shape, flat[p].dtype, sharding=sharding))
        try:
            params = ckptr.restore(params_dir, target)
        except Exception as e:
            raise UserError(f"{params_dir}: unreadable orbax checkpoint ({type(e).__name__}: {_first_line(e)})") from e
    return config, params


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [""])[0][:300]
