"""Training losses of NOCSformer (paper §4.3, appendix C.3) and Cubeformer (C.2).

Entry points: `nocsformer_losses` / `cubeformer_losses(outputs, batch, config) ->
(total, terms)` (`models.registry.compute_losses` picks the one of `config.model.kind`),
where `outputs` is the model output dict (`models.nocsformer.NOCSformer.__call__`),
`batch` the batch dict (`input_pipeline`'s module docstring), and `terms` maps
term names to scalars (the weighted parts and their unweighted pieces, plus
`num_instances`).

Reduction (every term): a per-instance value is computed first (a mean over
that instance's supervised RoI-grid cells where the term is dense), then
averaged over the instances that carry supervision for that term across the
*global* batch: `sum_i valid_i * l_i / max(sum_i valid_i, 1)`. An instance is
valid when `box_valid & image_valid`; dense terms additionally need at least
one supervised cell (e.g. the mask term skips objects without a GT mask).
Invalid instances are replaced by harmless inputs *before* any division or
log, so a batch without a valid instance gives an exactly zero, finite loss
and finite (zero) gradients.

Choices the paper leaves open (documented here, one place):
  * "L2" mask loss = mean squared error of `sigmoid(mask_logits)` against the
    {0,1} GT mask, over `mask_valid` cells.
  * NOCS: per cell, the CE over bins and the L1 on the decoded value are summed
    over the 3 coordinates (`||n - n_gt||_1` is the L1 norm of the 3-vector),
    then averaged over `nocs_valid` cells. Target bin `floor(n * num_bins)`
    clipped to `[0, num_bins - 1]` (non-overlapping bins on [0, 1]). With
    `num_bins == 0` (continuous-regression ablation) only the L1 term exists.
    L_nocs = CE + w_nocs_l1 L1 (`config.loss.w_nocs_l1`, 1 in the paper recipe).
  * Reprojection (C.3), in the paper's form: predicted NOCS -> object points
    with the GT size (`geometry.object_from_nocs`, the release's
    normalisation) -> camera frame with the GT *egocentric* pose -> pixels
    with `K`; the residual is the distance in model-input pixels to the RoI
    grid cell centre (`geometry.roi_grid_centers`) the NOCS was predicted at.
    It counts where the *predicted* mask is 1 (`mask_logits > 0`, i.e.
    probability > 0.5, the threshold of `evaluation`), a binary mask that
    carries no gradient; per instance, the mean over those cells (an
    instance whose predicted mask is empty contributes 0 and is not
    counted). Cells whose point lands behind the camera (z < `_MIN_DEPTH`) are dropped. Pixels make the term
    grow with the input resolution and the object's image size: its weight
    is set per config (`configs/omninocs.py`), by measurement.
  * Size: CE over log-size bins (uniform over `model.size_head.log_size_range`
    in log metres, `model.size_head.num_bins` bins; see `size_bin_index`) +
    `|s - s_gt| / s_gt` (or `|log s - log s_gt|` with `loss.size_l1 = "log"`),
    both summed over the 3 extents.
  * Rotation: L1 (entry-wise, summed over the 9 entries) between the
    predicted and GT *allocentric* matrices (`rotation_allo`) — the output
    space of the learned PnP head.
  * Centroid: Euclidean (not squared) distance between the predicted
    `centroid_offset` and the GT offset `(centroid_2d - box_centre) / (w, h)`
    — box units from the box centre, the PnP head's output space.
  * Symmetric objects (`loss.symmetry`, off by default): per instance the NOCS
    term is the minimum over the GT turned by each symmetry of its category
    (`symmetric_nocs_loss`: the half turn of a `"z180"` class, `SYMMETRY_TURNS`
    steps of a full turn for a `"z"` class), and the rotation and reprojection
    terms use the GT rotation turned by the same turn (`turn_rotation`), so all
    terms agree on one label. Asymmetric classes are untouched, bit for bit.
  * Solved depth (`loss.w_solved_depth`, not in the paper: 0): `|log z - log z_gt|`
    between the model's closed-form depth (`localization.solve_depth`, from the
    predicted NOCS, size, rotation and centroid) and the GT box centre's camera Z.
    The other terms supervise each ingredient alone; none asks them to agree on
    the depth they compose into (the softmax-expected NOCS shrink towards 0.5 where
    the head is unsure, which puts the solved box too near: README "Reference run").
  * total = w_size L_size + w_mask L_mask + w_nocs L_nocs + w_ss L_ss
    + w_pnp (L_rot + L_centroid) [+ w_solved_depth L_solved_depth].

Cubeformer (`config.model.kind == "cubeformer"`): L1 on the allocentric 6D
rotation, L2 (Euclidean) on the centroid offset (box units), L1 on log depth
(camera Z of the box centre), L1 on log size (summed over the 3 extents);
total = w_pnp (L_rot6d + L_centroid + L_depth) + w_size L_size: `w_pnp` weighs the pose
terms of either model (NOCSformer's PnP head; the cube head's rotation, centroid and depth).
"""

