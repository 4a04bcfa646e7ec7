"""HF safetensors folders ⇄ the canonical parameter tree: sharded files, tied/untied heads, errors, round trips."""

from __future__ import annotations

import json
import shutil

import jax
import numpy as np
import pytest
import torch
import transformers
from hf_reference import hf_vision_to_params, tiny_config, tiny_hf_model
from jax.sharding import NamedSharding, PartitionSpec
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from sp_jax import cli, sharding
from sp_jax.hf import checkpoint


@pytest.fixture(scope="module")
def untied(tmp_path_factory):
    config = tiny_config(tie_word_embeddings=False)
    model = tiny_hf_model(config, seed=1)
    folder = tmp_path_factory.mktemp("untied")
    model.save_pretrained(folder, max_shard_size="200KB")  # several shards + index
    return config, model, folder


@pytest.fixture(scope="module")
def tied(tmp_path_factory):
    config = tiny_config()
    model = tiny_hf_model(config, seed=2)
    folder = tmp_path_factory.mktemp("tied")
    model.save_pretrained(folder)
    return config, model, folder


def _state_dict(model) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy() for k, v in model.state_dict().items()}


def _flat(tree) -> dict[str, np.ndarray]:
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _copy_folder(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_sharded_folder_loads_with_the_documented_layout(untied):
    config, model, folder = untied
    assert len(list(folder.glob("*.safetensors"))) > 2 and (folder / checkpoint.INDEX_NAME).exists()
    loaded_config, params = checkpoint.load_hf_folder(folder)
    assert loaded_config.replace(depth=config.depth) == config  # depth ids are only written for SpatialPoint
    sd = _state_dict(model)
    # Vision tower: against the independent test-side mapping of the vision engineer.
    want = _flat(hf_vision_to_params(model, config))
    got = _flat(params["visual"])
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    # Decoder: spot checks of every kind of transform, written out by hand.
    t = config.text
    lm = params["language_model"]
    np.testing.assert_array_equal(lm["embed_tokens"]["embedding"], sd["model.language_model.embed_tokens.weight"])
    q = sd["model.language_model.layers.2.self_attn.q_proj.weight"]  # [nh*hd, H]
    np.testing.assert_array_equal(
        lm["layers"]["self_attn"]["q_proj"]["kernel"][2], q.T.reshape(t.hidden_size, t.num_attention_heads, t.head_dim)
    )
    o = sd["model.language_model.layers.1.self_attn.o_proj.weight"]  # [H, nh*hd]
    np.testing.assert_array_equal(
        lm["layers"]["self_attn"]["o_proj"]["kernel"][1], o.T.reshape(t.num_attention_heads, t.head_dim, t.hidden_size)
    )
    np.testing.assert_array_equal(
        lm["layers"]["self_attn"]["k_norm"]["scale"][0], sd["model.language_model.layers.0.self_attn.k_norm.weight"]
    )
    np.testing.assert_array_equal(
        lm["layers"]["mlp"]["down_proj"]["kernel"][1], sd["model.language_model.layers.1.mlp.down_proj.weight"].T
    )
    np.testing.assert_array_equal(params["lm_head"]["kernel"], sd["lm_head.weight"].T)
    n_params = sum(v.size for v in jax.tree.leaves(params))
    assert n_params == sum(p.numel() for p in model.parameters())


def test_round_trip_is_tensor_equal_and_loads_in_transformers(untied, tmp_path):
    config, model, folder = untied
    _, params = checkpoint.load_hf_folder(folder)
    out = checkpoint.save_hf_folder(config, params, tmp_path / "export", max_shard_bytes=150_000)
    index = json.loads((out / checkpoint.INDEX_NAME).read_text())
    files = sorted(set(index["weight_map"].values()))
    assert len(files) > 2 and files[0] == f"model-00001-of-{len(files):05d}.safetensors"
    written = {}
    for f in files:
        written.update(load_file(out / f))
    sd = _state_dict(model)
    assert written.keys() == sd.keys()
    for k in sd:
        np.testing.assert_array_equal(written[k], sd[k], err_msg=k)
    assert index["metadata"]["total_size"] == sum(v.nbytes for v in written.values())
    gen = json.loads((out / "generation_config.json").read_text())
    assert gen["eos_token_id"][0] == config.text.eos_token_id
    reloaded = transformers.Qwen3VLForConditionalGeneration.from_pretrained(out, dtype=torch.float32)
    for k, v in reloaded.state_dict().items():
        np.testing.assert_array_equal(v.numpy(), sd[k], err_msg=k)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folders left behind


def test_tied_head_absent_or_present(tied, tmp_path):
    config, model, folder = tied
    assert config.tie_word_embeddings
    names = set()
    for f in folder.glob("*.safetensors"):
        with safe_open(f, "numpy") as h:
            names.update(h.keys())
    assert "lm_head.weight" not in names  # HF >= 5 omits the tied copy
    _, params = checkpoint.load_hf_folder(folder)
    assert "lm_head" not in params
    # An older writer stores the tied copy: tolerated.
    copy = _copy_folder(folder, tmp_path / "with_head")
    tensors = load_file(copy / "model.safetensors")
    tensors["lm_head.weight"] = tensors["model.language_model.embed_tokens.weight"].copy()
    save_file(tensors, copy / "model.safetensors", metadata={"format": "pt"})
    _, params2 = checkpoint.load_hf_folder(copy)
    assert jax.tree.structure(params2) == jax.tree.structure(params)
    out = checkpoint.save_hf_folder(config, params, tmp_path / "export")
    assert set(load_file(out / "model.safetensors")) == names
    assert not (out / checkpoint.INDEX_NAME).exists()


def _edit(folder, tmp_path, edit):
    copy = _copy_folder(folder, tmp_path / "edited")
    tensors = load_file(copy / "model.safetensors")
    edit(tensors)
    save_file(tensors, copy / "model.safetensors", metadata={"format": "pt"})
    return copy


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda t: t.pop("model.visual.blocks.1.attn.qkv.bias"),
            r"missing tensors \(1\): model\.visual\.blocks\.1\.attn\.qkv\.bias",
        ),
        (
            lambda t: t.__setitem__("model.visual.blocks.9.norm1.weight", np.ones(32, np.float32)),
            r"unexpected tensors \(1\): model\.visual\.blocks\.9\.norm1\.weight",
        ),
        (
            lambda t: t.__setitem__("model.language_model.layers.0.mlp.up_proj.weight", np.ones((128, 63), np.float32)),
            r"tensor 'model\.language_model\.layers\.0\.mlp\.up_proj\.weight' .* \[128, 63\], expected \[128, 64\]",
        ),
    ],
    ids=["missing", "unexpected", "mis-shaped"],
)
def test_bad_tensors_are_named(tied, tmp_path, edit, message):
    _, _, folder = tied
    with pytest.raises(ValueError, match=message):
        checkpoint.load_hf_folder(_edit(folder, tmp_path, edit))


