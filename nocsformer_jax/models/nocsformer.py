"""NOCSformer (paper §4, appendix C): DINOv2 (frozen) -> DPT -> RoIAlign -> heads -> pose.

    images (B, H, W, 3) in [0, 1] --normalize_images--> DinoV2 (stop_gradient)
      -> 4 taps (B, H/14, W/14, C) + per-tap cls tokens
      -> DPT neck (B, 8H/14, 8W/14, dpt.width)
      -> RoIAlign of each box (aligned, roi_size x roi_size, roi_sampling_ratio)
      -> LayerNorm over channels (`roi_norm`, see `roi_features`)
         [+ optional full-resolution image branch, models/image_skip.py; off in the paper recipe]
         [+ optional box-geometry channels, `box_geometry_channels`; off in the paper recipe]
      -> NOCS head: mask logits + NOCS (B, R, S, S[, 3, bins]), S = 2 * roi_size
      -> size head: log-size bins + size (B, R, 3)
      -> learned PnP head on [NOCS, mask prob, normalised pixel coords]
         -> allocentric 6D rotation + centroid offset (box units)
      -> centroid_2d = box centre + offset * (box w, h); R_ego = R_ray R_allo
      -> closed-form depth along K^-1 [centroid_2d, 1] (models.localization)

No class-specific parameters. Params are float32; compute runs in
`config.dtype`. Parameter tree: `backbone` (DinoV2; converted weights go in
with `checkpointing.load_backbone_params`), `dpt`, `roi_norm`, `nocs_head`,
`size_head`, `pnp_head`.
Invalid boxes (`box_valid` False, or non-finite coordinates) are replaced by the
whole image before RoIAlign so that every output is finite; their
`pose_valid` is False.
"""

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.models import dpt as dpt_lib
from nocsformer_jax.models import heads
from nocsformer_jax.models import image_skip as image_skip_lib
from nocsformer_jax.models import localization
from nocsformer_jax.models import roi_align as roi_align_lib
from nocsformer_jax.models import vit

MODEL_KINDS = ("nocsformer", "cubeformer")


ACCELERATOR_BACKENDS = ("gpu", "cuda", "rocm", "tpu")


def compute_dtype(config) -> Any:
  """`config.dtype` ("auto" | "float32" | "bfloat16" | ...) as a jnp dtype.

  `"auto"`: bfloat16 where JAX runs on a GPU or TPU (half the activation memory,
  the accelerators' fast matmul path), float32 on CPU (where bf16 is emulated and
  the parity tests hold).
  """
  if config.dtype == "auto":
    return jnp.dtype(jnp.bfloat16 if jax.default_backend() in ACCELERATOR_BACKENDS
                     else jnp.float32)
  try:
    return jnp.dtype(config.dtype)
  except TypeError as e:
    raise ValueError(f"config.model.dtype {config.dtype!r} is not a dtype name") from e


def sanitize_boxes(boxes: jax.Array, box_valid: jax.Array, height: int, width: int) -> jax.Array:
  """Replaces invalid or non-finite boxes by the whole image `(0, 0, W, H)`. `(B, R, 4)`."""
  ok = box_valid & jnp.all(jnp.isfinite(boxes), axis=-1)
  whole = jnp.asarray([0.0, 0.0, width, height], boxes.dtype)
  return jnp.where(ok[..., None], boxes, whole)


def box_center_and_extent(boxes: jax.Array) -> tuple[jax.Array, jax.Array]:
  """`(..., 4)` -> centre `(..., 2)` and extent `(w, h)` `(..., 2)` (pixels)."""
  center = 0.5 * (boxes[..., :2] + boxes[..., 2:])
  return center, boxes[..., 2:] - boxes[..., :2]


def backbone_module(config, dtype: Any) -> vit.DinoV2:
  """The DINOv2 backbone `config` (= `config.model`) describes, named `backbone`."""
  return vit.DinoV2(variant=config.backbone.variant,
                    tap_blocks=tuple(config.backbone.tap_blocks),
                    tap_norm=bool(config.dpt.tap_norm), frozen=bool(config.backbone.frozen),
                    dtype=dtype,
                    embed_dim=config.backbone.embed_dim, depth=config.backbone.depth,
                    num_heads=config.backbone.num_heads, mlp_dim=config.backbone.mlp_dim,
                    layer_scale_init=config.backbone.layer_scale_init,
                    attention_impl=config.attention_impl,
                    pad_tokens_to=config.backbone.pad_tokens_to, remat=config.remat,
                    name="backbone")


def dpt_module(config, dtype: Any) -> dpt_lib.DPT:
  """The DPT neck, named `dpt`."""
  return dpt_lib.DPT(width=config.dpt.width, reassemble_widths=tuple(config.dpt.reassemble_widths),
                     readout=config.dpt.readout, dtype=dtype, name="dpt")


