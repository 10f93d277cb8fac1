"""NOCSformer on OmniNOCS: the whole experiment in one config.

`get_config()` is the paper recipe (DINOv2 B/14 at 896x896, batch 128 over 16
devices, 200k steps, Adam 1e-4). Variants, selected as
`--config=configs/omninocs.py:ARG`:

  synthetic   CPU-sized end-to-end run on the embedded synthetic scenes
              (a small ViT trained from scratch, small heads, 2000 steps of batch 4).
  synthetic_sparse  `synthetic` trained on LiDAR-sparse NOCS, scored on dense val.
  synthetic_long  `synthetic` trained 7000 steps, a checkpoint every 500 scored with the
              oracle attribution (run --mode=eval alongside).
  cubeformer  the paper's Cubeformer baseline (direct box regression).
  ablation_hourglass  the paper's Table 6: an hourglass conv NOCS head.
  ablation_maskrcnn   the paper's Table 6: the Mask R-CNN conv NOCS head.
  ablation_regression the paper's Table 6: continuous NOCS regression instead of bins.
  tiny        `synthetic` shrunk to a 56 px input and 16-wide layers: the
              same code paths in about a second per step (tests).

`VARIANTS` at the end of this file lists them. Override any field on the command
line: `--config.total_steps=6`.
"""

