"""Tokenizer: Qwen3-VL-4B added tokens and chat template, depth tokens at 151669–151671, export round trip."""

import json

import pytest
from paths import REFERENCE_4B

from sp_jax import tokenizer as tk

REFERENCE = REFERENCE_4B


@pytest.fixture(scope="module")
def tok():
    return tk.load_tokenizer()


def test_depth_tokens_are_special_with_fixed_ids(tok):
    assert len(tok) == 151672
    for text, i in tk.DEPTH_TOKENS.items():
        assert tok.convert_tokens_to_ids(text) == i
        assert tok(f"a{text}b").input_ids == [64, i, 65]  # atomic, never split into BPE pieces
        assert text in tok.all_special_tokens
    assert "<|im_start|>" in tok.all_special_tokens  # adding them kept the Qwen specials
    assert tok.decode([64, 151671, 65], skip_special_tokens=True) == "ab"


def test_added_tokens_match_the_4b_tokenizer_config(tok):
    ref = json.loads((REFERENCE / "tokenizer_config.json").read_text()) if REFERENCE.is_dir() else None
    if ref is None:
        pytest.skip(f"{REFERENCE} absent")
    ours = tok.added_tokens_decoder
    for i, entry in ref["added_tokens_decoder"].items():
        assert ours[int(i)].content == entry["content"] and ours[int(i)].special == entry["special"], i
    assert max(int(i) for i in ref["added_tokens_decoder"]) == 151668
    assert tok.model_max_length == ref["model_max_length"]
    assert tok.chat_template == ref["chat_template"] == tk.chat_template()
    assert (tok.eos_token, tok.pad_token) == (ref["eos_token"], ref["pad_token"])


def test_chat_template_renders_the_qwen3vl_user_turn(tok):
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Describe this image."}]}]
    text = tok.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    assert text == (
        "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>Describe this image.<|im_end|>\n"
        "<|im_start|>assistant\n"
    )
    ids = tok(text).input_ids
    assert ids[:3] == [151644, 872, 198] and ids[-3:] == [151644, 77091, 198]  # Qwen's ids: user, assistant, \n


def test_save_and_reload(tok, tmp_path):
    tk.save_tokenizer_files(tmp_path, tok, preprocessor_config={"patch_size": 16, "size": {"shortest_edge": 1}})
    for name in ("chat_template.json", "video_preprocessor_config.json", "tokenizer_config.json"):
        assert (tmp_path / name).is_file(), name
    assert json.loads((tmp_path / "preprocessor_config.json").read_text())["size"] == {"shortest_edge": 1}
    again = tk.load_tokenizer(tmp_path)
    assert len(again) == len(tok) and again.chat_template == tok.chat_template
    sample = "<|im_start|>user\n<dpt_start><dpt_pad><dpt_end>Point at the cup.<|im_end|>"
    assert again(sample).input_ids == tok(sample).input_ids


def test_the_default_loads_once_per_process_and_a_folder_at_every_call(tok, tmp_path):
    assert tk.load_tokenizer() is tok  # the module fixture's: one shared default
    tk.save_tokenizer_files(tmp_path, tok)
    first = tk.load_tokenizer(tmp_path)
    config = tmp_path / "tokenizer_config.json"
    config.write_text(json.dumps(json.loads(config.read_text()) | {"model_max_length": 77}))
    again = tk.load_tokenizer(tmp_path)
    assert again is not first and (first.model_max_length, again.model_max_length) == (tk.MODEL_MAX_LENGTH, 77)


def test_packaged_assets_are_the_4b_files():
    if not REFERENCE.is_dir():
        pytest.skip(f"{REFERENCE} absent")
    for name in tk.ASSET_FILES:
        assert json.loads(tk.asset_path(name).read_text()) == json.loads((REFERENCE / name).read_text()), name


def test_missing_folder_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope"):
        tk.load_tokenizer(tmp_path / "nope")