def image_skip_module(config, dtype: Any) -> image_skip_lib.ImageSkip | None:
  """The optional image branch, named `image_skip`; None when `image_skip.width` is 0."""
  if not config.image_skip.width:
    return None
  return image_skip_lib.ImageSkip(width=config.image_skip.width,
                                  num_convs=config.image_skip.num_convs,
                                  mode=config.image_skip.mode, dtype=dtype, name="image_skip")


def head_modules(config, dtype: Any) -> dict[str, nn.Module]:
  """`{"nocs_head", "size_head", "pnp_head"}` modules, named so."""
  nh, sh, ph = config.nocs_head, config.size_head, config.pnp_head
  return {
      "nocs_head": heads.NOCSHead(kind=nh.kind, width=nh.width, num_blocks=nh.num_blocks,
                                  num_heads=nh.num_heads, num_bins=nh.num_bins,
                                  mlp_ratio=config.mlp_ratio, dropout=config.dropout,
                                  hourglass_depth=nh.hourglass_depth, dtype=dtype,
                                  attention_impl=config.attention_impl, remat=config.remat,
                                  num_categories=nh.num_categories, name="nocs_head"),
      "size_head": heads.SizeHead(width=sh.width, num_blocks=sh.num_blocks,
                                  num_heads=sh.num_heads, num_bins=sh.num_bins,
                                  log_size_range=tuple(sh.log_size_range),
                                  mlp_ratio=config.mlp_ratio, dropout=config.dropout,
                                  dtype=dtype, attention_impl=config.attention_impl,
                                  remat=config.remat, num_categories=sh.num_categories,
                                  name="size_head"),
      "pnp_head": heads.PnPHead(width=ph.width, num_convs=ph.num_convs,
                                mlp_dims=tuple(ph.mlp_dims), dropout=config.dropout,
                                dtype=dtype, name="pnp_head"),
  }


BOX_GEOMETRY_CHANNELS = 5


def box_geometry_channels(boxes: jax.Array, intrinsics: jax.Array, size: int) -> jax.Array:
  """What RoIAlign discards about a box, as `(B, R, size, size, 5)` channels.

  RoIAlign warps every box to the same square grid, so the heads cannot see the
  box's aspect ratio or its angular size, which for a tight box are strong cues to
  the object's category and proportions (NOCS Z spans h / diag). Per cell: the
  normalised camera coordinates of its centre (`heads.normalized_grid_coordinates`)
  and, broadcast over the grid, `log(w / h)`, `log(w / fx)`, `log(h / fy)`.
  No class-specific information; the boxes are the model's input anyway.

  Args:
    boxes: `(B, R, 4)` x1, y1, x2, y2 in input pixels (sanitised; a zero extent is
      clamped to 1e-3 px so the logs stay finite).
    intrinsics: `(B, 4)` `[fx, fy, cx, cy]`.
    size: grid side (`roi_size`).
  """
  rays = heads.normalized_grid_coordinates(boxes, intrinsics, size)
  _, extent = box_center_and_extent(boxes)
  extent = jnp.maximum(extent, 1e-3)  # Degenerate boxes stay finite.
  focal = intrinsics[:, None, :2]
  scalars = jnp.stack([jnp.log(extent[..., 0] / extent[..., 1]),
                       jnp.log(extent[..., 0] / focal[..., 0]),
                       jnp.log(extent[..., 1] / focal[..., 1])], axis=-1)
  scalars = jnp.broadcast_to(scalars[:, :, None, None, :], rays.shape[:-1] + (3,))
  return jnp.concatenate([rays, scalars], axis=-1)


