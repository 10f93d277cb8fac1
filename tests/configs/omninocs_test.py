"""The experiment config: the paper recipe pinned against the paper, every variant built,
every field read by the library."""

import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import omninocs
from nocsformer_jax import config_checks
from nocsformer_jax.models import registry
from nocsformer_jax.models import trunk
from nocsformer_jax.models import vit

ROOT = pathlib.Path(__file__).resolve().parents[2]

load = omninocs.get_config
VARIANTS = sorted(omninocs.VARIANTS)

# XLA's CPU optimisation dominates the compile of these tiny models; level 0 is the same
# function, compiled faster.
_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


# The paper recipe, field by field (`test_every_paper_recipe_field_is_pinned`).
PAPER_RECIPE = {
    'batch_size': 128,
    'ckpt_steps': 5000,
    'data.build_if_missing': True,
    'data.data_dir': None,
    'data.manual_dir': None,
    'data.map_alignment': 'auto',
    'data.name': 'omninocs/all_but_nocsreal275',
    'data.nocs_normalization': 'auto',
    'data.subset_conventions': '',
    'data.train_split': 'train',
    'eval.attribution': False,
    'eval.baseline_frames': 512,
    'eval.baselines': True,
    'eval.batch_size': 16,
    'eval.max_instances': 0,
    'eval.num_visualizations': 4,
    'eval.poll_secs': 10.0,
    'eval.protocol': None,
    'eval.split': 'val',
    'eval.timeout_secs': 3600.0,
    'eval.write_predictions': False,
    'input.image_size': 896,
    'input.max_instances': 16,
    'input.scale_range': (0.5, 1.5),
    'input.shuffle_buffer': 2000,
    'keep_checkpoints': 3,
    'log_train_steps': 50,
    'loss.size_l1': 'relative',
    'loss.symmetry': False,
    'loss.w_mask': 1.0,
    'loss.w_nocs': 1.0,
    'loss.w_nocs_l1': 1.0,
    'loss.w_pnp': 1.0,
    'loss.w_size': 1.0,
    'loss.w_solved_depth': 0.0,
    'loss.w_ss': 0.02,
    'mesh': (('data', -1),),
    'model.attention_impl': None,
    'model.backbone.frozen': True,
    'model.backbone.init_from': None,
    'model.backbone.tap_blocks': (3, 6, 9, 12),
    'model.backbone.variant': 'vitb14',
    'model.box_geometry': False,
    'model.dpt.reassemble_widths': (96, 192, 384, 768),
    'model.dpt.width': 512,
    'model.dropout': 0.2,
    'model.dtype': 'auto',
    'model.head_attention_heads': 8,
    'model.image_skip.width': 0,
    'model.kind': 'nocsformer',
    'model.localization.mask_threshold': 0.5,
    'model.localization.min_points': 4,
    'model.localization.pose_gradient': True,
    'model.nocs_head.kind': 'transformer',
    'model.nocs_head.num_bins': 50,
    'model.nocs_head.num_blocks': 10,
    'model.nocs_head.width': 512,
    'model.pnp_head.mlp_dims': (1024, 256),
    'model.pnp_head.width': 128,
    'model.remat': True,
    'model.roi_size': 28,
    'model.size_head.log_size_range': (-5.0, 4.0),
    'model.size_head.num_bins': 96,
    'model.size_head.num_blocks': 2,
    'model.size_head.width': 512,
    'multihost': False,
    'optim.adam_b2': 0.999,
    'optim.conv_weight_decay': 1e-06,
    'optim.decay': 'none',
    'optim.dense_weight_decay': 0.0001,
    'optim.grad_clip_norm': 10.0,
    'optim.learning_rate': 0.0001,
    'optim.warmup_steps': 1000,
    'partition_rules': (),
    'seed': 0,
    'total_steps': 200000,
}


def _leaf(config, dotted):
  """The value of a dotted leaf (lists as tuples)."""
  for key in dotted.split("."):
    config = config[key]
  return tuple(config) if isinstance(config, list) else config


def _leaves(config, prefix=""):
  """Dotted names of every leaf field."""
  out = []
  for key, value in config.items():
    if hasattr(value, "items"):
      out += _leaves(value, f"{prefix}{key}.")
    else:
      out.append(prefix + key)
  return out