def test_untied_requires_lm_head(untied, tmp_path):
    config, model, folder = untied
    copy = _copy_folder(folder, tmp_path / "nohead")
    index = json.loads((copy / checkpoint.INDEX_NAME).read_text())
    shard = index["weight_map"].pop("lm_head.weight")
    tensors = load_file(copy / shard)
    tensors.pop("lm_head.weight")
    save_file(tensors, copy / shard, metadata={"format": "pt"})
    (copy / checkpoint.INDEX_NAME).write_text(json.dumps(index))
    with pytest.raises(ValueError, match=r"missing tensors \(1\): lm_head\.weight"):
        checkpoint.load_hf_folder(copy)


def test_other_model_type_is_refused(tied, tmp_path):
    _, _, folder = tied
    copy = _copy_folder(folder, tmp_path / "llama")
    cfg = json.loads((copy / "config.json").read_text())
    cfg["model_type"] = "llama"
    (copy / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"config\.json: model_type 'llama' is not a Qwen3-VL config"):
        checkpoint.load_hf_folder(copy)


def test_missing_shard_is_named(untied, tmp_path):
    _, _, folder = untied
    copy = _copy_folder(folder, tmp_path / "noshard")
    victim = sorted(copy.glob("*.safetensors"))[1]
    victim.unlink()
    with pytest.raises(FileNotFoundError, match=victim.name):
        checkpoint.load_hf_folder(copy)