def roi_features(config, images: jax.Array, boxes: jax.Array, intrinsics: jax.Array,
                 dtype: Any) -> jax.Array:
  """Shared feature path (call inside a compact module): images in [0, 1] ->
  `(B, R, roi_size, roi_size, C)` layer-normalised RoI features, C = dpt.width
  (+ 4 * image_skip.width with the optional image branch, + BOX_GEOMETRY_CHANNELS
  with `box_geometry`). `boxes` `(B, R, 4)` sanitised, `intrinsics` `(B, 4)`.
  Creates the submodules `backbone`, `dpt`, `roi_norm` [, `image_skip`,
  `image_skip_norm`] in the calling module."""
  _, height, width, _ = images.shape
  if height % vit.PATCH_SIZE or width % vit.PATCH_SIZE:
    raise ValueError(f"image size {height}x{width} must be a multiple of {vit.PATCH_SIZE}")
  normalized = vit.normalize_images(images)
  feats = backbone_module(config, dtype)(normalized)
  fused = dpt_module(config, dtype)(feats["taps"], feats["tap_cls_tokens"])
  # Both axes scale by 8 / 14 (the neck output is exactly 8x the patch grid).
  spatial_scale = fused.shape[1] / height
  rois = roi_align_lib.roi_align(fused, boxes, config.roi_size, spatial_scale,
                                 int(config.roi_sampling_ratio), precision=None)
  # Why a LayerNorm here (the paper does not say how the heads read the neck):
  # the DPT neck has no normalisation and every head reads its input through
  # pre-norm blocks, so the heads are nearly invariant to the neck's scale while
  # the position embedding and block outputs are not. Adam then inflates the
  # neck multiplicatively (every kernel moves ~lr per step), the RoI tokens grow
  # by 1e4-1e5 within a few hundred steps and swamp the position embedding and
  # the residual branches: the heads collapse to one constant map (measured on
  # the synthetic run). Normalising the RoI features removes the scale
  # direction from the loss altogether.
  rois = nn.LayerNorm(epsilon=1e-6, dtype=dtype, name="roi_norm")(rois)
  skip_branch = image_skip_module(config, dtype)
  if skip_branch is not None:
    # Optional full-resolution branch (models/image_skip.py says why); its own
    # LayerNorm so neither part's scale can swamp the other's.
    skip = skip_branch(normalized, boxes, config.roi_size, int(config.roi_sampling_ratio))
    skip = nn.LayerNorm(epsilon=1e-6, dtype=dtype, name="image_skip_norm")(skip)
    rois = jnp.concatenate([rois, skip.astype(rois.dtype)], axis=-1)
  if config.box_geometry:
    geometry_channels = box_geometry_channels(boxes, intrinsics, config.roi_size)
    rois = jnp.concatenate([rois, geometry_channels.astype(rois.dtype)], axis=-1)
  return rois


class NOCSformer(nn.Module):
  """NOCSformer. `config` = `config.model` (a FrozenConfigDict; see `build_model`)."""
  config: Any

  @nn.compact
  def __call__(self, images: jax.Array, boxes: jax.Array, box_valid: jax.Array,
               intrinsics: jax.Array, train: bool = False) -> dict:
    """Predicts per box.

    Args:
      images: `(B, H, W, 3)` float in [0, 1]; H, W multiples of 14.
      boxes: `(B, R, 4)` x1, y1, x2, y2 in input pixels.
      box_valid: `(B, R)` bool.
      intrinsics: `(B, 4)` `[fx, fy, cx, cy]` of the input.
      train: enables dropout (needs a "dropout" rng).

    Returns:
      dict (float32; S = 2 * roi_size):
        mask_logits (B, R, S, S); nocs_logits (B, R, S, S, 3, num_bins) unless
        num_bins == 0; nocs (B, R, S, S, 3) in [0, 1];
        size_logits (B, R, 3, size_bins); log_size (B, R, 3); size (B, R, 3) m;
        rotation_6d_allo (B, R, 6); rotation_allo, rotation (B, R, 3, 3);
        centroid_offset (B, R, 2); centroid_2d (B, R, 2) px;
        depth (B, R); translation (B, R, 3); pose_valid (B, R) bool;
        category_logits (B, R, num_categories) when nocs_head.num_categories > 0;
        size_category_logits (B, R, num_categories) when size_head.num_categories > 0.
    """
    cfg = self.config
    dtype = compute_dtype(cfg)
    batch, height, width, _ = images.shape
    num_boxes = boxes.shape[1]
    boxes = sanitize_boxes(boxes.astype(jnp.float32), box_valid, height, width)
    intrinsics = intrinsics.astype(jnp.float32)
    rois = roi_features(cfg, images, boxes, intrinsics, dtype)
    s = cfg.roi_size
    rois = rois.reshape(batch * num_boxes, s, s, rois.shape[-1])
    unflat = lambda x: x.reshape(batch, num_boxes, *x.shape[1:])

    head = head_modules(cfg, dtype)
    nocs_out = head["nocs_head"](rois, train)
    size_out = head["size_head"](rois, train)
    out = {k: unflat(v) for k, v in {**nocs_out, **size_out}.items()}

    # Learned PnP on the NOCS head's output grid.
    grid = out["nocs"].shape[2]
    mask_prob = jax.nn.sigmoid(out["mask_logits"])
    coords = heads.normalized_grid_coordinates(boxes, intrinsics, grid)
    pnp_in = jnp.concatenate([out["nocs"], mask_prob[..., None]], axis=-1)
    if cfg.pnp_head.stop_gradient:
      pnp_in = jax.lax.stop_gradient(pnp_in)
    pnp_in = jnp.concatenate([pnp_in, coords], axis=-1).reshape(batch * num_boxes, grid, grid, 6)
    pnp_out = head["pnp_head"](pnp_in, train)
    out.update({k: unflat(v) for k, v in pnp_out.items()})
    out.update(decode_pose(out["rotation_6d_allo"], out["centroid_offset"], boxes, intrinsics))

    # Closed-form depth from the masked NOCS cells (mask binarised, no gradient
    # through the selection).
    weights = jax.lax.stop_gradient(
        (mask_prob > cfg.localization.mask_threshold).astype(jnp.float32))
    pixels = geometry.roi_grid_centers(boxes, grid)
    n = grid * grid
    loc = localization.solve_depth(
        out["nocs"].reshape(batch, num_boxes, n, 3), weights.reshape(batch, num_boxes, n),
        pixels.reshape(batch, num_boxes, n, 2), out["size"], out["rotation"],
        out["centroid_2d"], jnp.broadcast_to(intrinsics[:, None], (batch, num_boxes, 4)), boxes,
        normalization=cfg.nocs_normalization, min_points=cfg.localization.min_points)
    out["depth"] = loc["depth"]
    out["translation"] = loc["translation"]
    out["pose_valid"] = loc["pose_valid"] & box_valid
    return out