from typing import Any, Mapping

import jax
import jax.numpy as jnp

from nocsformer_jax import geometry
from nocsformer_jax.data import categories

# Camera-frame depth (metres) below which a reprojected NOCS point is ignored.
_MIN_DEPTH = 1e-3
# Smallest box side (pixels) used as a divisor: padding boxes may be empty.
_MIN_BOX_SIDE = 1e-3
# Candidate turns of a `"z"`-symmetric class: k * 30 degrees. Even, so the half turn of a
# `"z180"` class is among them.
SYMMETRY_TURNS = 12


def _safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
  """Euclidean norm with a zero (not NaN) gradient at the origin."""
  sq = jnp.sum(jnp.square(x), axis=axis)
  positive = sq > 0
  return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def _instance_mean(per_instance: jax.Array, valid: jax.Array) -> jax.Array:
  """`(B, R)` values, `(B, R)` bool -> mean over valid entries (0 if none)."""
  valid = valid.astype(per_instance.dtype)
  per_instance = jnp.where(valid > 0, per_instance, 0.0)
  return jnp.sum(per_instance * valid) / jnp.maximum(jnp.sum(valid), 1.0)


def _cell_mean(per_cell: jax.Array, weight: jax.Array):
  """`(B, R, S, S)` values & weights -> `(B, R)` weighted means, `(B, R)` has-any."""
  weight = weight.astype(per_cell.dtype)
  per_cell = jnp.where(weight > 0, per_cell, 0.0)
  total = jnp.sum(weight, axis=(-2, -1))
  mean = jnp.sum(per_cell * weight, axis=(-2, -1)) / jnp.maximum(total, 1e-12)
  return mean, total > 0


def instance_valid(batch: Mapping[str, Any]) -> jax.Array:
  """`(B, R)` bool: a real box of a real (non-padding) image."""
  valid = jnp.asarray(batch["box_valid"], bool)
  if "image_valid" in batch:
    valid = valid & jnp.asarray(batch["image_valid"], bool)[:, None]
  return valid


def _safe_boxes(boxes: jax.Array, valid: jax.Array) -> jax.Array:
  """Boxes with padding entries replaced by a unit box (positive extents)."""
  unit = jnp.asarray([0.0, 0.0, 1.0, 1.0], boxes.dtype)
  return jnp.where(valid[..., None], boxes, unit)


def _box_center_extent(boxes: jax.Array):
  center = 0.5 * (boxes[..., :2] + boxes[..., 2:])
  extent = jnp.maximum(boxes[..., 2:] - boxes[..., :2], _MIN_BOX_SIDE)
  return center, extent


def centroid_offset_target(batch: Mapping[str, Any], valid: jax.Array) -> jax.Array:
  """`(B, R, 2)` GT projected centre in box units from the box centre."""
  boxes = _safe_boxes(jnp.asarray(batch["boxes"], jnp.float32), valid)
  center, extent = _box_center_extent(boxes)
  return (jnp.asarray(batch["centroid_2d"], jnp.float32) - center) / extent


# ----------------------------------------------------------------------------
# Individual NOCSformer terms. Each returns a `(B, R)` per-instance value and a
# `(B, R)` bool saying which instances it supervises.
# ----------------------------------------------------------------------------


