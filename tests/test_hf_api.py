"""`hf.from_pretrained(...)`: logits and greedy generation against HF transformers on a tiny random Qwen3-VL."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import transformers
from hf_reference import tiny_config, tiny_hf_model
from jax.sharding import PartitionSpec

from sp_jax import hf, sharding
from sp_jax.input_pipeline.positions import token_types

# Compared with HF / PyTorch / float64 references at float32 tolerances (tests/conftest.py).
pytestmark = pytest.mark.highest_precision

GRIDS = np.array([[1, 4, 4], [1, 4, 6]])  # 16 + 24 patches → 4 + 6 merged tokens


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    config = tiny_config(tie_word_embeddings=False)
    model = tiny_hf_model(config, seed=3)
    folder = tmp_path_factory.mktemp("tiny_untied")
    model.save_pretrained(folder)
    return config, model, folder, hf.from_pretrained(folder)


def _prompt(config, rng, images: list[int], n_text: int) -> list[int]:
    """<|vision_start|> pads <|vision_end|> per image (merged-token counts in `images`), then random text."""
    ids = []
    for n in images:
        ids += [config.vision_start_token_id] + [config.image_token_id] * n + [config.vision_end_token_id]
    return ids + rng.integers(0, 400, n_text).tolist()


def _inputs(config, rows: list[list[int]], grids: np.ndarray | None, seed: int = 0) -> dict[str, np.ndarray]:
    """A left-padded batch shaped like `Qwen3VLProcessor(..., return_tensors="np")` output."""
    t = max(len(r) for r in rows)
    ids = np.full((len(rows), t), config.text.bos_token_id, np.int64)
    mask = np.zeros((len(rows), t), np.int64)
    for i, r in enumerate(rows):
        ids[i, t - len(r) :], mask[i, t - len(r) :] = r, 1
    out = {"input_ids": ids, "attention_mask": mask, "mm_token_type_ids": token_types(ids, config).astype(np.int64)}
    if grids is not None:
        n = int(grids.prod(-1).sum())
        out["pixel_values"] = (
            np.random.default_rng(seed).uniform(-1, 1, (n, config.vision.patch_dim)).astype(np.float32)
        )
        out["image_grid_thw"] = grids
    return out


def _torch(inputs):
    return {k: torch.from_numpy(v) for k, v in inputs.items()}


@pytest.fixture(scope="module")
def batch2(setup):
    config = setup[0]
    rng = np.random.default_rng(0)
    rows = [_prompt(config, rng, [4, 6], 5), _prompt(config, rng, [], 9)]  # both images in row 0, row 1 left padded
    return _inputs(config, rows, GRIDS)


def test_logits_match_hf(setup, batch2):
    config, model, _, ours = setup
    with torch.no_grad():
        want = model(**_torch(batch2)).logits.numpy()
    got = ours.logits(**batch2)
    assert got.dtype == np.float32 and got.shape == want.shape
    real = batch2["attention_mask"].astype(bool)  # padding rows are not meaningful in either implementation
    np.testing.assert_allclose(got[real], want[real], atol=1e-4, rtol=0)
    assert np.abs(want[real]).max() > 1.0  # a non-trivial scale


def test_sharded_logits_equal_unsharded(setup, batch2):
    _, _, folder, ours = setup
    mesh = sharding.make_mesh(data=1, fsdp=4, tensor=2)
    sharded = hf.from_pretrained(folder, mesh=mesh)
    q = sharded.params["language_model"]["layers"]["self_attn"]["q_proj"]["kernel"]  # [L, H, nh, hd]
    assert q.sharding.spec == PartitionSpec(None, "fsdp", "tensor", None)
    real = batch2["attention_mask"].astype(bool)
    np.testing.assert_allclose(sharded.logits(**batch2)[real], ours.logits(**batch2)[real], atol=1e-5, rtol=0)


@pytest.mark.parametrize("batch_size", [1, 2])
def test_greedy_generate_matches_hf(setup, batch_size):
    config, model, _, ours = setup
    rng = np.random.default_rng(10 + batch_size)
    rows = [_prompt(config, rng, [4], 6)]
    grids = GRIDS[:1]
    if batch_size == 2:
        rows.append(_prompt(config, rng, [6], 2)[:-1])  # shorter: left padded
        grids = GRIDS
    inputs = _inputs(config, rows, grids, seed=batch_size)
    kw = dict(max_new_tokens=16, do_sample=False, eos_token_id=config.text.eos_token_id, pad_token_id=0)
    with torch.no_grad():
        want = model.generate(**_torch(inputs), **kw).numpy()
    got = ours.generate(**{k: v for k, v in inputs.items()}, **kw)
    np.testing.assert_array_equal(got, want)
    assert got.shape[1] == inputs["input_ids"].shape[1] + 16 or (got[:, -1] == 0).all()


def test_bad_inputs_are_refused(setup, batch2):
    _, _, _, ours = setup
    bad = dict(batch2, image_grid_thw=np.array([[1, 4, 4], [1, 4, 4]]))
    with pytest.raises(ValueError, match="pixel_values"):
        ours.logits(**bad)
    ids = batch2["input_ids"].copy()
    ids[0, np.flatnonzero(ids[0] == setup[0].image_token_id)[0]] = 7  # one image pad too few
    bad = dict(batch2, input_ids=ids, mm_token_type_ids=None)
    with pytest.raises(ValueError, match=r"9 <\|image_pad\|> tokens .* gives 10 merged image tokens"):
        ours.logits(**bad)
    with pytest.raises(ValueError, match="together"):
        ours.logits(input_ids=batch2["input_ids"], pixel_values=batch2["pixel_values"])
    right_padded = dict(batch2, attention_mask=batch2["attention_mask"][:, ::-1].copy())
    with pytest.raises(ValueError, match="left padding"):
        ours.generate(**right_padded, max_new_tokens=2)


def test_save_pretrained_loads_in_transformers(setup, batch2, tmp_path):
    """An RGB-only export is a stock Qwen3-VL folder: same weights, and stock transformers' logits equal ours."""
    _, model, _, ours = setup
    out = ours.save_pretrained(tmp_path / "export")
    reloaded = transformers.Qwen3VLForConditionalGeneration.from_pretrained(out, dtype=torch.float32).eval()
    want = model.state_dict()
    for name, tensor in reloaded.state_dict().items():
        torch.testing.assert_close(tensor, want[name], rtol=0, atol=0, msg=name)
    with torch.no_grad():
        stock = reloaded(**_torch(batch2)).logits.numpy()
    real = batch2["attention_mask"].astype(bool)
    np.testing.assert_allclose(ours.logits(**batch2)[real], stock[real], rtol=0, atol=1e-4)
    assert hf.from_pretrained(out).generation_config == ours.generation_config


def test_shapes_are_bucketed_and_sampling_is_seeded(setup, batch2):
    config, _, _, ours = setup
    ours.logits(**batch2)
    compiled = ours.sampler._logits._cache_size()
    shorter = {
        k: v[:, 1:] if k in ("input_ids", "attention_mask", "mm_token_type_ids") else v for k, v in batch2.items()
    }
    ours.logits(**shorter)  # T 19 -> 18: same bucket, no new program
    assert ours.sampler._logits._cache_size() == compiled
    prompt = {k: v[1:] for k, v in batch2.items() if k in ("input_ids", "attention_mask")}  # the text-only row
    kw = dict(max_new_tokens=4, do_sample=True, temperature=1.5, top_k=50, top_p=0.9)
    a, b = ours.generate(**prompt, seed=7, **kw), ours.generate(**prompt, seed=7, **kw)
    np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(ours.generate(**prompt, seed=s, **kw), a) for s in (8, 9, 10))
