"""NOCSformer on OmniNOCS: the whole experiment in one config.

`get_config()` is the paper recipe (DINOv2 B/14 at 896x896, batch 128 over 16
devices, 200k steps, Adam 1e-4). Variants, selected as
`--config=configs/omninocs.py:ARG`:

  synthetic   CPU-sized end-to-end run on the embedded synthetic scenes
              (a small ViT trained from scratch, small heads, 1000 steps of batch 4).
  synthetic_sparse  `synthetic` trained on LiDAR-sparse NOCS, scored on dense val.
  synthetic_long  `synthetic` trained 7000 steps, a checkpoint every 500 with the oracle
              attribution: what the method reaches with compute (README "Reference
              run"; score it with --mode=eval alongside).
  cubeformer  the paper's Cubeformer baseline (direct box regression).
  tiny        `synthetic` shrunk to a 56 px input and 16-wide layers: the
              same code paths in about a second per step (tests).

`VARIANTS` at the end of this file lists them; configs/README.md holds the
measurements behind the values. Override any field on the command line:
`--config.total_steps=6`.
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
  config.data.train_split = "train"  # The eval split is config.eval.split.
  # SPEC §2: "diagonal" | "per_axis", or "auto": what the TFDS build measured in the maps.
  config.data.nocs_normalization = "auto"
  # How the maps sit on the image grid, "block" | "subsample" (geometry.cameras), or "auto":
  # what the TFDS build measured (the same at nocs_image_downscale 1).
  config.data.map_alignment = "auto"
  # Absent dataset: build it with `tfds build` (only `synthetic` needs no manual data).
  config.data.build_if_missing = True
  config.data.manual_dir = ml_collections.config_dict.placeholder(str)  # tfds --manual_dir.

  # -- Input pipeline ------------------------------------------------------
  config.input = ml_collections.ConfigDict()
  config.input.image_size = 896  # Model resolution (square, multiple of 14).
  config.input.max_instances = 16  # Per image; padded with valid = False.
  config.input.scale_range = (0.5, 1.5)  # Paper appendix C.1.
  config.input.photometric_jitter = False
  config.input.box_jitter = 0.0  # Fraction of box size; 0 disables.
  config.input.shuffle_buffer = 2_000
  config.input.prefetch = 2
  # tf.data autotuning. Off, map parallelism is one call per core (as fast on this 2-core
  # machine, bench/data_pipeline.py), and deleting an iterator does not wait up to a
  # minute for the autotuner's thread (TF 2.21; configs/README.md).
  config.input.autotune = False
  config.input.min_box_size = 1.0  # Pixels; narrower/shorter boxes after augmentation are dropped.
  config.input.nocs_resample = "bilinear"  # GT NOCS on the RoI grid: "bilinear" | "nearest".
  config.input.targets_impl = "tf"  # Per-object targets in "tf" ops (faster) | "numpy".

  # -- Model ---------------------------------------------------------------
  config.model = ml_collections.ConfigDict()
  config.model.kind = "nocsformer"  # "nocsformer" | "cubeformer".
  config.model.backbone = ml_collections.ConfigDict()
  config.model.backbone.variant = "vitb14"  # vits14 | vitb14 | vitl14 | vitg14.
  config.model.backbone.tap_blocks = (3, 6, 9, 12)
  config.model.backbone.init_from = ml_collections.config_dict.placeholder(str)
  # The paper freezes pretrained DINOv2 (stop_gradient, no optimizer state).
  # Without pretrained weights (the offline synthetic run) a frozen random
  # backbone is useless, so `synthetic` trains a small one.
  config.model.backbone.frozen = True
  # A frozen backbone without init_from is random DINOv2 features for the heads: refused
  # (config_checks.check_config) unless this names it as intended (test configs).
  config.model.backbone.allow_random_frozen = False
  # Architecture overrides of the variant (None = the variant's; for tiny test models).
  config.model.backbone.embed_dim = ml_collections.config_dict.placeholder(int)
  config.model.backbone.depth = ml_collections.config_dict.placeholder(int)
  config.model.backbone.num_heads = ml_collections.config_dict.placeholder(int)
  config.model.backbone.mlp_dim = ml_collections.config_dict.placeholder(int)
  # Initial LayerScale gamma: DINOv2's 1e-5 (pretrained weights replace it; from scratch
  # 1.0 trained no differently, configs/README.md).
  config.model.backbone.layer_scale_init = 1e-5
  # Pad the 1 + (H/14)(W/14) tokens to a multiple of this (0: off), masking the
  # padded keys: 4097 tokens at 896 px -> 4224 suits flash-attention kernels.
  config.model.backbone.pad_tokens_to = 0
  config.model.dpt = ml_collections.ConfigDict()
  config.model.dpt.width = 512
  config.model.dpt.readout = "project"  # ignore | add | project.
  config.model.dpt.tap_norm = False  # Backbone final LayerNorm on the taps (DinoV2.tap_norm).
  config.model.dpt.reassemble_widths = (96, 192, 384, 768)  # DPT ViT-B reassemble channels.
  config.model.roi_size = 28
  # Optional full-resolution conv branch concatenated to the RoI features
  # (models/image_skip.py; not in the paper: 0 = off).
  config.model.image_skip = ml_collections.ConfigDict()
  config.model.image_skip.width = 0
  config.model.image_skip.num_convs = 2
  config.model.image_skip.mode = "image"  # image (convs, then RoIAlign) | roi (RoIAlign, then convs).
  config.model.roi_sampling_ratio = 2
  # In training the heads process `keep` RoIs of every `group` consecutive frames (valid
  # boxes first, a random subset of a crowded group; nocsformer.select_train_rois): the
  # padding slots cost head work for nothing. 0: every slot (the paper).
  config.model.train_rois = ml_collections.ConfigDict({"group": 0, "keep": 0})
  # Append the box's aspect ratio, angular size and cell rays to the RoI
  # features (trunk.box_geometry_channels; not in the paper: False).
  config.model.box_geometry = False
  config.model.nocs_head = ml_collections.ConfigDict()
  config.model.nocs_head.kind = "transformer"  # transformer | maskrcnn | hourglass.
  config.model.nocs_head.num_blocks = 10
  config.model.nocs_head.width = 512
  config.model.nocs_head.num_heads = 8
  config.model.nocs_head.num_bins = 50  # 0 = continuous regression (ablation).
  config.model.nocs_head.hourglass_depth = 2  # Stride-2 levels of the "hourglass" kind.
  # > 0: a training-only category classifier on the NOCS head's features
  # (heads.NOCSHead; loss.w_category). 0 = none, as in the paper.
  config.model.nocs_head.num_categories = 0
  config.model.size_head = ml_collections.ConfigDict()
  config.model.size_head.num_blocks = 2
  config.model.size_head.width = 512
  config.model.size_head.num_heads = 8
  # Bins of log metres (the paper gives no range): 6.7 mm .. 55 m, 0.094 wide (~10 %); the
  # prediction is a weighted bin centre, so a phone's thickness and a tram must be inside.
  config.model.size_head.num_bins = 96
  config.model.size_head.log_size_range = (-5.0, 4.0)
  # > 0: a training-only category classifier on the size head's pooled token
  # (heads.SizeHead; loss.w_category). 0 = none, as in the paper.
  config.model.size_head.num_categories = 0
  config.model.pnp_head = ml_collections.ConfigDict()
  config.model.pnp_head.width = 128
  config.model.pnp_head.num_convs = 3
  config.model.pnp_head.mlp_dims = (1024, 256)  # FC widths after the convs (GDR-Net Patch-PnP).
  config.model.pnp_head.stop_gradient = False  # True: PnP losses do not reach the NOCS head.
  config.model.cube_head = ml_collections.ConfigDict()  # Cubeformer only (paper: unspecified).
  config.model.cube_head.num_blocks = 4
  config.model.cube_head.width = 512
  config.model.cube_head.num_heads = 8
  config.model.localization = ml_collections.ConfigDict()  # Closed-form depth (paper §4.2).
  config.model.localization.mask_threshold = 0.5  # Cells with sigmoid(mask) above it are used.
  config.model.localization.min_points = 4  # Fewer cells -> pose_valid False (+ fallback depth).
  # Whether the solved depth's gradient (only loss.w_solved_depth has one) reaches the size.
  # Off, `synthetic` got better sizes and a worse AP@25 (configs/README.md): kept on.
  config.model.localization.size_gradient = True
  # Whether that gradient reaches the rotation and centroid (the PnP head). From scratch,
  # off, the rotation term leaves its plateau at ~100-150 steps instead of ~200-1000
  # (`synthetic`, configs/README.md): early on the gradient through a solve on poor NOCS
  # outweighs the rotation's own 0.1-weighted term.
  config.model.localization.pose_gradient = True
  config.model.mlp_ratio = 4.0  # MLP hidden / width in every head transformer block.
  # NOCS normalisation used to scale NOCS by size; follows config.data (a reference).
  config.model.nocs_normalization = config.data.get_ref("nocs_normalization")
  config.model.dropout = 0.2
  # Compute dtype: "auto" = bfloat16 on GPU/TPU, float32 on CPU (models.trunk.compute_dtype).
  config.model.dtype = "auto"
  # layers.dot_product_attention: None = einsum on CPU, jax's pick elsewhere;
  # "einsum" | "xla" | "cudnn" (flash attention on NVIDIA GPUs).
  config.model.attention_impl = ml_collections.config_dict.placeholder(str)
  # Recompute the heads' block activations in the backward pass, so the paper's 8 images per
  # device fit an 80 GB GPU or a 32 GiB TPU v4 chip (+8 % FLOPs).
  config.model.remat = True

  # -- Losses (paper §4.3 total = weighted sum) ------------------------------
  config.loss = ml_collections.ConfigDict()
  config.loss.w_mask = 1.0
  config.loss.w_nocs = 1.0
  config.loss.w_nocs_l1 = 1.0  # L_nocs = CE + w_nocs_l1 * L1 (paper: the plain sum).
  config.loss.w_category = 0.0  # CE of the auxiliary category classifier (if any).
  # Reprojection (appendix C.3, no weight given) in input pixels: its gradient grows with the
  # resolution, so the weight goes as 1 / image_size (0.1 at 168 px, here 0.1 * 168 / 896).
  config.loss.w_ss = 0.02
  config.loss.ss_robust_px = 0.0  # Pseudo-Huber scale (px); 0 = the paper's plain distance.
  # Symmetric objects (paper §6's open problem): the NOCS term takes, per instance, the
  # lowest loss over the turns about +Z that map the GT category onto itself, and the
  # rotation / reprojection terms use that turn (losses.symmetric_nocs_loss).
  config.loss.symmetry = False  # The paper's recipe has none; `synthetic` turns it on.
  config.loss.symmetry_turns = 12  # Even; candidates of a "z" class (k * 30 degrees).
  config.loss.w_size = 1.0
  # The size head's L1 term: "relative" |s - s_gt| / s_gt (paper) or "log" |log s - log s_gt|.
  config.loss.size_l1 = "relative"
  config.loss.w_pnp = 1.0
  config.loss.w_depth = 1.0  # Cubeformer only: L1 on log depth.
  # L1 on the log of NOCSformer's closed-form depth (losses.solved_depth_loss): makes the
  # NOCS spread and the size agree on the depth they compose into. Not in the paper: 0.
  config.loss.w_solved_depth = 0.0

  # -- Optimizer (paper appendix C.4) ----------------------------------------
  config.optim = ml_collections.ConfigDict()
  config.optim.learning_rate = 1e-4
  # Adam moment decays (the paper gives none: optax/PyTorch defaults).
  config.optim.adam_b1 = 0.9
  config.optim.adam_b2 = 0.999
  config.optim.warmup_steps = 1_000
  # After the warmup (optim.learning_rate_schedule): the paper names no decay.
  config.optim.decay = "none"  # none | cosine | linear (to the fraction below at total_steps).
  config.optim.final_learning_rate_fraction = 0.0
  config.optim.conv_weight_decay = 1e-6
  config.optim.dense_weight_decay = 1e-4
  # "decoupled" (AdamW) | "l2" (on the gradient, before Adam). The paper says neither; L2
  # through Adam would pull every small-gradient weight to 0 at up to lr per step (optim.py).
  config.optim.weight_decay_mode = "decoupled"
  config.optim.grad_clip_norm = 10.0
  # Regex over '/'-joined param paths: these params get no update and no Adam
  # state (the frozen DINOv2 backbone, SPEC §6).
  config.optim.frozen_params = r"^backbone(/|$)"

  # -- Sharding ------------------------------------------------------------
  config.mesh = [("data", -1)]
  config.partition_rules = []  # [(regex over param path, PartitionSpec tuple)].
  config.multihost = False

  # -- Evaluation ----------------------------------------------------------
  config.eval = ml_collections.ConfigDict()
  config.eval.split = "val"
  config.eval.batch_size = 16
  # Boxes per eval image; 0: the largest frame of the split, so every GT box is predicted
  # and scored (training samples config.input.max_instances of a crowded frame).
  config.eval.max_instances = 0
  config.eval.write_predictions = False
  config.eval.num_visualizations = 4
  # Oracle attribution (evaluators/attribution.py): the metrics again with each
  # composed quantity (NOCS, mask, size, rotation, centroid, depth), then all, taken
  # from the ground truth; eval_<step>.json "attribution".
  config.eval.attribution = False
  # A named paper protocol (evaluation/protocols.py); None: every category.
  config.eval.protocol = ml_collections.config_dict.placeholder(str)
  # Also score the non-learned baselines (models/baselines.py): two given the GT category,
  # one class-agnostic; eval_<step>.json "baselines".
  config.eval.baselines = True
  config.eval.baseline_frames = 512  # Training frames the baseline statistics use.
  config.eval.poll_secs = 10.0  # --mode=eval: how often to look for checkpoints,
  config.eval.timeout_secs = 3600.0  # and how long to wait for a new one.

  if arg in (None, ""):
    return config
  if arg not in VARIANTS:
    names = list(VARIANTS)
    raise ValueError(f"unknown config variant {arg!r}; expected {', '.join(names[:-1])} or "
                     f"{names[-1]}")
  return VARIANTS[arg](config)


def _synthetic(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """CPU-sized variant on the embedded synthetic dataset (no download).

  No pretrained weights exist offline and a frozen *random* DINOv2 gives features the
  heads cannot use, so this variant trains a small ViT (4 blocks, width 192, the DINOv2
  code path) with everything else. The measurements behind the values below are in
  configs/README.md.
  """
  # Sized to the main job's 15 min on the slow days (build included). At that budget twice
  # the updates of half the batch beat batch 8 (500 steps) on every 3D metric.
  config.batch_size = 4
  config.total_steps = 1000
  config.ckpt_steps = 200
  config.log_train_steps = 10
  # The version pins the build (1.4.0: symmetric objects' labels turned by a random
  # symmetry, as real annotations are); input_pipeline.ensure_dataset builds it if absent.
  config.data.name = "omninocs/synthetic:1.4.0"
  config.data.train_split = "train"
  # 11 x 11 patches; DPT features 88 x 88. 168 px (12 x 12) scored the same over two seeds on
  # two CPUs at a ~15 % dearer step: the slow days' 15 minutes took this (configs/README.md).
  config.input.image_size = 154
  config.input.max_instances = 6
  config.input.shuffle_buffer = 256
  m = config.model
  m.backbone.variant = "vits14"
  m.backbone.embed_dim, m.backbone.depth, m.backbone.num_heads, m.backbone.mlp_dim = 192, 4, 3, 768
  m.backbone.tap_blocks = (1, 2, 3, 4)
  m.backbone.frozen = False
  m.remat = False  # Small activations here; keeps the README's figures bit for bit.
  m.dpt.width = 32
  m.dpt.reassemble_widths = (32, 32, 64, 64)
  m.roi_size = 7  # NOCS grid 14 x 14 (median box 35 x 43 px at the 154 px input).
  # Boxes of about three patches: the heads also read the image at their output grid.
  m.image_skip.mode, m.image_skip.width, m.image_skip.num_convs = "roi", 32, 3
  # RoIAlign hides a box's aspect ratio and angular size (cues to category, proportions).
  m.box_geometry = True
  for head in (m.nocs_head, m.size_head, m.cube_head):
    head.width, head.num_heads, head.num_blocks = 64, 4, 1
  # NOCS and mask profit from a larger NOCS head; a larger size head did not beyond the spread.
  m.nocs_head.width, m.nocs_head.num_blocks = 128, 3
  m.pnp_head.width = 32
  m.pnp_head.mlp_dims = (128, 64)
  m.dropout = 0.0
  # From scratch in a few hundred steps: a larger step, and a shorter Adam second-moment
  # memory so the large gradients of the first steps stop damping the updates.
  config.optim.learning_rate = 2e-3
  config.optim.warmup_steps = 20
  config.optim.adam_b2 = 0.99
  config.optim.decay = "cosine"  # Anneal over the short run (the paper's 200k steps have none).
  # The size and PnP terms are 10x the mask / NOCS terms and held those on a plateau.
  config.loss.w_size = 0.1
  config.loss.w_pnp = 0.1
  # The paper's relative L1 caps an under-estimate's cost at 1 and pulls sizes low.
  config.loss.size_l1 = "log"
  config.loss.w_mask = 3.0  # The mask L2 is the smallest term; at 1 it gets little of the trunk.
  config.loss.w_nocs_l1 = 3.0  # The metric is the L1 error, but the CE term outweighs it.
  config.loss.w_ss = 0.1  # ~1/4 of the NOCS term's gradient on the NOCS head at 168 px (~8 %
  # less at 154: the gradient grows with the resolution; the 154 px runs kept 0.1).
  config.loss.symmetry = True  # 1.4.0 labels symmetric objects with an arbitrary heading.
  # The depth, not a head, limits the 3D boxes (the attribution); this term is on it: in
  # half the compute, the AP@25 of 1150 steps of batch 8 without it (at a cost in sizes).
  config.loss.w_solved_depth = 1.0
  m.localization.pose_gradient = False  # An early, reliable rotation: the better 3D boxes.
  config.eval.split = "val"
  config.eval.batch_size = 8
  # The baselines' statistics from the whole training split: the bar as high as it gets.
  config.eval.baseline_frames = 2000
  return config


def _synthetic_sparse(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`synthetic` trained on LiDAR-sparse NOCS (the same scenes), scored on dense val.

  The KITTI / nuScenes / Waymo case: NOCS ground truth on a few % of an object's
  pixels, masks dense. What the reprojection loss is for (README "Sparse NOCS").
  """
  config.data.name = "omninocs/synthetic_sparse:1.4.0"
  return config