def mask_loss(mask_logits, gt_mask, mask_valid, valid):
  """Mean squared error of sigmoid(mask_logits) vs the GT mask over mask_valid.

  Args:
    mask_logits: `(B, R, S, S)`.
    gt_mask: `(B, R, S, S)` {0, 1}.
    mask_valid: `(B, R, S, S)` bool.
    valid: `(B, R)` bool instance validity.

  Returns:
    `(B, R)` per-instance loss, `(B, R)` bool supervised.
  """
  prob = jax.nn.sigmoid(mask_logits.astype(jnp.float32))
  per_cell = jnp.square(prob - gt_mask.astype(jnp.float32))
  weight = jnp.asarray(mask_valid, bool) & valid[..., None, None]
  return _cell_mean(per_cell, weight)


def nocs_bin_index(nocs: jax.Array, num_bins: int) -> jax.Array:
  """GT NOCS value in [0, 1] -> target bin `floor(n * num_bins)` in [0, num_bins)."""
  return jnp.clip(jnp.floor(nocs * num_bins), 0, num_bins - 1).astype(jnp.int32)


def nocs_loss(nocs_logits, nocs_pred, gt_nocs, nocs_valid, valid):
  """Binned softmax CE + L1 on the decoded value, only where GT NOCS is valid.

  Args:
    nocs_logits: `(B, R, S, S, 3, num_bins)` or None (continuous ablation).
    nocs_pred: `(B, R, S, S, 3)` decoded NOCS.
    gt_nocs: `(B, R, S, S, 3)` in [0, 1].
    nocs_valid: `(B, R, S, S)` bool.
    valid: `(B, R)` bool.

  Returns:
    dict `ce`, `l1` of `(B, R)` per-instance values (`ce` is zeros without
    logits) and `(B, R)` bool supervised.
  """
  weight = jnp.asarray(nocs_valid, bool) & valid[..., None, None]
  gt_nocs = jnp.where(weight[..., None], gt_nocs.astype(jnp.float32), 0.5)
  l1_cell = jnp.sum(jnp.abs(nocs_pred.astype(jnp.float32) - gt_nocs), axis=-1)
  l1, supervised = _cell_mean(l1_cell, weight)
  if nocs_logits is None:
    ce = jnp.zeros_like(l1)
  else:
    num_bins = nocs_logits.shape[-1]
    target = nocs_bin_index(gt_nocs, num_bins)
    logp = jax.nn.log_softmax(nocs_logits.astype(jnp.float32), axis=-1)
    ce_coord = -jnp.take_along_axis(logp, target[..., None], axis=-1)[..., 0]
    ce, _ = _cell_mean(jnp.sum(ce_coord, axis=-1), weight)
  return {"ce": ce, "l1": l1}, supervised


def reprojection_loss(nocs_pred, mask_logits, boxes, intrinsics, rotation, translation,
                      size, valid, normalization="diagonal"):
  """Self-supervised NOCS reprojection error (appendix C.3), in model-input pixels.

  Args:
    nocs_pred: `(B, R, S, S, 3)` predicted NOCS.
    mask_logits: `(B, R, S, S)`; only `mask_logits > 0` is read (no gradient).
    boxes: `(B, R, 4)` query boxes (model-input pixels).
    intrinsics: `(B, 4)` `[fx, fy, cx, cy]` of the model input.
    rotation: `(B, R, 3, 3)` GT egocentric rotation (object -> camera).
    translation: `(B, R, 3)` GT box centre (camera frame, metres).
    size: `(B, R, 3)` GT extents (metres).
    valid: `(B, R)` bool.
    normalization: NOCS normalisation of the data (`geometry.NORMALIZATIONS`).

  Returns:
    `(B, R)` per-instance mean residual (pixels), `(B, R)` bool supervised
    (a valid instance with at least one predicted-mask cell in front of the camera).
  """
  b, r, s = nocs_pred.shape[0], nocs_pred.shape[1], nocs_pred.shape[2]
  f32 = jnp.float32
  # Harmless stand-ins for padding instances (an object 1 m in front, unit
  # size, identity pose) so no NaN/inf appears even in discarded branches.
  size = jnp.where(valid[..., None], size.astype(f32), 1.0)
  rotation = jnp.where(valid[..., None, None], rotation.astype(f32), jnp.eye(3, dtype=f32))
  translation = jnp.where(valid[..., None], translation.astype(f32),
                          jnp.asarray([0.0, 0.0, 1.0], f32))
  boxes = _safe_boxes(boxes.astype(f32), valid)

  nocs = nocs_pred.astype(f32).reshape(b, r, s * s, 3)
  obj = geometry.object_from_nocs(nocs, size, normalization)  # (B, R, S*S, 3)
  cam = obj @ jnp.swapaxes(rotation, -1, -2) + translation[..., None, :]
  in_front = cam[..., 2] > _MIN_DEPTH
  cam = cam.at[..., 2].set(jnp.where(in_front, cam[..., 2], 1.0))
  k = jnp.broadcast_to(intrinsics.astype(f32)[:, None, :], (b, r, 4))
  pixels = geometry.project(cam, k)  # (B, R, S*S, 2)
  target = geometry.roi_grid_centers(boxes, s).reshape(b, r, s * s, 2)
  dist = _safe_norm(pixels - target).reshape(b, r, s, s)

  # The predicted mask, binarised: a constant of the loss (no gradient to the mask).
  on_mask = jax.lax.stop_gradient(mask_logits) > 0
  weight = on_mask & in_front.reshape(b, r, s, s) & valid[..., None, None]
  per_instance, supervised = _cell_mean(dist, weight)
  return per_instance, supervised & valid