import ml_collections


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  """Returns the paper configuration, or the variant named by `arg`."""
  config = ml_collections.ConfigDict()
  config.seed = 0  # Seeds the init, dropout and every draw of the input pipeline.

  # -- Durations (global batch; steps count optimizer updates). ------------
  config.batch_size = 128  # Paper appendix C.4: 8 images on each of 16 devices.
  config.total_steps = 200_000  # Paper appendix C.4.
  config.ckpt_steps = 5_000  # A checkpoint (and the eval loop's next step) every this many.
  config.log_train_steps = 50  # Mean train metrics over this many steps to metrics.jsonl.
  config.keep_checkpoints = 3  # The newest checkpoints kept; older ones are deleted.

  # -- Data ---------------------------------------------------------------
  config.data = ml_collections.ConfigDict()
  # Paper §5: every subset but NOCS-Real275, held out for the zero-shot protocol nocs_real275.
  config.data.name = "omninocs/all_but_nocsreal275"  # TFDS name/config.
  config.data.data_dir = ml_collections.config_dict.placeholder(str)  # None: TFDS's default.
  config.data.train_split = "train"  # The eval split is config.eval.split.
  # SPEC §2 "diagonal" | "per_axis", or "auto": each subset's, as the build measured it.
  config.data.nocs_normalization = "auto"
  # How the maps sit on the image grid, "block" | "subsample" (geometry.cameras), or "auto":
  # each subset's, as the TFDS build measured it (the same at nocs_image_downscale 1).
  config.data.map_alignment = "auto"
  # Named subsets' conventions ("waymo:per_axis,nocsreal275:diagonal:block"); the others
  # take the two fields above. A run lists every subset here (data.conventions).
  config.data.subset_conventions = ""
  # Absent dataset: build it with `tfds build` (only `synthetic` needs no manual data).
  config.data.build_if_missing = True
  config.data.manual_dir = ml_collections.config_dict.placeholder(str)  # tfds --manual_dir.

  # -- Input pipeline ------------------------------------------------------
  config.input = ml_collections.ConfigDict()
  config.input.image_size = 896  # Paper appendix C.2 (square, a multiple of the 14 px patch).
  config.input.max_instances = 16  # Boxes per training image; padded with box_valid False.
  config.input.scale_range = (0.5, 1.5)  # Paper appendix C.1: random resize, intrinsics follow.
  config.input.shuffle_buffer = 2_000  # Examples; each epoch reshuffled with its own seed.

  # -- Model ---------------------------------------------------------------
  config.model = ml_collections.ConfigDict()
  config.model.kind = "nocsformer"  # "nocsformer" | "cubeformer" (models.registry).
  config.model.backbone = ml_collections.ConfigDict()
  # Paper appendix C.2: DINOv2 B/14 (vits14 | vitl14 | vitg14; models.vit.VIT_VARIANTS), a
  # from-scratch size of vit.SCRATCH_VARIANTS, or "custom": the architecture init_from records.
  config.model.backbone.variant = "vitb14"
  config.model.backbone.tap_blocks = (3, 6, 9, 12)  # Paper appendix C.2: every third block.
  # A converted DINOv2 directory (tools.convert_dinov2). A frozen backbone without one gives the
  # heads random features: refused (config_checks) unless this says "random" (test configs).
  config.model.backbone.init_from = ml_collections.config_dict.placeholder(str)
  config.model.backbone.frozen = True  # Paper §4.1 (`synthetic`, with no weights, trains its ViT).
  config.model.dpt = ml_collections.ConfigDict()
  config.model.dpt.width = 512  # Paper appendix C.2: DPT features of dimension 512 at 8x.
  config.model.dpt.reassemble_widths = (96, 192, 384, 768)  # DPT's ViT-B reassemble channels.
  config.model.roi_size = 28  # Paper §4.1: RoIAlign into 28 x 28 (NOCS maps 56 x 56).
  # Conv branch on each box's pixels beside the RoI features (models/image_skip.py), for
  # backbones trained from scratch whose patches are coarser than the objects.
  config.model.image_skip = ml_collections.ConfigDict()
  config.model.image_skip.width = 0  # Channels per conv; 0: no branch (the paper).
  # The box's aspect ratio, angular size and cell rays as RoI channels (RoIAlign hides them).
  config.model.box_geometry = False
  # Attention heads of every transformer head (NOCS, size, Cubeformer's cube): 64 wide at 512.
  config.model.head_attention_heads = 8
  # The NOCS head; Cubeformer's cube head, which replaces it (the paper's Table 4), takes its sizes.
  config.model.nocs_head = ml_collections.ConfigDict()
  config.model.nocs_head.kind = "transformer"  # Paper §4.1 (maskrcnn | hourglass: Table 6).
  config.model.nocs_head.num_blocks = 10  # Paper §4.1: 10 self-attention blocks.
  config.model.nocs_head.width = 512  # The paper gives none: the DPT width it reads.
  config.model.nocs_head.num_bins = 50  # Paper §5.4: 50 bins; 0 = continuous regression.
  config.model.size_head = ml_collections.ConfigDict()
  config.model.size_head.num_blocks = 2  # The paper gives none: a few blocks on a pooled token.
  config.model.size_head.width = 512
  # Log-metre bins, 6.7 mm .. 55 m, 0.094 (~10 %) wide: a phone's thickness and a tram inside.
  config.model.size_head.num_bins = 96
  config.model.size_head.log_size_range = (-5.0, 4.0)
  config.model.pnp_head = ml_collections.ConfigDict()
  config.model.pnp_head.width = 128  # GDR-Net's Patch-PnP conv width.
  config.model.pnp_head.mlp_dims = (1024, 256)  # FC widths after the convs (GDR-Net Patch-PnP).
  config.model.localization = ml_collections.ConfigDict()  # Closed-form depth (paper §4.2).
  config.model.localization.mask_threshold = 0.5  # Cells with sigmoid(mask) above it are used.
  config.model.localization.min_points = 4  # Fewer cells -> pose_valid False (+ fallback depth).
  # Whether the solved depth's gradient (loss.w_solved_depth) reaches the PnP head's pose.
  config.model.localization.pose_gradient = True
  config.model.dropout = 0.2  # Paper appendix C.4: 20 % in the MLPs.
  # Compute dtype: "auto" = bfloat16 on GPU/TPU, float32 on CPU (models.trunk.compute_dtype).
  config.model.dtype = "auto"
  # layers.dot_product_attention: None (einsum on CPU, jax's pick elsewhere) | einsum | xla | cudnn.
  config.model.attention_impl = ml_collections.config_dict.placeholder(str)
  # Recompute block activations in the backward pass: 8 images per 80 GB GPU (+8 % FLOPs).
  config.model.remat = True

  # -- Losses (paper §4.3: total = weighted sum) -----------------------------
  config.loss = ml_collections.ConfigDict()
  config.loss.w_mask = 1.0  # The paper gives no weights: 1 each.
  config.loss.w_nocs = 1.0
  config.loss.w_nocs_l1 = 1.0  # L_nocs = CE + w_nocs_l1 * L1 (paper: the plain sum).
  # Reprojection (appendix C.3), in input pixels: weight ~ 1 / image_size (0.1 at 168 px).
  config.loss.w_ss = 0.02
  # Symmetric objects: the NOCS, rotation and reprojection terms take the best turn about +Z.
  config.loss.symmetry = False
  config.loss.w_size = 1.0
  # The size head's L1 term: "relative" |s - s_gt| / s_gt (paper) or "log" |log s - log s_gt|.
  config.loss.size_l1 = "relative"
  config.loss.w_pnp = 1.0  # L_rot + L_centroid (Cubeformer: + L1 on log depth).
  # L1 on the log of the closed-form depth (losses.solved_depth_loss). Not in the paper: 0.
  config.loss.w_solved_depth = 0.0

  # -- Optimizer (paper appendix C.4; Adam b1 0.9, decoupled weight decay: optim.py) ----
  config.optim = ml_collections.ConfigDict()
  config.optim.learning_rate = 1e-4  # Paper appendix C.4.
  config.optim.adam_b2 = 0.999  # The paper gives none: optax's and PyTorch's default.
  config.optim.warmup_steps = 1_000  # Paper appendix C.4: linear warmup.
  config.optim.decay = "none"  # After the warmup: none (paper) | cosine | linear, to 0 at the end.
  config.optim.conv_weight_decay = 1e-6  # Paper appendix C.4.
  config.optim.dense_weight_decay = 1e-4  # Paper appendix C.4: the MLP (dense) layers.
  config.optim.grad_clip_norm = 10.0  # Paper appendix C.4: global norm of the trainable grads.

  # -- Sharding ------------------------------------------------------------
  config.mesh = [("data", -1)]  # (axis, size) pairs; -1: every device on the data axis.
  config.partition_rules = []  # [(regex over param path, PartitionSpec tuple)].
  config.multihost = False  # jax.distributed.initialize() first (one process per host).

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
  code path) with everything else.
  """
  # CPU-sized: at equal compute, more updates of a smaller batch score better. 2000 steps:
  # the shortest run that beats every baseline it prints on NOCS mAE_sym, mask IoU, AP@25 and
  # mATE (1500 passes the mask IoU by less than seeds differ; configs/README.md).
  config.batch_size = 4
  config.total_steps = 2000
  config.ckpt_steps = 200
  config.log_train_steps = 10
  # The version pins the build (symmetric objects' labels turned by a random symmetry).
  config.data.name = "omninocs/synthetic:1.5.0"
  config.input.image_size = 154  # 11 x 11 patches: 168 px scores the same at a dearer step.
  config.input.max_instances = 6
  config.input.shuffle_buffer = 256
  m = config.model
  m.backbone.variant = "vit4x192"
  m.backbone.tap_blocks = (1, 2, 3, 4)
  m.backbone.frozen = False
  m.remat = False  # The activations of this size fit; recomputing them would cost time.
  m.dpt.width = 32
  m.dpt.reassemble_widths = (32, 32, 64, 64)
  m.roi_size = 7  # NOCS grid 14 x 14 (median box 35 x 43 px at the 154 px input).
  # Boxes of about three patches: the heads also read each box's pixels at their output grid.
  m.image_skip.width = 32
  # RoIAlign hides a box's aspect ratio and angular size (cues to category, proportions).
  m.box_geometry = True
  m.head_attention_heads = 4
  m.size_head.width, m.size_head.num_blocks = 64, 1
  # NOCS and mask profit from a larger NOCS head; a larger size head did not beyond the spread.
  m.nocs_head.width, m.nocs_head.num_blocks = 128, 3
  m.pnp_head.width = 32
  m.pnp_head.mlp_dims = (128, 64)
  m.dropout = 0.0
  config.optim.learning_rate = 2e-3  # From scratch in a few hundred steps: a larger step.
  config.optim.warmup_steps = 20
  config.optim.adam_b2 = 0.99  # A shorter memory: the first steps' large gradients stop damping.
  config.optim.decay = "cosine"  # Anneal over the short run (the paper's 200k steps have none).
  # The size and PnP terms are 10x the mask / NOCS terms and held those on a plateau.
  config.loss.w_size = 0.1
  config.loss.w_pnp = 0.1
  # The paper's relative L1 caps an under-estimate's cost at 1 and pulls sizes low.
  config.loss.size_l1 = "log"
  config.loss.w_mask = 3.0  # The mask L2 is the smallest term; at 1 it gets little of the trunk.
  config.loss.w_nocs_l1 = 3.0  # The metric is the L1 error, but the CE term outweighs it.
  config.loss.w_ss = 0.1  # ~1/4 of the NOCS term's gradient on the NOCS head at this size.
  config.loss.symmetry = True  # The data labels symmetric objects with an arbitrary heading.
  # The depth, not a head, limits the 3D boxes (the oracle attribution): this term trains it.
  config.loss.w_solved_depth = 1.0
  # From scratch, the gradient through a solve on poor NOCS outweighs the rotation's own term.
  m.localization.pose_gradient = False
  config.eval.split = "val"
  config.eval.batch_size = 8
  # The baselines' statistics from the whole training split: the bar as high as it gets.
  config.eval.baseline_frames = 2000
  return config


def _synthetic_sparse(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`synthetic` trained on LiDAR-sparse NOCS (the same scenes), scored on dense val.

  The KITTI / nuScenes / Waymo case: NOCS ground truth on a few % of an object's
  pixels, masks dense. What the reprojection loss is for.
  """
  config.data.name = "omninocs/synthetic_sparse:1.5.0"
  return config


