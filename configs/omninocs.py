"""NOCSformer on OmniNOCS: the whole experiment in one config.

`get_config()` is the paper recipe (DINOv2 B/14 at 896x896, batch 128 over 16
devices, 200k steps, Adam 1e-4). Variants, selected as
`--config=configs/omninocs.py:ARG`:

  synthetic   CPU-sized end-to-end run on the embedded synthetic scenes
              (ViT-S-sized random backbone, small heads, a few hundred steps).
  cubeformer  the paper's Cubeformer baseline (direct box regression).

Override any field on the command line: `--config.total_steps=6`.
"""

import ml_collections


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  """Returns the paper configuration, or the variant named by `arg`."""
  config = ml_collections.ConfigDict()
  config.seed = 0

  # -- Durations (global batch; steps count optimizer updates). ------------
  config.batch_size = 128
  config.total_steps = 200_000
  config.ckpt_steps = 5_000
  config.log_train_steps = 50
  config.keep_checkpoints = 3

  # -- Data ---------------------------------------------------------------
  config.data = ml_collections.ConfigDict()
  config.data.name = "omninocs/all"  # TFDS name/config.
  config.data.data_dir = ml_collections.config_dict.placeholder(str)
  config.data.train_split = "train"
  config.data.eval_split = "val"
  config.data.nocs_normalization = "diagonal"  # SPEC §2: "diagonal" | "per_axis".

  # -- Input pipeline ------------------------------------------------------
  config.input = ml_collections.ConfigDict()
  config.input.image_size = 896  # Model resolution (square, multiple of 14).
  config.input.max_instances = 16  # Per image; padded with valid = False.
  config.input.scale_range = (0.5, 1.5)  # Paper appendix C.1.
  config.input.photometric_jitter = False
  config.input.box_jitter = 0.0  # Fraction of box size; 0 disables.
  config.input.shuffle_buffer = 2_000
  config.input.prefetch = 2

  # -- Model ---------------------------------------------------------------
  config.model = ml_collections.ConfigDict()
  config.model.kind = "nocsformer"  # "nocsformer" | "cubeformer".
  config.model.backbone = ml_collections.ConfigDict()
  config.model.backbone.variant = "vitb14"  # vits14 | vitb14 | vitl14 | vitg14.
  config.model.backbone.tap_blocks = (3, 6, 9, 12)
  config.model.backbone.init_from = ml_collections.config_dict.placeholder(str)
  config.model.dpt = ml_collections.ConfigDict()
  config.model.dpt.width = 512
  config.model.dpt.readout = "project"  # ignore | add | project.
  config.model.dpt.tap_norm = False
  config.model.roi_size = 28
  config.model.roi_sampling_ratio = 2
  config.model.nocs_head = ml_collections.ConfigDict()
  config.model.nocs_head.kind = "transformer"  # transformer | maskrcnn | hourglass.
  config.model.nocs_head.num_blocks = 10
  config.model.nocs_head.width = 512
  config.model.nocs_head.num_heads = 8
  config.model.nocs_head.num_bins = 50  # 0 = continuous regression (ablation).
  config.model.size_head = ml_collections.ConfigDict()
  config.model.size_head.num_blocks = 2
  config.model.size_head.width = 512
  config.model.size_head.num_heads = 8
  config.model.size_head.num_bins = 64
  config.model.size_head.log_size_range = (-3.0, 3.5)  # log metres: 5 cm .. 33 m.
  config.model.pnp_head = ml_collections.ConfigDict()
  config.model.pnp_head.width = 128
  config.model.pnp_head.num_convs = 3
  config.model.dropout = 0.2
  config.model.dtype = "float32"  # Compute dtype; "bfloat16" on accelerators.

  # -- Losses (paper §4.3 total = weighted sum) ------------------------------
  config.loss = ml_collections.ConfigDict()
  config.loss.w_mask = 1.0
  config.loss.w_nocs = 1.0
  config.loss.w_ss = 0.01
  config.loss.w_size = 1.0
  config.loss.w_pnp = 1.0

  # -- Optimizer (paper appendix C.4) ----------------------------------------
  config.optim = ml_collections.ConfigDict()
  config.optim.learning_rate = 1e-4
  config.optim.warmup_steps = 1_000
  config.optim.conv_weight_decay = 1e-6
  config.optim.dense_weight_decay = 1e-4
  config.optim.grad_clip_norm = 10.0

  # -- Sharding ------------------------------------------------------------
  config.mesh = [("data", -1)]
  config.partition_rules = []  # [(regex over param path, PartitionSpec tuple)].
  config.multihost = False

  # -- Evaluation ----------------------------------------------------------
  config.eval = ml_collections.ConfigDict()
  config.eval.split = "val"
  config.eval.batch_size = 16
  config.eval.every_steps = 10_000
  config.eval.write_predictions = False
  config.eval.num_visualizations = 4

  if arg in (None, ""):
    return config
  if arg == "synthetic":
    return _synthetic(config)
  if arg == "cubeformer":
    config.model.kind = "cubeformer"
    return config
  raise ValueError(f"unknown config variant {arg!r}; expected synthetic or cubeformer")


def _synthetic(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """CPU-sized variant on the embedded synthetic dataset (no download)."""
  config.batch_size = 8
  config.total_steps = 300
  config.ckpt_steps = 100
  config.log_train_steps = 10
  config.data.name = "omninocs/synthetic"
  config.data.train_split = "train"
  config.data.eval_split = "val"
  config.input.image_size = 224
  config.input.max_instances = 6
  config.input.shuffle_buffer = 256
  config.model.backbone.variant = "vits14"
  config.model.dpt.width = 64
  config.model.nocs_head.num_blocks = 2
  config.model.nocs_head.width = 64
  config.model.nocs_head.num_heads = 4
  config.model.size_head.num_blocks = 1
  config.model.size_head.width = 64
  config.model.size_head.num_heads = 4
  config.model.pnp_head.width = 32
  config.model.dropout = 0.0
  config.optim.learning_rate = 3e-4
  config.optim.warmup_steps = 20
  config.eval.split = "val"
  config.eval.batch_size = 8
  config.eval.every_steps = 300
  return config