def symmetric_nocs_loss(nocs_logits, nocs_pred, gt_nocs, nocs_valid, valid, category,
                        w_nocs_l1, num_turns=SYMMETRY_TURNS):
  """The NOCS loss minimised over the turns about +Z that map each GT object onto itself.

  A symmetric object's label is one of several equivalent ones (a bottle's heading is
  arbitrary): for each instance the GT NOCS is turned by every symmetry of its category
  (`data.categories.symmetry_turn_mask`, `geometry.turn_nocs`) and the turn with the
  lowest `CE + w_nocs_l1 * L1` is the target. The caller turns the GT rotations by the
  same turn, so NOCS, rotation and reprojection agree on one label. The candidates only
  change the targets: one forward pass, K NOCS losses (`jax.vmap`; the log-softmax of
  the logits is shared).

  Turn 0 (the label itself) is `nocs_loss` exactly: an instance whose category has no
  symmetry gets today's values bit for bit, and ties go to the label.

  Args:
    nocs_logits, nocs_pred, gt_nocs, nocs_valid, valid: as `nocs_loss`.
    category: `(B, R)` int ids (`data.categories.CATEGORIES` indices).
    w_nocs_l1: weight of the L1 in the selection score (`config.loss.w_nocs_l1`).
    num_turns: even `K`; the candidates of a `"z"` class are `2 pi k / K`.

  Returns:
    dict `ce`, `l1` of `(B, R)` values at the chosen turn, `(B, R)` bool supervised,
    `(B, R)` int32 chosen turn index, `(B, R, 3, 3)` its rotation.
  """
  turns = geometry.z_turns(num_turns)
  allowed_table = jnp.asarray(categories.symmetry_turn_mask(num_turns))
  ids = jnp.clip(jnp.asarray(category, jnp.int32), 0, categories.OTHER_ID)
  allowed = jnp.take(allowed_table, ids, axis=0)  # (B, R, K)
  plain, supervised = nocs_loss(nocs_logits, nocs_pred, gt_nocs, nocs_valid, valid)
  gt = gt_nocs.astype(jnp.float32)

  def turned_loss(turn):
    return nocs_loss(nocs_logits, nocs_pred, geometry.turn_nocs(gt, turn), nocs_valid,
                     valid)[0]

  others = jax.vmap(turned_loss)(jnp.asarray(turns[1:], jnp.float32))  # (K - 1, B, R) each
  per_turn = {k: jnp.concatenate([plain[k][..., None], jnp.moveaxis(others[k], 0, -1)], -1)
              for k in ("ce", "l1")}  # (B, R, K)
  score = jax.lax.stop_gradient(per_turn["ce"] + w_nocs_l1 * per_turn["l1"])
  best = jnp.argmin(jnp.where(allowed, score, jnp.inf), axis=-1).astype(jnp.int32)
  chosen = {k: jnp.where(best == 0, plain[k],
                         jnp.take_along_axis(per_turn[k], best[..., None], -1)[..., 0])
            for k in ("ce", "l1")}
  return chosen, supervised, best, jnp.take(jnp.asarray(turns, jnp.float32), best, axis=0)