def test_loads_straight_into_target_shardings(untied):
    config, model, folder = untied
    mesh = sharding.make_mesh(data=1, fsdp=4, tensor=2)
    specs = checkpoint.tensor_specs(config)
    # Shard the first divisible dim of each leaf over fsdp and the last divisible one over tensor (stress the
    # per-device slicing; the real rules come from the model's logical axes).
    target: dict = {}
    for spec in specs:
        shape = spec.leaf_shape
        axes = [None] * len(shape)
        fs = next((i for i, n in enumerate(shape) if n % 4 == 0), None)
        if fs is not None:
            axes[fs] = "fsdp"
        tp = next((i for i in reversed(range(len(shape))) if i != fs and shape[i] % 2 == 0), None)
        if tp is not None:
            axes[tp] = "tensor"
        node = target
        for key in spec.path[:-1]:
            node = node.setdefault(key, {})
        node[spec.path[-1]] = NamedSharding(mesh, PartitionSpec(*axes))
    _, sharded = checkpoint.load_hf_folder(folder, shardings=target)
    _, plain = checkpoint.load_hf_folder(folder)
    for (path, a), b, s in zip(
        jax.tree_util.tree_flatten_with_path(sharded)[0], jax.tree.leaves(plain), jax.tree.leaves(target), strict=True
    ):
        assert a.sharding == s, jax.tree_util.keystr(path)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_failed_save_leaves_previous_folder(tied, tmp_path):
    config, _, folder = tied
    _, params = checkpoint.load_hf_folder(folder)
    notes = lambda text: lambda folder: (folder / "notes.txt").write_text(text)
    out = checkpoint.save_hf_folder(config, params, tmp_path / "export", write_extra=notes("v1"))
    assert (out / "notes.txt").read_text() == "v1"
    broken = jax.tree.map(lambda x: x, params)
    broken["language_model"]["norm"]["scale"] = np.ones(3, np.float32)
    with pytest.raises(ValueError, match=r"params/language_model/norm/scale has shape \[3\], expected \[64\]"):
        checkpoint.save_hf_folder(config, broken, out, write_extra=notes("v2"))
    assert (out / "notes.txt").read_text() == "v1" and (out / "model.safetensors").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["export"]
    clobber = lambda folder: (folder / "config.json").write_text("{}")
    with pytest.raises(ValueError, match=r"write_extra created \['config\.json'\]"):
        checkpoint.save_hf_folder(config, params, out, write_extra=clobber)