def decode_pose(rotation_6d_allo: jax.Array, centroid_offset: jax.Array, boxes: jax.Array,
                intrinsics: jax.Array) -> dict:
  """Allocentric 6D + centroid offset -> rotation_allo, centroid_2d, rotation (egocentric).

  `centroid_2d = box centre + offset * (box w, h)`; `rotation = R_ray @ R_allo`
  with the ray `K^-1 [centroid_2d, 1]` (SPEC §2). Shapes `(B, R, ...)`, intrinsics `(B, 4)`.
  """
  center, extent = box_center_and_extent(boxes)
  centroid_2d = center + centroid_offset * extent
  rotation_allo = geometry.rotation_6d_to_matrix(rotation_6d_allo)
  ray = localization.centroid_ray(centroid_2d, intrinsics[:, None, :])
  return {"rotation_allo": rotation_allo, "centroid_2d": centroid_2d,
          "rotation": geometry.allocentric_to_egocentric(rotation_allo, ray)}


def build_model(model_config: ml_collections.ConfigDict) -> nn.Module:
  """`config.model` -> NOCSformer or Cubeformer (dispatch on `kind`)."""
  frozen = ml_collections.FrozenConfigDict(model_config)
  if frozen.kind == "nocsformer":
    return NOCSformer(frozen)
  if frozen.kind == "cubeformer":
    from nocsformer_jax.models import cubeformer  # pylint: disable=g-import-not-at-top
    return cubeformer.Cubeformer(frozen)
  raise ValueError(f"config.model.kind must be one of {MODEL_KINDS}, got {frozen.kind!r}")


def model_inputs_spec(batch_size: int, image_size: int, max_instances: int) -> dict:
  """`jax.ShapeDtypeStruct`s of the model inputs (for `jax.eval_shape` / init)."""
  return {
      "images": jax.ShapeDtypeStruct((batch_size, image_size, image_size, 3), jnp.float32),
      "boxes": jax.ShapeDtypeStruct((batch_size, max_instances, 4), jnp.float32),
      "box_valid": jax.ShapeDtypeStruct((batch_size, max_instances), jnp.bool_),
      "intrinsics": jax.ShapeDtypeStruct((batch_size, 4), jnp.float32),
  }


def dummy_inputs(batch_size: int, image_size: int, max_instances: int) -> dict:
  """Concrete small inputs matching `model_inputs_spec` (for `init`)."""
  boxes = np.tile(np.asarray([0.0, 0.0, image_size, image_size], np.float32),
                  (batch_size, max_instances, 1))
  f = float(image_size)
  return {
      "images": jnp.zeros((batch_size, image_size, image_size, 3), jnp.float32),
      "boxes": jnp.asarray(boxes),
      "box_valid": jnp.ones((batch_size, max_instances), bool),
      "intrinsics": jnp.tile(jnp.asarray([[f, f, f / 2, f / 2]], jnp.float32), (batch_size, 1)),
  }


def init_variables(model: nn.Module, rng: jax.Array, batch_size: int, image_size: int,
                   max_instances: int) -> dict:
  """Random-init variables (`{"params": ...}`)."""
  inputs = dummy_inputs(batch_size, image_size, max_instances)
  params_rng, dropout_rng = jax.random.split(rng)
  return model.init({"params": params_rng, "dropout": dropout_rng}, **inputs, train=False)


def param_counts(params: Any) -> dict:
  """Parameter count per top-level part (+ "total"); works on arrays or ShapeDtypeStructs."""
  size = lambda tree: sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree))
  counts = {k: size(v) for k, v in params.items()}
  counts["total"] = sum(counts.values())
  return counts