def turn_rotation(rotation, best, turn):
  """`rotation @ turn^T` where `best > 0`, `rotation` itself (exactly) where 0.

  `(B, R, 3, 3)`, `(B, R)`, `(B, R, 3, 3)` -> `(B, R, 3, 3)`: the pose half of
  `geometry.turn_nocs`, for the GT rotations of `symmetric_nocs_loss`'s choice.
  """
  rotation = rotation.astype(jnp.float32)
  return jnp.where((best > 0)[..., None, None], rotation @ jnp.swapaxes(turn, -1, -2),
                   rotation)


def size_bin_index(size: jax.Array, num_bins: int, log_size_range) -> jax.Array:
  """Metric size -> log-size bin in [0, num_bins): uniform bins over the range.

  Bin `k` covers `log s` in `[lo + k w, lo + (k + 1) w)`, `w = (hi - lo) / num_bins`.
  """
  lo, hi = log_size_range
  t = (jnp.log(size) - lo) / (hi - lo)
  return jnp.clip(jnp.floor(t * num_bins), 0, num_bins - 1).astype(jnp.int32)


SIZE_L1_KINDS = ("relative", "log")


def size_loss(size_logits, size_pred, gt_size, valid, log_size_range, l1_kind="relative"):
  """Log-size bin CE + |s - s_gt| / s_gt, both summed over the 3 extents.

  `l1_kind="log"` replaces the paper's relative L1 by `|log s - log s_gt|`. The
  relative error of an under-estimate is at most 1 but grows without bound for an
  over-estimate, so where the scale is uncertain it pulls predictions low; the
  log error treats a factor k too small and k too large alike.

  Args:
    size_logits: `(B, R, 3, size_bins)` or None.
    size_pred: `(B, R, 3)` metres.
    gt_size: `(B, R, 3)` metres.
    valid: `(B, R)` bool.
    log_size_range: `(lo, hi)` log metres of the bins.

  Returns:
    dict `ce`, `l1` of `(B, R)` values, `(B, R)` bool supervised.
  """
  if l1_kind not in SIZE_L1_KINDS:
    raise ValueError(f"loss.size_l1 must be one of {SIZE_L1_KINDS}, got {l1_kind!r}")
  valid = valid & jnp.all(gt_size > 0, axis=-1)
  gt = jnp.where(valid[..., None], gt_size.astype(jnp.float32), 1.0)
  pred = size_pred.astype(jnp.float32)
  if l1_kind == "log":
    l1 = jnp.sum(jnp.abs(jnp.log(jnp.maximum(pred, 1e-12)) - jnp.log(gt)), axis=-1)
  else:
    l1 = jnp.sum(jnp.abs(pred - gt) / gt, axis=-1)
  if size_logits is None:
    ce = jnp.zeros_like(l1)
  else:
    target = size_bin_index(gt, size_logits.shape[-1], log_size_range)
    logp = jax.nn.log_softmax(size_logits.astype(jnp.float32), axis=-1)
    ce = -jnp.sum(jnp.take_along_axis(logp, target[..., None], axis=-1)[..., 0], axis=-1)
  return {"ce": ce, "l1": l1}, valid


def rotation_loss(rotation_pred, rotation_gt, valid):
  """Entry-wise L1 `||R_pred - R_gt||_{1,1}`: `(B, R, 3, 3)` x2 -> `(B, R)`."""
  rotation_gt = jnp.where(valid[..., None, None], rotation_gt.astype(jnp.float32), 0.0)
  diff = jnp.abs(rotation_pred.astype(jnp.float32) - rotation_gt)
  return jnp.sum(diff, axis=(-2, -1)), valid


def centroid_loss(offset_pred, offset_gt, valid):
  """Euclidean distance in box units: `(B, R, 2)` x2 -> `(B, R)`."""
  offset_gt = jnp.where(valid[..., None], offset_gt, 0.0)
  return _safe_norm(offset_pred.astype(jnp.float32) - offset_gt), valid


# ----------------------------------------------------------------------------
# Totals.
# ----------------------------------------------------------------------------