def _synthetic_long(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`synthetic`'s model and recipe at 7x the images seen: the curve of what compute buys.

  The same model, so the difference to the main job is the budget alone. The cosine
  schedule spans the whole run; every checkpoint is kept and scored (with the oracle
  attribution) by a separate `--mode=eval` process.
  """
  config.batch_size = 8
  config.total_steps = 7000
  config.ckpt_steps = 500
  config.keep_checkpoints = 15  # All of them: the eval process may fall behind.
  config.log_train_steps = 50
  config.eval.attribution = True
  config.eval.timeout_secs = 7200.0  # The eval process may start before training compiles.
  return config


def tiny_sizes(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`config` at test size: 56 px input, 4-block 16-wide backbone, 16-wide heads, batch 2.

  Shrinks sizes only; the architecture choices (head kinds, regression or bins, switches)
  stay, so any variant's code path runs in seconds (tests/configs builds each one).
  """
  config.batch_size = 2
  config.input.image_size = 56
  config.input.max_instances = 4
  config.input.shuffle_buffer = 16
  m = config.model
  m.backbone.variant = "vit4x16"
  m.backbone.tap_blocks = (1, 2, 3, 4)
  m.dpt.width, m.dpt.reassemble_widths = 16, (8, 8, 16, 16)
  m.roi_size = 7  # NOCS grid 14 x 14.
  if m.image_skip.width:
    m.image_skip.width = 4
  m.head_attention_heads = 2
  for head in (m.nocs_head, m.size_head):
    head.width, head.num_blocks = 16, 1
  m.nocs_head.num_bins = min(m.nocs_head.num_bins, 5)  # 0 (regression) stays 0.
  m.size_head.num_bins = 7
  m.pnp_head.width, m.pnp_head.mlp_dims = 8, (16,)
  m.localization.min_points = 1
  return config


def _tiny(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`synthetic` at test size (`tiny_sizes`), a few steps, on the paper's frozen backbone."""
  tiny_sizes(config)
  config.total_steps = 4
  config.ckpt_steps = 2
  config.log_train_steps = 1
  # Explicit, so model tests run without a prepared dataset to resolve "auto"
  # from; runs on the (synthetic, diagonal) tiny data check it against the record.
  config.data.nocs_normalization = "diagonal"
  config.data.map_alignment = "block"
  m = config.model
  m.backbone.frozen = True  # The paper's path (no backbone gradient or Adam state).
  # Tests run that path on a random tiny backbone (no weights offline), on purpose.
  m.backbone.init_from = "random"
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


def _ablation_hourglass(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """Paper Table 6: the hourglass conv NOCS head (Birodkar et al.) in place of the transformer."""
  config.model.nocs_head.kind = "hourglass"
  return config


def _ablation_maskrcnn(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """Paper Table 6: the Mask R-CNN conv NOCS head in place of the transformer."""
  config.model.nocs_head.kind = "maskrcnn"
  return config


def _ablation_regression(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """Paper Table 6 "w/o discretized prediction": NOCS regressed through a sigmoid, L1 only."""
  config.model.nocs_head.num_bins = 0
  return config


# `--config=configs/omninocs.py:NAME`: each variant is a function of the paper config.
VARIANTS = {
    "synthetic": _synthetic,
    "synthetic_sparse": lambda config: _synthetic_sparse(_synthetic(config)),
    "synthetic_long": lambda config: _synthetic_long(_synthetic(config)),
    "cubeformer": _cubeformer,
    "ablation_hourglass": _ablation_hourglass,
    "ablation_maskrcnn": _ablation_maskrcnn,
    "ablation_regression": _ablation_regression,
    "tiny": lambda config: _tiny(_synthetic(config)),
}
