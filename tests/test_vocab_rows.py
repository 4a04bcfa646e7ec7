"""`train.vocab_rows`: the LM head trains only the rows of token ids the data contains, and that is exact.

All rows outside are tied to one shared row at the start and must stay tied; the loss the trainer reports must be the
full-vocabulary cross-entropy of the model with those rows tied (computed here with the uncut 151936-row head).
"""

import jax
import numpy as np
import pytest
from test_trainer import config, sample

from sp_jax.configs.common import model_config_from
from sp_jax.input_pipeline import pipeline, tfds_builder
from sp_jax.models.adapter import build_model
from sp_jax.train import checkpoint, loss, metrics, trainer

STEPS = 2


@pytest.fixture(scope="module")
def data_path(tmp_path_factory):
    samples = tfds_builder.samples_source([sample(i) for i in range(8)])
    return str(tfds_builder.write_dataset(tmp_path_factory.mktemp("data"), {"train": samples}))


@pytest.fixture(scope="module")
def examples(data_path):
    """The data's vocabulary and the pipeline's first batch of 8 (each built once: a tokenizer load and a pipeline
    apiece). The data settings do not depend on the train settings the trainer test changes."""
    c = config(data_path)
    model_cfg = model_config_from(c)
    it, _ = pipeline.make_iterator(c.data, model_cfg, batch_size=8)
    return pipeline.data_vocabulary(c.data, model_cfg), next(it)


def test_vocabulary_is_every_token_of_the_examples(examples):
    vocab, b = examples
    used = np.union1d(np.asarray(b.input_ids).ravel(), np.asarray(b.targets).ravel())
    np.testing.assert_array_equal(vocab, used)  # the 8 records fill the batch: nothing more, nothing less


def test_rows_outside_stay_tied_and_the_loss_is_the_full_vocabulary_loss(data_path, examples, tmp_path, monkeypatch):
    c = config(data_path, vocab_rows=True, seed=3)
    c.stage2.num_steps = STEPS
    c.train.peak_flops = 1e12  # a known peak: the logged MFU gives back the FLOPs the trainer counted
    model_cfg = model_config_from(c)
    # The parameters the trainer starts from (a host copy of what it hands its optimiser, after its own tie), instead
    # of a second full-vocabulary init here; the trainer's final checkpoint is not written (nothing here reads it).
    started = {}
    fresh_state = trainer.fresh_state

    def spy(layout, params):
        started["params"] = jax.device_get(params)
        return fresh_state(layout, params)

    monkeypatch.setattr(trainer, "fresh_state", spy)
    monkeypatch.setattr(checkpoint.Checkpointer, "save", lambda *args, **kwargs: None)
    result = trainer.train(c, tmp_path / "run")
    vocab, first = examples
    initial = started["params"]
    table = np.asarray(result.state.params["language_model"]["embed_tokens"]["embedding"])
    start = np.asarray(initial["language_model"]["embed_tokens"]["embedding"])
    outside = np.setdiff1d(np.arange(table.shape[0]), vocab)
    assert outside.size and np.all(start[outside] == start[outside[0]])  # tied at the start
    assert np.all(table[outside] == table[outside[0]])  # still tied
    assert np.any(table[outside[0]] != start[outside[0]])  # and the shared row trained

    # Step 1's reported loss = the uncut head's cross-entropy on the tied start and the first batch.
    full = build_model(model_cfg)
    ce, aux = jax.jit(lambda p, b: loss.loss_sums(full, p, b, 1, c.train.logits_chunk))(initial, first)
    np.testing.assert_allclose(result.history[0]["loss"], float(ce / aux["tokens"]), rtol=1e-5)

    # The logged MFU counts the head the step computes: the cut head's N + 1 columns, not the 151936 rows.
    step1 = result.history[0]
    cut_cfg = model_cfg.replace(text={"vocab_size": len(vocab) + 1})
    counted = metrics.train_flops_per_step(
        cut_cfg,
        c.train.batch_size,
        c.data.seq_len,
        step1["tokens"],
        metrics.image_patches(first),
        metrics.segment_lengths(first),
    )
    np.testing.assert_allclose(step1["mfu"] * step1["step_time"] * 1e12 * jax.device_count(), counted, rtol=1e-9)
