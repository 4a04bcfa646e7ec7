"""`sp-jax eval score` end to end, `eval run`'s plumbing with a test-double generate_fn (no model), and batched
left-padded decoding against each prompt alone (log-probabilities of the generated tokens)."""

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image
from test_predict import ScriptedSampler, random_params, real_token_config

from sp_jax import cli, points
from sp_jax.eval import bench, report
from sp_jax.eval import run as run_lib
from sp_jax.generate import SamplingConfig
from sp_jax.input_pipeline.processor import Processor, ProcessorConfig
from sp_jax.sampler import GrowingShapes, Request, Sampler


@pytest.fixture
def bench_file(tmp_path):
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)).save(tmp_path / "rgb.png")
    mask = np.zeros((60, 80), bool)
    mask[10:30, 20:50] = True
    bench.save_mask(tmp_path / "mask.png", mask)
    bench.save_depth(tmp_path / "depth.png", np.full((60, 80), 800, np.uint16))
    touch = {"kind": "touchable", "image": "rgb.png", "image_size": [80, 60], "mask": "mask.png", "question": "q"}
    objects = [
        {"name": "cup", "box_min": [-0.05, -0.05, 0.95], "box_max": [0.05, 0.05, 1.05]},
        {"name": "box", "box_min": [0.35, -0.05, 0.95], "box_max": [0.45, 0.05, 1.05]},
    ]
    air = {"kind": "air", "image": "rgb.png", "image_size": [80, 60], "intrinsics": [80.0, 80.0, 40.0, 30.0]}
    air = {**air, "objects": objects, "question": "right of the cup"}
    # Ground truth (0.2, 0, 1) m: x = 80 * 0.2 + 40 = 56 px -> u = 700; v = 500.
    records = [
        {"id": "t1", "category": "OAP", "depth_ref": "depth.png", "answer": "[(400, 300, 800)]", **touch},
        {"id": "t2", "category": "SAL", "depth_ref": None, "answer": "[(300, 200, 800)]", **touch},
        {"id": "a1", "subtype": "direction", "anchors": [0], "direction": [1, 0, 0],
         "answer": "[(700, 500, 1000)]", **air},
        {"id": "a2", "subtype": "between_offset", "anchors": [0, 1], "distance_from": 0, "distance_m": 0.2,
         "answer": "[(700, 500, 1000)]", **air},
    ]  # fmt: skip
    path = tmp_path / "bench.jsonl"
    bench.write_bench(path, records)
    return path


def _pred(tmp_path, records):
    path = tmp_path / "pred.jsonl"
    bench.write_jsonl(path, records)
    return path


