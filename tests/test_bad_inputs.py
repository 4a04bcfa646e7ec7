"""Bad input as a careless or hostile user gives it (issue 14): no data loss, no write outside the output folder, and
every probe a named one-line error with exit status 2, run through the real `sp-jax` entry point in process.

`PROBES` is the table of every probe with the error it must give; the tests after it each pin one defect of the issue
(convert deleting foreign data, synth mixing builds, build writing outside --out, the README's train command, 8-bit
depth, deferred failures, export permissions).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import stat
from pathlib import Path

import flax.linen as nn
import jax
import numpy as np
import pytest
from helpers import run_cli
from hf_reference import tiny_config
from PIL import Image

from sp_jax import cli, depth, files
from sp_jax import tokenizer as tokenizer_lib
from sp_jax.configs import mini
from sp_jax.configs.common import model_config_from
from sp_jax.data_engine import frames
from sp_jax.errors import UserError
from sp_jax.eval import bench as bench_lib
from sp_jax.hf import checkpoint
from sp_jax.input_pipeline import tfds_builder
from sp_jax.input_pipeline.processor import Processor, ProcessorConfig
from sp_jax.models.model import init_params
from sp_jax.train import cli as train_cli
from sp_jax.train import trainer


def _corrupt(folder: Path, pattern: str, how: str) -> None:
    for f in sorted(p for p in folder.glob(pattern) if p.is_file()):
        data = bytearray(f.read_bytes())
        if how == "truncate":
            data = data[: max(len(data) // 3, 10)]
        elif how == "garbage":
            data = bytearray(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
        else:  # flip bits
            data[::7] = bytes(b ^ 0xFF for b in data[::7])
        f.write_bytes(bytes(data))


def _png(path: Path, array: np.ndarray) -> str:
    Image.fromarray(array).save(path)
    return path.name


def _frame(**changes) -> dict:
    frame = {
        "id": "f0",
        "image": "rgb.png",
        "depth": "depth16.png",
        "intrinsics": [40, 40, 20, 15],
        "detections": [{"caption": "box", "box": [12, 8, 28, 22], "mask": "mask.png"}],
    }
    return frame | changes


def _detection(**changes) -> dict:
    return {"caption": "box", "box": [12, 8, 28, 22], "mask": "mask.png"} | changes


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> dict[str, str]:
    """Every file the probes need, made once: tiny model folders (sound and damaged), a synthetic data set, a
    detections workspace, a bench."""
    root = tmp_path_factory.mktemp("bad_inputs")
    # A plain Qwen3-VL with one vision block and one decoder layer: only its files matter (zero weights, damaged).
    one_layer = dict(vision={"depth": 1, "deepstack_visual_indexes": (0,)}, text={"num_hidden_layers": 1})
    config = tiny_config(**one_layer, depth={"input": "none"})
    shapes = nn.unbox(jax.eval_shape(lambda: init_params(config, jax.random.key(0))))
    params = jax.tree.map(lambda leaf: np.zeros(leaf.shape, np.float32), shapes)
    hf = checkpoint.save_hf_folder(config, params, root / "hf")
    spj = checkpoint.save_sp_jax_folder(config, params, root / "W" / "model")
    (root / "W" / "metrics.jsonl").write_text("{}\n")
    for name, pattern, how in (("trunc", "*.safetensors", "truncate"), ("garbage", "*.safetensors", "garbage")):
        _corrupt(shutil.copytree(hf, root / name), pattern, how)
    for name, how in (("otrunc", "truncate"), ("ocorrupt", "flip")):
        _corrupt(shutil.copytree(spj, root / name), "params/**/*", how)
    checkpoint.save_hf_folder(config, params, root / "earlier_hf")
    (root / "foreign").mkdir()
    (root / "foreign" / "p.txt").write_text("keep")
    (root / "a_file").write_text("not a folder")

    d = root / "D"
    assert cli.main(["data", "synth", "--out", str(d), "--scenes", "3", "--size", "32,32"]) == 0
    (root / "pred_bad_utf8.jsonl").write_bytes(b'{"id": "x", "text": "\xff\xfe"}\n')
    (root / "outdir").mkdir()

    det = root / "det"
    det.mkdir()
    depth16 = np.full((30, 40), 900, np.uint16)
    depth16[8:22, 12:28] = 700
    mask = np.zeros((30, 40), np.uint8)
    mask[8:22, 12:28] = 255
    _png(det / "rgb.png", np.zeros((30, 40, 3), np.uint8))
    _png(det / "depth16.png", depth16)
    _png(det / "depth8.png", (depth16 // 10).astype(np.uint8))
    _png(det / "mask.png", mask)
    docs = {
        "mask_threshold_abc": {"frames": [_frame(detections=[_detection(mask_threshold="abc")])]},
        "box2": {"frames": [_frame(detections=[_detection(box=[12, 8])])]},
        "det_null": {"frames": [_frame(detections=None)]},
        "scale_x": {"depth_scale_mm": "x", "frames": [_frame()]},
        "frame_scale_x": {"frames": [_frame(depth_scale_mm="x")]},
        "im_end": {"frames": [_frame(detections=[_detection(caption="box<|im_end|>")])]},
        "think": {"frames": [_frame(detections=[_detection(caption="<think>box")])]},
        "depth8": {"frames": [_frame(depth="depth8.png")]},
        "escape": {"frames": [_frame(id="../../escaped_by_id")]},
        "good": {"frames": [_frame()]},
    }
    for name, doc in docs.items():
        (det / f"{name}.json").write_text(json.dumps(doc))
    return {
        "root": str(root),
        "hf": str(hf),
        "W": str(root / "W"),
        "D": str(d),
        "det": str(det),
        **{k: str(root / k) for k in ("trunc", "garbage", "otrunc", "ocorrupt", "earlier_hf", "foreign", "a_file")},
        "bench": str(d / "bench.jsonl"),
        "bad_utf8": str(root / "pred_bad_utf8.jsonl"),
        "outdir": str(root / "outdir"),
        "rgb": str(det / "rgb.png"),
        "depth16": str(det / "depth16.png"),
        "depth8": str(det / "depth8.png"),
    }


PREDICT = "predict --model {root}/no_model --image {rgb} --depth {depth16} --intrinsics 40,40,20,15 --instruction x"
TRAIN = "train --config configs/mini.py --workdir {root}/wd --config.data.path={D}"
BUILD = "data build --source detections --out {root}/out_{name} --input {det}/{name}.json"

# (probe, command line, the error it must name). `{name}` is the probe itself.
PROBES = [
    ("convert_foreign_out", "convert {hf} {foreign} --to hf", r"OUT .*foreign: folder is not empty and is not an"),
    ("convert_out_is_input", "convert {W}/model {W}/model --to hf", r"OUT .*: is the input"),
    ("convert_out_holds_input", "convert {W}/model {W} --to hf", r"OUT .*W: holds the input .*W/model"),
    ("convert_out_in_input", "convert {W}/model {W}/model/sub --to hf", r"OUT .*: lies inside the input"),
    ("convert_earlier_no_overwrite", "convert {hf} {earlier_hf} --to hf", r"holds an earlier hf model .*--overwrite"),
    ("convert_truncated_safetensors", "convert {trunc} {root}/o1 --to hf", r"safetensors: not a readable safetensors"),
    ("convert_garbage_safetensors", "convert {garbage} {root}/o2 --to hf", r"safetensors: not a readable safetensors"),
    ("convert_truncated_orbax", "convert {otrunc} {root}/o3 --to hf", r"otrunc/params: unreadable orbax checkpoint"),
    ("convert_corrupted_orbax", "convert {ocorrupt} {root}/o4 --to hf", r"ocorrupt/params: unreadable orbax"),
    ("convert_missing_input", "convert {root}/nowhere {root}/o5 --to hf", r"nowhere: not a folder"),
    ("predict_json_missing_folder", PREDICT + " --json {root}/no/p.json", r"--json: folder .*/no does not exist"),
    ("predict_viz_missing_folder", PREDICT + " --viz {root}/no/v.png", r"--viz: folder .*/no does not exist"),
    ("predict_8bit_depth", PREDICT + " --depth {depth8}", r"8-bit depth image .* expected a 16-bit PNG in millim"),
    ("score_missing_pred", "eval score --bench {bench} --pred {root}/nope.jsonl", r"nope.jsonl: cannot read"),
    ("score_missing_bench", "eval score --bench {root}/nope.jsonl --pred {bad_utf8}", r"nope.jsonl: cannot read"),
    ("score_non_utf8_pred", "eval score --bench {bench} --pred {bad_utf8}", r"pred_bad_utf8.jsonl: not UTF-8 text"),
    ("score_out_is_folder", "eval score --bench {bench} --pred {bench} --out {outdir}", r"--out .*outdir: is a folder"),
    ("train_negative_batch", TRAIN + " --config.train.batch_size=-8", r"config.train.batch_size = -8: expected a pos"),
    ("train_batch_vs_accum", TRAIN + " --config.train.grad_accum=3", r"batch_size = 8 is not divisible by .*grad_acc"),
    ("train_batch_vs_devices", TRAIN + " --config.train.batch_size=DEVICES_PLUS_1", r"divisible by the \d+ dev"),
    ("train_bool_batch", TRAIN + " --config.train.batch_size=True", r"--config.train.batch_size=True: invalid literal"),
    ("train_unknown_key", TRAIN + " --config.train.nope=1", r"unknown config key 'config.train.nope'; that section"),
    ("train_missing_data", TRAIN + " --config.data.path={root}/nodata", r"config.data.path = '.*nodata': does not ex"),
    ("train_not_a_dataset", TRAIN + " --config.data.path={det}", r"config.data.path = .*: holds no dataset_info"),
    ("train_empty_data_path", "train --config configs/mini.py --workdir {root}/wd", r"config.data.path is empty"),
    ("train_workdir_is_a_file", TRAIN.replace("{root}/wd", "{a_file}"), r"--workdir .*a_file: exists and is not a fo"),
    ("train_stage2_no_init_from", TRAIN + " --config.train.stage=2", r"stage 2 needs config.train.init_from = a st"),
    ("train_missing_config", "train --config configs/nope.py --workdir {root}/wd", r"--config configs/nope.py: no su"),
    ("build_mask_threshold_abc", BUILD, r"field 'mask_threshold': expected a number, got 'abc'"),
    ("build_box2", BUILD.replace("{name}.json", "box2.json"), r"field 'box': expected \[x0, y0, x1, y1\]"),
    ("build_detections_null", BUILD.replace("{name}.json", "det_null.json"), r"field 'detections': expected a list"),
    ("build_depth_scale_x", BUILD.replace("{name}.json", "scale_x.json"), r"field 'depth_scale_mm': expected a num"),
    ("build_frame_depth_scale_x", BUILD.replace("{name}.json", "frame_scale_x.json"), r"'depth_scale_mm': expect"),
    ("build_caption_im_end", BUILD.replace("{name}.json", "im_end.json"), r"control tokens.*\['<\|im_end\|>'\]"),
    ("build_caption_think", BUILD.replace("{name}.json", "think.json"), r"control tokens.*\['<think>'\]"),
    ("build_8bit_depth", BUILD.replace("{name}.json", "depth8.json"), r"depth8.png: an 8-bit depth image"),
    ("build_out_foreign", BUILD.replace("{root}/out_{name}", "{foreign}").replace("{name}", "good"), r"not empty"),
    ("synth_size_0", "data synth --out {root}/s0 --scenes 2 --size 0,0", r"--size 0,0: both sides must be at least"),
    ("synth_size_8", "data synth --out {root}/s8 --scenes 2 --size 8,8", r"--size 8,8: both sides must be at least"),
    ("synth_bench_ge_scenes", "data synth --out {root}/s1 --scenes 3 --bench-scenes 5", r"--bench-scenes 5: must be"),
    ("synth_earlier_no_overwrite", "data synth --out {D} --scenes 2 --size 32,32", r"holds an earlier sp-jax data out"),
]


@pytest.mark.parametrize("name, command, message", PROBES, ids=[p[0] for p in PROBES])
def test_probe_is_a_named_one_line_error(ws, capsys, name, command, message):
    command = command.replace("DEVICES_PLUS_1", str(jax.device_count() + 1))
    if "DEVICES" in name and jax.device_count() == 1:
        pytest.skip("every batch divides a single device")
    rc, err = run_cli(shlex.split(command.format(**ws, name=name.removeprefix("build_"))), capsys)
    assert rc == 2, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert re.search(message, last), last
    assert last.startswith(("sp-jax ", "usage:")), last


def test_debug_flag_and_env_show_the_traceback(ws, capsys, monkeypatch):
    argv = ["eval", "score", "--bench", ws["bench"], "--pred", ws["root"] + "/nope.jsonl"]
    with pytest.raises(bench_lib.BenchError, match="nope.jsonl: cannot read"):
        cli.main(["--debug", *argv])
    monkeypatch.setenv("SP_JAX_DEBUG", "1")
    with pytest.raises(bench_lib.BenchError):
        cli.main(argv)
    monkeypatch.setenv("SP_JAX_DEBUG", "0")
    assert run_cli(argv, capsys)[0] == 2


# --- 1. convert never deletes what it did not write -------------------------------------------------------------------


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_convert_keeps_foreign_data_and_replaces_only_its_own_output(ws, capsys, tmp_path):
    w = Path(ws["W"])
    before = sorted(p.name for p in w.iterdir())
    assert run_cli(["convert", str(w / "model"), str(w), "--to", "hf"], capsys)[0] == 2
    assert run_cli(["convert", str(w / "model"), str(w / ".."), "--to", "hf"], capsys)[0] == 2
    assert sorted(p.name for p in w.iterdir()) == before and checkpoint.is_sp_jax_folder(w / "model")
    assert _hidden(w) == [] and _hidden(w / "model") == [] and not any(".tmp-" in n for n in _hidden(w.parent))
    assert run_cli(["convert", ws["hf"], ws["foreign"], "--to", "hf"], capsys)[0] == 2
    assert (Path(ws["foreign"]) / "p.txt").read_text() == "keep"

    out = tmp_path / "out"
    out.mkdir()  # an empty folder may be written
    assert run_cli(["convert", ws["hf"], str(out), "--to", "hf"], capsys)[0] == 0
    assert run_cli(["convert", ws["hf"], str(out), "--to", "sp-jax", "--overwrite"], capsys)[0] == 2  # another kind
    (out / "notes.txt").write_text("an earlier output keeps its side files until replaced")
    assert run_cli(["convert", ws["hf"], str(out), "--to", "hf"], capsys)[0] == 2
    assert run_cli(["convert", ws["hf"], str(out), "--to", "hf", "--overwrite"], capsys)[0] == 0
    assert checkpoint.is_hf_folder(out) and not (out / "notes.txt").exists() and _hidden(tmp_path) == []


# --- 2. data synth never mixes two builds -----------------------------------------------------------------------------


def _ids(d: Path, split: str) -> set[str]:
    source = tfds_builder.RecordSource(d, split)
    return {source[i]["id"].split("/")[0].split("-")[0] for i in range(len(source))}


def test_synth_into_an_earlier_output_is_refused_or_rebuilt_whole(tmp_path, capsys):
    d = tmp_path / "D"
    assert run_cli(["data", "synth", "--out", str(d), "--scenes", "4", "--size", "32,32"], capsys)[0] == 0
    scenes_before = {q.image for q in bench_lib.load_bench(d / "bench.jsonl")}
    synth = ["data", "synth", "--out", str(d), "--scenes", "2", "--size", "32,32"]
    rc, err = run_cli(synth, capsys)
    assert rc == 2 and "--overwrite" in err
    assert {q.image for q in bench_lib.load_bench(d / "bench.jsonl")} == scenes_before  # untouched
    assert run_cli([*synth, "--overwrite"], capsys)[0] == 0
    bench_scenes = {Path(q.image).stem for q in bench_lib.load_bench(d / "bench.jsonl")}
    train = tfds_builder.RecordSource(d, "train")
    train_scenes = {train[i]["id"].split(":")[0].split("/")[0] for i in range(len(train))}
    assert bench_scenes == {"scene1"} and all(t.startswith("scene0") for t in train_scenes), train_scenes
    assert len(train) > 0 and _hidden(tmp_path) == []


# --- 3. data build writes only under --out ----------------------------------------------------------------------------


def test_build_ids_never_escape_the_output_folder(ws, tmp_path, capsys):
    det = tmp_path / "a" / "b" / "det"
    shutil.copytree(ws["det"], det)
    before = {p for p in tmp_path.rglob("*")}
    out = det.parent / "out"
    argv = ["data", "build", "--source", "detections", "--input", str(det / "escape.json"), "--out", str(out)]
    assert run_cli(argv, capsys)[0] == 0
    new = {p for p in tmp_path.rglob("*")} - before
    assert new and all(out in p.parents or p == out for p in new), sorted(map(str, new))
    stems = {p.stem for p in (out / "images").iterdir()}
    assert len(stems) == 1 and "/" not in stems.pop()
    queries = bench_lib.load_bench(out / "bench.jsonl")
    assert queries and all(out in q.image.parents for q in queries)
    assert all(np.asarray(Image.open(q.depth)).dtype == np.uint16 for q in queries)  # depth stays the depth map


# --- 4. the README's train command trains mini on `sp-jax data synth` output ------------------------------------------


def test_readme_train_command_reads_the_synth_folder_and_mini_fits_it(ws, tmp_path, capsys, monkeypatch):
    """`sp-jax train --config configs/mini.py --workdir W --config.data.path=D` as typed, with D what `sp-jax data
    synth --out D` wrote: every record of D goes through mini's real pipeline and the trainer's batch checks (the
    model step itself is replaced: compiling it costs minutes on this CPU)."""
    seen = {}

    def pipeline_only(config, workdir, hooks=()):
        model_cfg = model_config_from(config)
        data = trainer.pipeline_data(config, model_cfg, config.train.batch_size)
        steps = -(-data.num_records // config.train.batch_size) + 1  # one epoch and a bit: every record once
        for _ in range(steps):
            trainer.check_lengths(next(data.iterator), config)
        seen.update(path=config.data.path, records=data.num_records, workdir=workdir)
        raise SystemExit(0)

    monkeypatch.setattr(train_cli, "train", pipeline_only)
    d = Path(ws["D"])
    for given in (d, d / "tfds" / "spatialpoint" / "1.0.0"):
        argv = ["train", "--config", "configs/mini.py", "--workdir", str(tmp_path / "W"), f"--config.data.path={given}"]
        assert run_cli(argv, capsys)[0] == 0
        assert Path(seen["path"]) == d / "tfds" / "spatialpoint" / "1.0.0" and seen["records"] > 0
    with pytest.raises(UserError, match=r"expected D \(what `sp-jax data synth\|build --out D` wrote\)"):
        tfds_builder.dataset_folder(d / "images", "config.data.path")


# --- 5. depth that is not millimetres ---------------------------------------------------------------------------------


def test_8bit_depth_is_refused_by_every_reader_and_empty_depth_warns(ws, tmp_path):
    with pytest.raises(frames.InputError, match="8-bit depth image .*16-bit PNG in millimetres"):
        frames.read_depth(Path(ws["depth8"]))
    from sp_jax import predict

    with pytest.raises(ValueError, match="8-bit depth image .*--depth-scale"):
        predict.load_depth(ws["depth8"])
    q = bench_lib.load_bench(ws["bench"])[0]
    shutil.copyfile(ws["depth8"], tmp_path / "d8.png")
    with pytest.raises(bench_lib.BenchError, match="8-bit depth image"):
        bench_lib.load_depth(q.__class__(**{**q.__dict__, "depth_ref": tmp_path / "d8.png"}))
    _png(tmp_path / "zeros.png", np.zeros((30, 40), np.uint16))
    with pytest.warns(depth.DepthWarning, match=r"only 0.00% of the depth pixels are valid"):
        frames.read_depth(tmp_path / "zeros.png")


def test_all_invalid_depth_warns_on_the_command_line(ws, tmp_path, capsys):
    _png(tmp_path / "zeros.png", np.zeros((30, 40), np.uint16))
    argv = PREDICT.format(**ws).replace(ws["depth16"], str(tmp_path / "zeros.png"))
    rc, err = run_cli([*shlex.split(argv), "--depth-scale=-1"], capsys)  # stops after reading the depth
    assert rc == 2 and re.search(r"sp-jax: warning: .*zeros.png: only 0.00% of the depth pixels are valid", err)


# --- 7. deferred failures are caught where the input enters -----------------------------------------------------------


def test_every_tokenizer_control_token_is_refused_in_user_text():
    tok = tokenizer_lib.load_tokenizer()
    special = tokenizer_lib.special_tokens(tok)
    assert {"<|im_end|>", "<think>", "<tool_call>", "<|fim_prefix|>", "<dpt_pad>"} <= special
    config = model_config_from(mini.get_config())
    processor = Processor(config, ProcessorConfig(image_size=(32, 32)), tok)
    rgb, depth_mm = np.zeros((32, 32, 3), np.uint8), np.full((32, 32), 500, np.uint16)
    for token in sorted(special):
        with pytest.raises(ValueError, match="contains special tokens"):
            processor(rgb, depth_mm, f"point to {token} the cup", "[(1, 2, 3)]")
        with pytest.raises(ValueError, match="contains special tokens"):
            processor(rgb, depth_mm, "point to the cup", f"[(1, 2, 3)]{token}")


def test_a_bool_is_not_an_int_and_keys_must_exist():
    with pytest.raises(UserError, match="batch_size=True"):
        train_cli.load_config("configs/mini.py", ["--config.train.batch_size=True"])
    with pytest.raises(UserError, match="batch_size=2.5"):
        train_cli.load_config("configs/mini.py", ["--config.train.batch_size=2.5"])
    c = train_cli.load_config("configs/mini.py:xyz", ["--config.train.batch_size=16", "--config.data.path=/d"])
    assert (c.train.batch_size, c.data.path, c.model.depth.input) == (16, "/d", "xyz")
    with pytest.raises(UserError, match="unknown config key 'config.nope'"):
        train_cli.load_config("configs/mini.py", ["--config.nope.x=1"])


# --- 8. exported folders are readable by the team ---------------------------------------------------------------------


def test_exported_folders_follow_the_umask(ws, tmp_path, capsys):
    mask = os.umask(0o022)
    try:
        assert run_cli(["convert", ws["hf"], str(tmp_path / "spj"), "--to", "sp-jax"], capsys)[0] == 0
        assert run_cli(["convert", str(tmp_path / "spj"), str(tmp_path / "hf"), "--to", "hf"], capsys)[0] == 0
        with files.atomic_folder(tmp_path / "plain") as tmp:
            (tmp / "f.txt").write_text("x")
    finally:
        os.umask(mask)
    for folder in (tmp_path / "spj", tmp_path / "hf", tmp_path / "plain"):
        for p in [folder, *folder.rglob("*")]:
            want = 0o755 if p.is_dir() else 0o644
            assert stat.S_IMODE(p.stat().st_mode) == want, (p, oct(p.stat().st_mode))


def test_damaged_training_checkpoint_is_named(tmp_path):
    """A truncated training checkpoint (resume, or stage 2's init_from) is a UserError naming the step folder."""
    import grain

    from sp_jax.train import checkpoint as train_checkpoint

    state = {"params": {"w": np.arange(6, dtype=np.float32)}}
    data_iter = iter(grain.MapDataset.range(4).to_iter_dataset())
    ckpt = train_checkpoint.Checkpointer(tmp_path / "checkpoints", async_save=False)
    ckpt.save(1, state, data_iter, {"train": {"stage": 1}})
    ckpt.wait()
    ckpt.close()
    _corrupt(tmp_path / "checkpoints" / "1" / "state", "**/*", "truncate")
    abstract = {"params": {"w": jax.ShapeDtypeStruct((6,), np.float32)}}
    with pytest.raises(UserError, match=r"checkpoints/1: unreadable checkpoint"):
        train_checkpoint.restore_params(tmp_path / "checkpoints", abstract["params"])
    ckpt = train_checkpoint.Checkpointer(tmp_path / "checkpoints", async_save=False)
    with pytest.raises(UserError, match=r"checkpoints/1: unreadable checkpoint"):
        ckpt.restore(abstract, data_iter)
    ckpt.close()