def solved_depth_loss(depth_pred, translation_gt, valid):
  """`|log z - log z_gt|` per instance `(B, R)`, and `(B, R)` bool supervised.

  `depth_pred` `(B, R)` is the model's solved depth (always finite and positive,
  `localization.solve_depth`); `translation_gt` `(B, R, 3)` the GT box centre. GT
  centres behind the camera are not supervised.
  """
  z_gt = jnp.asarray(translation_gt)[..., 2].astype(jnp.float32)
  supervised = valid & (z_gt > _MIN_DEPTH)
  z_gt = jnp.where(supervised, z_gt, 1.0)
  z = jnp.where(supervised, jnp.maximum(depth_pred.astype(jnp.float32), _MIN_DEPTH), 1.0)
  return jnp.where(supervised, jnp.abs(jnp.log(z) - jnp.log(z_gt)), 0.0), supervised


def _require(mapping, keys, what):
  missing = [k for k in keys if k not in mapping]
  if missing:
    raise KeyError(f"losses: {what} is missing {missing}; has {sorted(mapping)}")


# The weighted terms of the NOCSformer total: term name -> its `config.loss` weight.
NOCSFORMER_WEIGHTS = {"size": "w_size", "mask": "w_mask", "nocs": "w_nocs", "ss": "w_ss",
                      "pnp": "w_pnp"}
# Terms not in the paper, built only when their weight is non-zero.
OPTIONAL_WEIGHTS = {"solved_depth": "w_solved_depth"}


def weighted_terms(config) -> dict[str, str]:
  """Term name -> weight key of every weighted term `config`'s NOCSformer total has."""
  return {**NOCSFORMER_WEIGHTS,
          **{t: w for t, w in OPTIONAL_WEIGHTS.items() if config.loss[w]}}


def nocsformer_losses(outputs, batch, config):
  """NOCSformer total loss; see the module docstring. Returns (total, terms)."""
  _require(outputs, ("mask_logits", "nocs", "size", "rotation_allo", "centroid_offset"),
           "model output")
  _require(batch, ("boxes", "box_valid", "intrinsics", "nocs", "nocs_valid", "mask",
                   "mask_valid", "size", "rotation", "rotation_allo", "translation",
                   "centroid_2d"), "batch")
  num_bins = config.model.nocs_head.num_bins
  nocs_logits = outputs.get("nocs_logits")
  if num_bins > 0 and nocs_logits is None:
    raise KeyError(f"losses: model.nocs_head.num_bins={num_bins} but the model output "
                   "has no 'nocs_logits'")
  if num_bins == 0:
    nocs_logits = None  # Continuous-regression ablation: L1 only.
  lw = config.loss
  valid = instance_valid(batch)
  f32 = jnp.float32

  l_mask, v_mask = mask_loss(outputs["mask_logits"], jnp.asarray(batch["mask"]),
                             batch["mask_valid"], valid)
  rotation, rotation_allo = jnp.asarray(batch["rotation"]), jnp.asarray(batch["rotation_allo"])
  if lw.symmetry:
    # One label per instance for every term: the turn its NOCS term picks.
    nocs_terms, v_nocs, best, turn = symmetric_nocs_loss(
        nocs_logits, outputs["nocs"], jnp.asarray(batch["nocs"]), batch["nocs_valid"], valid,
        batch["category"], lw.w_nocs_l1)
    rotation = turn_rotation(rotation, best, turn)
    rotation_allo = turn_rotation(rotation_allo, best, turn)
  else:
    nocs_terms, v_nocs = nocs_loss(nocs_logits, outputs["nocs"], jnp.asarray(batch["nocs"]),
                                   batch["nocs_valid"], valid)
  l_ss, v_ss = reprojection_loss(
      outputs["nocs"], outputs["mask_logits"], jnp.asarray(batch["boxes"]),
      jnp.asarray(batch["intrinsics"]), rotation,
      jnp.asarray(batch["translation"]), jnp.asarray(batch["size"]), valid,
      normalization=config.data.nocs_normalization)
  size_terms, v_size = size_loss(outputs.get("size_logits"), outputs["size"],
                                 jnp.asarray(batch["size"]), valid,
                                 tuple(config.model.size_head.log_size_range),
                                 lw.size_l1)
  l_rot, v_rot = rotation_loss(outputs["rotation_allo"], rotation_allo, valid)
  l_cen, v_cen = centroid_loss(outputs["centroid_offset"],
                               centroid_offset_target(batch, valid), valid)

  terms = {
      "mask": _instance_mean(l_mask, v_mask),
      "nocs_ce": _instance_mean(nocs_terms["ce"], v_nocs),
      "nocs_l1": _instance_mean(nocs_terms["l1"], v_nocs),
      "ss": _instance_mean(l_ss, v_ss),
      "size_ce": _instance_mean(size_terms["ce"], v_size),
      "size_l1": _instance_mean(size_terms["l1"], v_size),
      "rot": _instance_mean(l_rot, v_rot),
      "centroid": _instance_mean(l_cen, v_cen),
  }
  terms["nocs"] = terms["nocs_ce"] + lw.w_nocs_l1 * terms["nocs_l1"]
  terms["size"] = terms["size_ce"] + terms["size_l1"]
  terms["pnp"] = terms["rot"] + terms["centroid"]
  total = sum(lw[weight] * terms[term] for term, weight in NOCSFORMER_WEIGHTS.items())
  if lw.w_solved_depth:  # Off: the paper's loss, bit for bit (the term is not even built).
    _require(outputs, ("depth",), "model output")
    l_depth, v_depth = solved_depth_loss(outputs["depth"], batch["translation"], valid)
    terms["solved_depth"] = _instance_mean(l_depth, v_depth)
    total = total + lw.w_solved_depth * terms["solved_depth"]
  terms["num_instances"] = jnp.sum(valid.astype(f32))
  return total, terms