def test_score_cli_ground_truth_is_perfect(bench_file, tmp_path, capsys):
    queries = bench.load_bench(bench_file)
    pred = _pred(tmp_path, [{"id": q.id, "text": q.answer} for q in queries])
    out = tmp_path / "m" / "metrics.json"
    assert cli.main(["eval", "score", "--bench", str(bench_file), "--pred", str(pred), "--out", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["touchable"]["overall"] == 1.0 and m["touchable"]["mae_z_mm"]["all"] == 0.0
    assert (m["air"]["DirPt"], m["air"]["MetPt@5cm"], m["air"]["FullPt"]) == (1.0, 1.0, 1.0)
    assert m["air"]["MeanErr_cm"] == pytest.approx(0.0, abs=1e-6)
    assert m["missing"]["n"] == 0
    printed = capsys.readouterr().out
    assert "### Touchable points" in printed and "| DirPt | MetPt@5cm | FullPt | MeanErr (cm) |" in printed


def test_score_cli_bad_input_exit_code(bench_file, tmp_path, capsys):
    pred = _pred(tmp_path, [{"id": "nope", "text": "[(1, 2, 3)]"}])
    assert cli.main(["eval", "score", "--bench", str(bench_file), "--pred", str(pred)]) == 2
    assert "pred.jsonl:1: prediction id 'nope' is not in the bench" in capsys.readouterr().err


def test_score_cli_reports_missing(bench_file, tmp_path, capsys):
    pred = _pred(tmp_path, [{"id": "t1", "text": "[(400, 300, 800)]"}])
    assert cli.main(["eval", "score", "--bench", str(bench_file), "--pred", str(pred)]) == 0
    assert "**3 queries have no prediction** (scored as wrong): t2, a1, a2" in capsys.readouterr().out


def test_run_plumbing_with_test_double(bench_file, tmp_path):
    """TEST DOUBLE: a generate_fn that answers each query with its own ground truth, shifted for one query."""
    calls = []

    def fake_generate(queries):
        calls.append([q.id for q in queries])
        inputs = [run_lib.model_input(q) for q in queries]  # what a real model would receive
        assert all(i.rgb.shape == (60, 80, 3) and i.rgb.dtype == np.uint8 for i in inputs)
        assert [i.depth_mm is not None for i in inputs] == [q.id == "t1" for q in queries]
        return ["[(10, 10, 800)]" if q.id == "t2" else q.answer for q in queries]

    out = tmp_path / "run"
    scores = run_lib.run(bench_file, fake_generate, out, batch_size=3)
    assert calls == [["t1", "t2", "a1"], ["a2", "a2", "a2"]]  # the last batch filled up: one program shape
    preds = [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]
    assert [p["id"] for p in preds] == ["t1", "t2", "a1", "a2"] and preds[1]["text"] == "[(10, 10, 800)]"
    assert scores.metrics["touchable"]["by_category"] == {"OAP": 1.0, "SAL": 0.0}
    assert json.loads((out / "metrics.json").read_text()) == json.loads(json.dumps(scores.metrics))
    md = (out / "report.md").read_text()
    assert "# Evaluation report" in md and "touchable_depth_error.png" in md
    figures = sorted(p.name for p in (out / "figures").iterdir())
    assert "touchable-OAP-t1.png" in figures and "air-between-a2.png" in figures and "air_distance_error.png" in figures
    for name in figures:
        with Image.open(out / "figures" / name) as im:
            assert im.size[0] > 0 and name in md


def test_a_bench_smaller_than_one_batch_is_not_filled_up(bench_file):
    queries = bench.load_bench(bench_file)
    calls = []
    generate = lambda qs: calls.append([q.id for q in qs]) or [q.id for q in qs]
    assert run_lib.generate_predictions(queries, generate, batch_size=8) == {q.id: q.id for q in queries}
    assert calls == [["t1", "t2", "a1", "a2"]]  # one program either way: no copies generated


def test_a_last_partial_batch_is_filled_with_copies_whose_answers_are_dropped(bench_file):
    queries = bench.load_bench(bench_file)
    calls = []
    generate = lambda qs: calls.append([q.id for q in qs]) or [f"{q.id}#{len(calls)}" for q in qs]
    assert run_lib.generate_predictions(queries, generate, batch_size=3) == {
        "t1": "t1#1",
        "t2": "t2#1",
        "a1": "a1#1",
        "a2": "a2#2",
    }
    assert calls == [["t1", "t2", "a1"], ["a2", "a2", "a2"]]  # the full batches' shape: one compiled program


def test_a_bench_generates_at_the_largest_shape_so_far(bench_file):
    """`sampler_generate_fn` pads each batch at least to the largest before it (one compiled program per bench): a
    short prompt after a long one gets the long one's shape; a longer one grows it. `request_batch` alone buckets."""
    sampler = ScriptedSampler(Processor(real_token_config(), ProcessorConfig((64, 64))), "[(500, 500)]")
    queries = {q.id: q for q in bench.load_bench(bench_file)}
    long_q = dataclasses.replace(queries["t1"], question="point to the cup left of the box, a little further " * 8)
    generate = run_lib.sampler_generate_fn(sampler, SamplingConfig(), 4)
    longer_q = dataclasses.replace(long_q, question=long_q.question * 2)
    for batch in ([long_q], [queries["t1"]], [longer_q]):
        assert generate(batch) == ["[(500, 500)]"]
    shapes = [call["batch"].input_ids.shape for call in sampler.calls]
    alone = sampler.batch([run_lib.model_input(queries["t1"])]).input_ids.shape
    assert shapes[1] == shapes[0] != alone and shapes[2][1] > shapes[0][1]
    grow = GrowingShapes()
    first = sampler.batch([run_lib.model_input(long_q)], grow=grow)
    assert (grow.length, grow.patches) == (first.input_ids.shape[1], len(first.rgb["pixel_values"]))


def test_run_rejects_a_generate_fn_with_wrong_count(bench_file, tmp_path):
    with pytest.raises(RuntimeError, match="returned 1 values for 2 queries"):
        run_lib.run(bench_file, lambda qs: ["[]"], tmp_path / "x", batch_size=2)


def test_draw_query_marks_points(bench_file, tmp_path):
    (q,) = [q for q in bench.load_bench(bench_file) if q.id == "t1"]
    from sp_jax.eval import metrics

    result = metrics.score_query(q, "[(400, 300, 800), (900, 900, 800)]", metrics.PAPER_RULES)
    report.draw_query(result, tmp_path / "fig.png")
    image = np.asarray(Image.open(tmp_path / "fig.png"))
    scale = report.MIN_FIGURE_SIDE / 80  # upscaled to 384 px on the longer side, the caption below
    x, y = ((c + 0.5) * scale - 0.5 for c in points.from_uv(900, 900, 80, 60))
    r = max(5.0, 0.015 * 384)
    assert tuple(image[round(y - r), round(x)]) == (230, 40, 40)  # the wrong point's red circle, top edge
    assert image.shape[1] == 384 and image.shape[0] > 288  # 60 px * 4.8 + the instruction


def test_batched_left_padded_decode_log_probs_equal_each_prompt_alone():
    """Each row of a left-padded batch decodes as its prompt alone: the log-probability of every generated token
    (greedy, 6 steps, no eos) equals a teacher-forced forward pass without cache or left padding over that row's prompt
    + the generated tokens, whose positions are written here from the spec (docs/qwen3vl.md: the n-th new token sits
    at max(prompt positions) + 1 + n on all three axes). Decode positions off by the row's padding move these by
    0.05 nats or more (docs/testing.md); floating-point noise is < 1e-6. A tiny random Qwen3-VL (Qwen vocabulary),
    64x64 images (4 merged tokens: rope delta -2)."""
    config = real_token_config()
    sampler = Sampler(config, random_params(config), Processor(config, ProcessorConfig((64, 64))))
    rng = np.random.default_rng(0)
    instructions = ("q", "Point to the cup.", "right of the cup, a little further than the box")
    requests = [Request(rng.integers(0, 256, (48 + 16 * i, 64, 3), dtype=np.uint8), None, q)
                for i, q in enumerate(instructions)]  # fmt: skip
    batch = sampler.batch(requests)  # left padded to a compile bucket
    b, t = batch.input_ids.shape
    lengths = batch.attention_mask.sum(-1)
    assert len(set(lengths.tolist())) == b and (lengths < t).all()  # every row padded, each by a different amount
    assert (batch.rope_deltas == -2).all()
    new = 6
    tokens, log_probs = sampler.generate(batch, new, eos_ids=(-1,), log_probs=True)
    assert tokens.shape == log_probs.shape == (b, new)

    # The reference: each prompt's real columns, then its generated tokens (right padded: causal attention never
    # looks right), in one forward pass.
    width = int(lengths.max()) + new - 1
    ids, mask, pos = np.zeros((b, width), np.int32), np.zeros((b, width), np.int32), np.zeros((3, b, width), np.int32)
    for i, n in enumerate(lengths):
        prompt = batch.positions[:, i, t - n :]
        ids[i, : n + new - 1] = np.concatenate([batch.input_ids[i, t - n :], tokens[i, :-1]])
        mask[i, : n + new - 1] = 1
        pos[:, i, :n] = prompt
        pos[:, i, n : n + new - 1] = prompt.max() + 1 + np.arange(new - 1)
    teacher = batch.replace(input_ids=ids, attention_mask=mask, positions=pos, rope_deltas=None)
    logits = np.asarray(sampler.logits(teacher), np.float64)
    for i, n in enumerate(lengths):
        at = logits[i, n - 1 + np.arange(new)]  # [new, V]: the logits that chose each new token
        want = at[np.arange(new), tokens[i]] - np.log(np.exp(at - at.max(-1, keepdims=True)).sum(-1)) - at.max(-1)
        np.testing.assert_array_equal(tokens[i], at.argmax(-1))
        np.testing.assert_allclose(log_probs[i], want, rtol=0, atol=1e-5, err_msg=f"row {i}")


@pytest.mark.slow
def test_model_adapter_end_to_end(bench_file, tmp_path):
    """The real adapter (Sampler: Processor + collate + generate_jit + decode) on a tiny random Qwen3-VL (Qwen vocab).

    Slow (~100 s on 2 shared cores: initialising a 151936-row embedding and compiling prefill + decode).
    """
    import jax
    from flax import linen as nn
    from hf_reference import tiny_config

    from sp_jax.models.config import ModelConfig
    from sp_jax.models.model import init_params

    d = ModelConfig()  # the real Qwen3-VL token ids, so the bundled tokenizer matches
    ids = {
        k: getattr(d, k) for k in ("image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id")
    }
    text = {"vocab_size": d.text.vocab_size, "bos_token_id": d.text.bos_token_id, "eos_token_id": d.text.eos_token_id}
    depth = {k: getattr(d.depth, k) for k in ("start_token_id", "end_token_id", "pad_token_id")}
    cfg = tiny_config(text=text, depth=depth, **ids)
    sampler = Sampler(cfg, nn.unbox(init_params(cfg, jax.random.key(0))), Processor(cfg, ProcessorConfig((64, 64))))
    fn = run_lib.sampler_generate_fn(sampler, SamplingConfig(do_sample=False), 4)
    scores = run_lib.run(bench_file, fn, tmp_path / "out", batch_size=2)
    preds = [json.loads(line) for line in (tmp_path / "out" / "predictions.jsonl").read_text().splitlines()]
    # Each saved answer is the sampler's greedy answer to that query (run() kept ids and answers together), and the
    # returned scores are `sp-jax eval score` of the saved file.
    queries = {q.id: q for q in bench.load_bench(bench_file)}
    assert [p["id"] for p in preds] == ["t1", "t2", "a1", "a2"]
    assert [p["text"] for p in preds] == [fn([queries[p["id"]]])[0] for p in preds]
    out = tmp_path / "rescored.json"
    argv = ["eval", "score", "--bench", str(bench_file), "--pred", str(tmp_path / "out" / "predictions.jsonl")]
    assert cli.main([*argv, "--out", str(out)]) == 0
    assert json.loads(json.dumps(scores.metrics)) == json.loads(out.read_text())