def test_sp_jax_folder_round_trip(tied, tmp_path):
    config, _, folder = tied
    _, params = checkpoint.load_hf_folder(folder)
    out = checkpoint.save_sp_jax_folder(config, params, tmp_path / "spjax")
    assert checkpoint.is_sp_jax_folder(out) and not checkpoint.is_sp_jax_folder(folder)
    config2, params2 = checkpoint.load_sp_jax_folder(out)
    assert config2.replace(depth=config.depth) == config
    for a, b in zip(jax.tree.leaves(params2), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    cfg = json.loads((out / "config.json").read_text())
    cfg["text_config"]["intermediate_size"] = 96
    (out / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"params/language_model/layers/mlp/down_proj/kernel has shape \[3, 128, 64\]"):
        checkpoint.load_sp_jax_folder(out)


def test_convert_cli_round_trip(untied, tmp_path, capsys):
    config, model, folder = untied
    src = _copy_folder(folder, tmp_path / "src")
    (src / "tokenizer_config.json").write_text('{"marker": 1}')
    assert cli.main(["convert", str(src), str(tmp_path / "spjax"), "--to", "sp-jax"]) == 0
    assert checkpoint.is_sp_jax_folder(tmp_path / "spjax")
    assert (tmp_path / "spjax" / "tokenizer_config.json").read_text() == '{"marker": 1}'
    rc = cli.main(["convert", str(tmp_path / "spjax"), str(tmp_path / "hf"), "--to", "hf", "--max-shard-size", "200KB"])
    assert rc == 0 and "wrote hf folder" in capsys.readouterr().out
    out = tmp_path / "hf"
    written = {}
    for f in out.glob("*.safetensors"):
        written.update(load_file(f))
    sd = _state_dict(model)
    assert written.keys() == sd.keys() and len(list(out.glob("*.safetensors"))) > 1
    for k in sd:
        np.testing.assert_array_equal(written[k], sd[k], err_msg=k)
    assert (out / "tokenizer_config.json").read_text() == '{"marker": 1}'
    assert json.loads((out / "generation_config.json").read_text()) == json.loads(
        (src / "generation_config.json").read_text()
    )
    assert cli.main(["convert", str(src), str(tmp_path / "bf16"), "--to", "hf", "--dtype", "bfloat16"]) == 0
    assert load_file(tmp_path / "bf16" / "model.safetensors")["lm_head.weight"].dtype == np.dtype("bfloat16")
    assert cli.main(["convert", str(tmp_path / "nowhere"), str(tmp_path / "x"), "--to", "hf"]) == 2
    assert "nowhere: not a folder" in capsys.readouterr().err


def test_spatialpoint_config_over_a_plain_folder_copies_the_rgb_tower(tied, tmp_path):
    config, _, folder = tied
    sp_config = config.replace(depth={"input": "spatialbot", "tower": "dual"})
    loaded_config, params = checkpoint.load_hf_folder(folder, config=sp_config)
    assert loaded_config == sp_config
    for a, b in zip(jax.tree.leaves(params["depth_visual"]), jax.tree.leaves(params["visual"]), strict=True):
        np.testing.assert_array_equal(a, b)
    # Exported, the depth tower gets its own tensors, and reloads from them.
    out = checkpoint.save_hf_folder(sp_config, params, tmp_path / "sp")
    names = set(load_file(out / "model.safetensors"))
    assert "model.depth_visual.blocks.0.attn.qkv.weight" in names
    assert json.loads((out / "config.json").read_text())["spatialpoint"]["tower"] == "dual"
    reloaded_config, reloaded = checkpoint.load_hf_folder(out)
    assert reloaded_config == sp_config
    assert jax.tree.structure(reloaded) == jax.tree.structure(params)


def test_bf16_folder_loads_exactly(tmp_path):
    """Qwen3-VL ships bfloat16 safetensors: every value widens to float32 exactly (equal to the same weights saved in
    float32), or stays bf16 bit for bit when asked."""
    config = tiny_config()
    model = tiny_hf_model(config, seed=3).to(torch.bfloat16)
    model.save_pretrained(tmp_path / "bf16")
    with safe_open(tmp_path / "bf16" / "model.safetensors", "pt") as f:
        assert {f.get_slice(k).get_dtype() for k in f.keys()} == {"BF16"}
    model.float().save_pretrained(tmp_path / "f32")  # the same (bf16-representable) values in float32
    _, want = checkpoint.load_hf_folder(tmp_path / "f32")
    sd = {k: v.numpy() for k, v in model.state_dict().items()}
    for dtype in (np.float32, jax.numpy.bfloat16):
        _, params = checkpoint.load_hf_folder(tmp_path / "bf16", dtype=dtype)
        assert {np.asarray(x).dtype for x in jax.tree.leaves(params)} == {np.dtype(dtype)}
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b)), params, want)
        emb = np.asarray(params["language_model"]["embed_tokens"]["embedding"], np.float32)
        np.testing.assert_array_equal(emb, sd["model.language_model.embed_tokens.weight"])