def test_paper_recipe():
  config = load()
  # §4.1 and appendix C.2: a frozen DINOv2 B/14 at 896 x 896, DPT on every third block's
  # output, features of dimension 512; RoIAlign into 28 x 28; a 10-block transformer NOCS head.
  assert config.model.kind == "nocsformer"
  assert config.model.backbone.variant == "vitb14" and config.model.backbone.frozen
  assert config.input.image_size == 896
  assert tuple(config.model.backbone.tap_blocks) == (3, 6, 9, 12)
  assert config.model.dpt.width == 512
  assert config.model.roi_size == 28
  assert config.model.nocs_head.kind == "transformer"
  assert config.model.nocs_head.num_blocks == 10
  # §5.4: 50 non-overlapping NOCS bins.
  assert config.model.nocs_head.num_bins == 50
  # Appendix C.1: random resize in [0.5, 1.5].
  assert tuple(config.input.scale_range) == (0.5, 1.5)
  # Appendix C.4: batch 128, Adam at 1e-4 for 200k steps, 1000 warmup steps, weight decay
  # 1e-6 (convolutions) / 1e-4 (MLPs), 20 % dropout, global-norm clipping at 10.
  assert config.batch_size == 128
  assert config.total_steps == 200_000
  assert config.optim.learning_rate == 1e-4
  assert config.optim.warmup_steps == 1000
  assert (config.optim.conv_weight_decay, config.optim.dense_weight_decay) == (1e-6, 1e-4)
  assert config.model.dropout == 0.2
  assert config.optim.grad_clip_norm == 10.0
  # §4.3: the total is the weighted sum of the size, mask, NOCS, reprojection and PnP
  # terms, L_NOCS = CE + L1 and the size's L1 relative to the GT size.
  for weight in ("w_size", "w_mask", "w_nocs", "w_ss", "w_pnp"):
    assert config.loss[weight] > 0, weight
  assert config.loss.w_nocs_l1 == 1.0 and config.loss.size_l1 == "relative"
  # SPEC §2: the NOCS convention is each subset's, measured by the TFDS build.
  assert config.data.nocs_normalization == config.data.map_alignment == "auto"
  assert config.data.subset_conventions == ""
  # §5: "holding out images from the NOCS-Real275 dataset" (its zero-shot protocol).
  assert config.data.name == "omninocs/all_but_nocsreal275"
  assert config.data.train_split == "train" and config.eval.split == "val"


def test_every_paper_recipe_field_is_pinned():
  """Every leaf of the paper config, pinned: a change of the recipe is a change of this
  table (the values the paper gives are checked with their sources above)."""
  got = {k: _leaf(load(), k) for k in _leaves(load())}
  assert got == PAPER_RECIPE, {k: got.get(k) for k in set(got) | set(PAPER_RECIPE)
                               if got.get(k) != PAPER_RECIPE.get(k)}


def test_what_the_paper_does_not_have_is_off_in_the_paper_recipe():
  config = load()
  assert config.model.image_skip.width == 0  # No image branch beside the RoI features.
  assert not config.model.box_geometry  # No box-geometry channels.
  assert not config.loss.symmetry  # §6 leaves symmetric objects open.
  assert config.loss.w_solved_depth == 0.0  # No loss on the solved depth.
  assert config.model.localization.pose_gradient  # Nothing stopped in the depth solve.
  assert config.optim.decay == "none"  # A warmup, then a constant rate.


def test_every_leaf_field_is_read_by_the_library():
  """Each field's name is read (`.name`, or `"name"` as a key, e.g. `losses.NOCSFORMER_WEIGHTS`)
  in a library module that also reads its section's name, so a field the code dropped cannot
  stay in the config."""
  sources = [p.read_text() for p in sorted((ROOT / "nocsformer_jax").rglob("*.py"))]

  def reads(name, text):
    return re.search(rf"\.{name}\b|[\"']{name}[\"']", text) is not None

  unread = []
  for field in _leaves(load()):
    *sections, name = field.split(".")
    if not any(reads(name, text) and all(reads(s, text) for s in sections[-1:])
               for text in sources):
      unread.append(field)
  assert not unread, unread


def test_every_variant_is_a_function_of_the_paper_config_that_only_sets_its_fields():
  paper = set(_leaves(load()))
  for name in VARIANTS:
    assert set(_leaves(load(name))) == paper, name


def _tiny_model_config(name):
  """Variant `name` shrunk by `tiny_sizes` (its head kinds and switches kept)."""
  config = omninocs.tiny_sizes(load(name))
  config.data.nocs_normalization = "diagonal"  # "auto" needs a prepared dataset.
  return config


def _distinct_models():
  """{"name+name": config}: the paper recipe and every variant, one entry per distinct model
  (`synthetic_sparse` trains `synthetic`'s model on other data, and so on)."""
  groups = {}
  for name in [""] + VARIANTS:
    config = _tiny_model_config(name)
    key = config.model.to_json(sort_keys=True) + config.data.nocs_normalization
    groups.setdefault(key, ([], config))[0].append(name or "paper")
  return {"+".join(names): config for names, config in groups.values()}


MODELS = _distinct_models()


def test_every_variant_has_a_model_built_below():
  built = {name for names in MODELS for name in names.split("+")}
  assert built == {"paper", *VARIANTS}