def _synthetic_long(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`synthetic`'s model and recipe with 14x the steps: the curve of what compute buys.

  The same model, so the difference to the main job is the budget alone. The cosine
  schedule spans the whole run; every checkpoint is kept and scored (with the oracle
  attribution) by a separate `--mode=eval` process.
  """
  config.batch_size = 8  # The reference run's batch (the main job's halves it for time).
  config.total_steps = 7000  # 2.1-2.6 h at the slow days' 0.75-0.94 steps/s.
  config.ckpt_steps = 500
  config.keep_checkpoints = 15  # All of them: the eval process may fall behind.
  config.log_train_steps = 50
  config.eval.attribution = True
  config.eval.timeout_secs = 7200.0  # The eval process may start before training compiles.
  return config


def _tiny(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`synthetic` at test size: 56 px input, 4-block 16-wide backbone, 16-wide heads."""
  config.batch_size = 2
  config.total_steps = 4
  config.ckpt_steps = 2
  config.log_train_steps = 1
  config.input.image_size = 56
  config.input.max_instances = 4
  config.input.shuffle_buffer = 16
  # Explicit, so model tests run without a prepared dataset to resolve "auto"
  # from; runs on the (synthetic, diagonal) tiny data check it against the record.
  config.data.nocs_normalization = "diagonal"
  config.data.map_alignment = "block"
  m = config.model
  m.backbone.embed_dim, m.backbone.depth, m.backbone.num_heads, m.backbone.mlp_dim = 16, 4, 2, 32
  m.backbone.tap_blocks = (1, 2, 3, 4)
  m.backbone.frozen = True  # The paper's path (no backbone gradient or Adam state).
  # Tests run that path on a random tiny backbone (no weights offline), on purpose.
  m.backbone.allow_random_frozen = True
  m.dpt.width, m.dpt.reassemble_widths = 16, (8, 8, 16, 16)
  m.roi_size = 7  # NOCS grid 14 x 14.
  m.image_skip.width = 4
  for head in (m.nocs_head, m.size_head, m.cube_head):
    head.width, head.num_heads, head.num_blocks = 16, 2, 1
  m.nocs_head.num_bins = 5
  m.size_head.num_bins = 7
  m.pnp_head.width, m.pnp_head.mlp_dims = 8, (16,)
  m.localization.min_points = 1
  config.eval.batch_size = 2
  config.eval.baseline_frames = 16
  config.eval.num_visualizations = 1
  config.eval.poll_secs = 0.5
  config.eval.timeout_secs = 300.0
  return config


def _cubeformer(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """The paper's Cubeformer baseline (direct box regression), otherwise the paper recipe."""
  config.model.kind = "cubeformer"
  return config


# `--config=configs/omninocs.py:NAME`: each variant is a function of the paper config.
VARIANTS = {
    "synthetic": _synthetic,
    "synthetic_sparse": lambda config: _synthetic_sparse(_synthetic(config)),
    "synthetic_long": lambda config: _synthetic_long(_synthetic(config)),
    "cubeformer": _cubeformer,
    "tiny": lambda config: _tiny(_synthetic(config)),
}
