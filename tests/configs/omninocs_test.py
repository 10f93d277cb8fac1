"""The experiment config: paper recipe by default, CPU-sized synthetic variant."""

import pathlib

import pytest

from configs import omninocs

ROOT = pathlib.Path(__file__).resolve().parents[2]


load = omninocs.get_config


def test_paper_recipe():
  config = load()
  # Paper appendix C: B/14 at 896, batch 128, 200k steps, Adam 1e-4, warmup
  # 1000, wd 1e-6 conv / 1e-4 dense, clip 10, dropout 0.2.
  assert config.model.backbone.variant == "vitb14"
  assert config.input.image_size == 896
  assert config.batch_size == 128
  assert config.total_steps == 200_000
  assert config.optim.learning_rate == 1e-4
  assert config.optim.warmup_steps == 1000
  assert (config.optim.conv_weight_decay, config.optim.dense_weight_decay) == (1e-6, 1e-4)
  assert config.optim.grad_clip_norm == 10.0
  assert config.model.dropout == 0.2
  assert config.model.nocs_head.num_blocks == 10
  assert config.model.nocs_head.num_bins == 50
  assert config.model.roi_size == 28
  assert config.model.dpt.width == 512
  # The NOCS convention is the data's, measured by the TFDS build (data.conventions).
  assert config.data.nocs_normalization == config.model.nocs_normalization == "auto"
  for key in ("batch_size", "total_steps", "ckpt_steps", "log_train_steps"):
    assert key in config


def test_synthetic_variant_is_small_and_on_synthetic_data():
  config = load("synthetic")
  assert config.data.name == "omninocs/synthetic:1.4.0"
  assert config.input.image_size % 14 == 0
  assert config.batch_size <= 16
  # The main job must fit 15 min on 2 cores on the slow days, build included: at most the
  # compute of 600 steps of batch 8.
  assert config.total_steps * config.batch_size <= 600 * 8


def test_synthetic_sparse_differs_from_synthetic_only_in_its_data():
  sparse, dense = load("synthetic_sparse").to_dict(), load("synthetic").to_dict()
  assert sparse["data"].pop("name") == "omninocs/synthetic_sparse:1.4.0"
  dense["data"].pop("name")
  assert sparse == dense


def test_cubeformer_variant():
  assert load("cubeformer").model.kind == "cubeformer"


def test_unknown_variant():
  with pytest.raises(ValueError, match="synthetic"):
    load("nope")


def test_synthetic_long_is_synthetic_with_a_longer_budget():
  long, short = load("synthetic_long").to_dict(), load("synthetic").to_dict()
  assert long["total_steps"] > 5 * short["total_steps"]
  assert long["keep_checkpoints"] * long["ckpt_steps"] >= long["total_steps"]  # All scored.
  assert long["eval"].pop("attribution") and not short["eval"].pop("attribution")
  for key in ("batch_size", "total_steps", "ckpt_steps", "keep_checkpoints", "log_train_steps"):
    long.pop(key), short.pop(key)
  long["eval"].pop("timeout_secs"), short["eval"].pop("timeout_secs")
  assert long == short  # The same model, data and recipe: the difference is the budget.


@pytest.mark.parametrize("arg", ["", "synthetic", "synthetic_sparse", "synthetic_long",
                                 "cubeformer", "tiny"])
def test_every_variant_passes_the_config_check(arg):
  from nocsformer_jax import config_checks  # pylint: disable=g-import-not-at-top
  config = load(arg)
  if config.model.backbone.frozen and not config.model.backbone.allow_random_frozen:
    config.model.backbone.init_from = "/weights/dinov2_vitb14"  # What a paper run passes.
  config_checks.check_config(config)


@pytest.mark.parametrize("arg", ["", "cubeformer"])
def test_the_paper_configs_refuse_a_frozen_random_backbone(arg):
  from nocsformer_jax import config_checks  # pylint: disable=g-import-not-at-top
  with pytest.raises(config_checks.ConfigError) as raised:
    config_checks.check_config(load(arg))
  message = str(raised.value)
  assert "frozen=True without init_from would train the heads on a random DINOv2" in message
  assert ("convert_dinov2 --input=dinov2_vitb14_pretrain.pth --output=DIR` and pass "
          "--config.model.backbone.init_from=DIR") in message
  # Only by the named opt-in (the tiny test config's), never by accident.
  config = load(arg)
  config.model.backbone.allow_random_frozen = True
  config_checks.check_config(config)


def test_the_default_fits_accelerators_and_cpu_runs_stay_float32(monkeypatch):
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.models import trunk  # pylint: disable=g-import-not-at-top
  paper = load("")
  assert paper.model.remat and paper.model.dtype == "auto"
  assert not load("synthetic").model.remat and not load("tiny").model.remat
  assert trunk.compute_dtype(paper.model) == jnp.float32  # This CPU.
  for backend in ("gpu", "tpu"):
    monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
    assert trunk.compute_dtype(paper.model) == jnp.bfloat16