@pytest.mark.parametrize("names", sorted(MODELS))
def test_every_variant_builds_and_runs_at_tiny_size(names):
  """Init (its parameter shapes, `jax.eval_shape`; random values from NumPy, as XLA:CPU
  compiles a jitted init's RNG slowly) and one forward on one 56 px image with two boxes."""
  config = MODELS[names]
  model = registry.build_model(config)
  inputs = registry.dummy_inputs(1, config.input.image_size, 2)
  shapes = jax.eval_shape(lambda x: model.init(jax.random.key(0), **x, train=False), inputs)
  rng = np.random.default_rng(0)
  variables = jax.tree.map(lambda s: jnp.asarray(0.1 * rng.standard_normal(s.shape), s.dtype),
                           shapes)
  apply = lambda v, x: model.apply(v, **x, train=False)
  out = jax.jit(apply).lower(variables, inputs).compile(compiler_options=_FAST_COMPILE)(
      variables, inputs)
  params = variables["params"]
  for key, value in out.items():
    assert bool(jnp.all(jnp.isfinite(value))), (names, key)
  assert out["translation"].shape == (1, 2, 3)
  m = config.model
  if m.kind == "cubeformer":
    assert "cube_head" in params and "nocs" not in out
    return
  assert out["nocs"].shape == (1, 2, 2 * m.roi_size, 2 * m.roi_size, 3)
  assert ("nocs_logits" in out) == (m.nocs_head.num_bins > 0)
  head = params["nocs_head"]
  assert {"transformer": "encoder", "maskrcnn": "conv_3", "hourglass": "hourglass"}[
      m.nocs_head.kind] in head
  assert ("image_skip" in params) == (m.image_skip.width > 0)


@pytest.mark.parametrize("name", [""] + VARIANTS)
def test_every_variant_passes_the_config_check(name):
  config = load(name)
  if config.model.backbone.frozen and not config.model.backbone.init_from:
    config.model.backbone.init_from = "/weights/dinov2_vitb14"  # What a paper run passes.
  config_checks.check_config(config)


def test_the_ablations_are_the_paper_recipe_with_another_nocs_head():
  # Table 6: the Hourglass and Mask R-CNN heads, and regression instead of bins.
  for name, (field, value) in {"ablation_hourglass": ("kind", "hourglass"),
                               "ablation_maskrcnn": ("kind", "maskrcnn"),
                               "ablation_regression": ("num_bins", 0)}.items():
    variant, paper = load(name).to_dict(), load().to_dict()
    assert variant["model"]["nocs_head"].pop(field) == value, name
    paper["model"]["nocs_head"].pop(field)
    assert variant == paper, name
  cubeformer, paper = load("cubeformer").to_dict(), load().to_dict()
  assert cubeformer["model"].pop("kind") == "cubeformer"
  paper["model"].pop("kind")
  assert cubeformer == paper


def test_synthetic_variant_is_small_and_on_synthetic_data():
  config = load("synthetic")
  assert config.data.name == "omninocs/synthetic:1.5.0"
  assert not config.model.backbone.frozen  # No pretrained weights offline: it trains its ViT.
  assert config.model.backbone.variant in vit.SCRATCH_VARIANTS and config.input.image_size < 896


def test_synthetic_sparse_differs_from_synthetic_only_in_its_data():
  sparse, dense = load("synthetic_sparse").to_dict(), load("synthetic").to_dict()
  assert sparse["data"].pop("name") == "omninocs/synthetic_sparse:1.5.0"
  dense["data"].pop("name")
  assert sparse == dense


def test_synthetic_long_is_synthetic_with_a_longer_budget():
  long, short = load("synthetic_long").to_dict(), load("synthetic").to_dict()
  compute = lambda c: c["batch_size"] * c["total_steps"]  # Images seen.
  assert compute(long) > 5 * compute(short)
  assert long["keep_checkpoints"] * long["ckpt_steps"] >= long["total_steps"]  # All scored.
  assert long["eval"].pop("attribution") and not short["eval"].pop("attribution")
  for key in ("batch_size", "total_steps", "ckpt_steps", "keep_checkpoints", "log_train_steps"):
    long.pop(key), short.pop(key)
  long["eval"].pop("timeout_secs"), short["eval"].pop("timeout_secs")
  assert long == short  # The same model, data and recipe: the difference is the budget.


def test_unknown_variant():
  with pytest.raises(ValueError, match="synthetic"):
    load("nope")


@pytest.mark.parametrize("name", ["", "cubeformer"])
def test_the_paper_configs_refuse_a_frozen_random_backbone(name):
  with pytest.raises(config_checks.ConfigError) as raised:
    config_checks.check_config(load(name))
  message = str(raised.value)
  assert "frozen=True without init_from would train the heads on a random DINOv2" in message
  assert ("convert_dinov2 --input=dinov2_vitb14_pretrain.pth --output=DIR` and pass "
          "--config.model.backbone.init_from=DIR") in message
  # Only by the named opt-in (the tiny test config's), never by accident.
  config = load(name)
  config.model.backbone.init_from = vit.RANDOM_INIT
  config_checks.check_config(config)


def test_the_default_fits_accelerators_and_cpu_runs_stay_float32(monkeypatch):
  paper = load("")
  assert paper.model.remat and paper.model.dtype == "auto"
  assert not load("synthetic").model.remat and not load("tiny").model.remat
  assert trunk.compute_dtype(paper.model) == jnp.float32  # This CPU.
  for backend in ("gpu", "tpu"):
    monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
    assert trunk.compute_dtype(paper.model) == jnp.bfloat16
