"""Config files, ablation variants, command-line overrides, `model_config_from`, FLOPs per step."""

import pytest

from sp_jax.configs import common, demo, mini, spatialpoint_4b
from sp_jax.models.config import ModelConfig
from sp_jax.train import cli, metrics


@pytest.mark.parametrize("module", [mini, demo, spatialpoint_4b])
def test_configs_build_model_configs(module):
    cfg = common.model_config_from(module.get_config())
    assert cfg.depth.input == "spatialbot" and cfg.text.vocab_size >= 151672
    for variant, changes in common.VARIANTS.items():
        depth = common.model_config_from(module.get_config(variant)).depth
        assert all(getattr(depth, k) == v for k, v in changes.items()), variant


def test_paper_recipe():
    c = spatialpoint_4b.get_config()
    cfg = common.model_config_from(c)
    assert cfg.replace(depth={"input": "none"}, runtime=ModelConfig().runtime) == ModelConfig()  # Qwen3-VL-4B-Instruct
    assert (cfg.runtime.dtype, cfg.runtime.param_dtype, cfg.runtime.remat_policy) == ("bfloat16", "float32", "full")
    devices = c.mesh.data * c.mesh.fsdp * c.mesh.tensor
    # Native resolution, packed: one 4096-token row (~4-6 samples) per device per micro-batch, accumulation 2.
    assert (devices, c.train.batch_size // c.train.grad_accum // devices, c.train.grad_accum) == (8, 1, 2)
    assert (c.data.packing, c.data.image_size, c.data.seq_len, c.data.patches_per_row) == (True, 0, 4096, 7168)
    assert c.stage2.epochs == 1.0 and c.stage1.groups == common.STAGE1_DUAL and c.stage2.groups == common.STAGE2
    assert dict(c.stage1.groups)["depth_visual/.*"]["lr_mult"] == 10.0
    assert spatialpoint_4b.get_config("shared").stage1.groups == common.STAGE1_SHARED
    with pytest.raises(ValueError, match="unknown config variant 'rgb'"):
        spatialpoint_4b.get_config("rgb")


def test_overrides_and_unknown_keys(tmp_path):
    c = cli.load_config(
        "configs/mini.py:xyz",
        ["--config.optim.lr=3e-5", "--config.train.stage=2", "--config.data.path=/d", "--config.model.vision.depth=3"],
    )
    assert (c.optim.lr, c.train.stage, c.data.path, c.model.depth.input) == (3e-5, 2, "/d", "xyz")
    assert common.model_config_from(c).vision.depth == 3
    for bad, message in [
        ("--config.train.lrr=1", "unknown config key 'config.train.lrr'"),
        ("--config.nope.x=1", "unknown config key 'config.nope'"),
        ("--config.train.stage=two", "config.train.stage=two"),
        ("--config.train=1", "config.train=1"),
    ]:
        with pytest.raises(ValueError, match=message):
            cli.load_config("configs/mini.py:xyz", [bad])
    c.model.text = {"hiddensize": 8}
    with pytest.raises(ValueError, match=r"config.model.text: unknown field\(s\) \['hiddensize'\]"):
        common.model_config_from(c)
    with pytest.raises(ValueError, match="unknown config key 'config.train.nope'"):
        cli.main(["--config", "configs/mini.py", "--workdir", str(tmp_path), "--config.train.nope=1"])


def test_flops_match_the_spec_numbers():
    # docs/qwen3vl.md (FLOPs): 4B LM matmuls 8.045 GFLOP/token incl. lm_head, 589,824 FLOPs per context key; vision
    # 661.7 MFLOP/patch + 98,304 per patch of the image.
    cfg = ModelConfig()
    per_token = metrics.train_flops_per_step(cfg.replace(depth={"input": "none"}), 1, 1, 1, []) / 3
    assert per_token == pytest.approx(8.045e9 + 589_824 / 2, rel=1e-3)
    v = metrics.vision_forward_flops(cfg.vision, 1024)
    assert v / 1024 == pytest.approx(661.7e6 + 98_304 * 1024, rel=1e-3)