def cubeformer_losses(outputs, batch, config):
  """Cubeformer total loss (direct box regression). Returns (total, terms).

  Reads `rotation_6d_allo (B, R, 6)`, `centroid_offset (B, R, 2)`, `depth (B, R)`
  (or `log_depth`), `size (B, R, 3)` (or `log_size`) from the model output.
  """
  _require(outputs, ("rotation_6d_allo", "centroid_offset"), "cubeformer output")
  if "log_depth" not in outputs and "depth" not in outputs:
    raise KeyError("losses: cubeformer output needs 'depth' or 'log_depth'")
  if "log_size" not in outputs and "size" not in outputs:
    raise KeyError("losses: cubeformer output needs 'size' or 'log_size'")
  lw = config.loss
  f32 = jnp.float32
  valid = instance_valid(batch)

  rot6_gt = geometry.matrix_to_rotation_6d(jnp.asarray(batch["rotation_allo"], f32))
  rot6_gt = jnp.where(valid[..., None], rot6_gt, 0.0)
  l_rot = jnp.sum(jnp.abs(outputs["rotation_6d_allo"].astype(f32) - rot6_gt), axis=-1)
  l_cen, _ = centroid_loss(outputs["centroid_offset"], centroid_offset_target(batch, valid),
                           valid)

  depth_gt = jnp.asarray(batch["translation"], f32)[..., 2]
  v_depth = valid & (depth_gt > 0)
  log_depth_gt = jnp.log(jnp.where(v_depth, depth_gt, 1.0))
  if "log_depth" in outputs:
    log_depth = outputs["log_depth"].astype(f32)
  else:
    depth = outputs["depth"].astype(f32)
    log_depth = jnp.log(jnp.where(v_depth, jnp.maximum(depth, 1e-6), 1.0))
  l_depth = jnp.abs(log_depth - log_depth_gt)

  size_gt = jnp.asarray(batch["size"], f32)
  v_size = valid & jnp.all(size_gt > 0, axis=-1)
  log_size_gt = jnp.log(jnp.where(v_size[..., None], size_gt, 1.0))
  if "log_size" in outputs:
    log_size = outputs["log_size"].astype(f32)
  else:
    log_size = jnp.log(jnp.where(v_size[..., None], jnp.maximum(outputs["size"].astype(f32),
                                                                1e-6), 1.0))
  l_size = jnp.sum(jnp.abs(log_size - log_size_gt), axis=-1)

  terms = {
      "rot": _instance_mean(l_rot, valid),
      "centroid": _instance_mean(l_cen, valid),
      "depth": _instance_mean(l_depth, v_depth),
      "size": _instance_mean(l_size, v_size),
  }
  terms["pnp"] = terms["rot"] + terms["centroid"] + terms["depth"]
  total = lw.w_pnp * terms["pnp"] + lw.w_size * terms["size"]
  terms["num_instances"] = jnp.sum(valid.astype(f32))
  return total, terms
