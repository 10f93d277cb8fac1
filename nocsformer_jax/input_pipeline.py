"""tf.data input pipeline: prepared OmniNOCS TFDS dataset -> fixed-shape batches.

Flow (per process): TFDS by name (`config.data.name`, `config.data.data_dir`)
-> `tfds.split_for_jax_process` -> [train: deterministic per-epoch shuffle]
-> decode -> augment -> resize/pad to `config.input.image_size` -> per-object
targets -> batch -> `make_global` (done by the caller, who owns the mesh).

Geometry of one example (all exact, SPEC §2 half-pixel convention):

  * base scale `s0 = image_size / max(H, W)` (the whole image fits the square
    canvas), times a random `s_aug ~ U(config.input.scale_range)` in training
    (paper appendix C.1; 1 in eval);
  * the image is resized to `(nh, nw) = round(s H), round(s W)`, so the exact
    per-axis scales are `sx = nw / W`, `sy = nh / H` and the intrinsics become
    `geometry.scale_intrinsics(K, sx, sy)`;
  * if the resized image exceeds the canvas (only when `s_aug > 1`), a random
    window at integer offset `(ox, oy)` is kept and `cx, cy` shift by
    `-ox, -oy`; otherwise the image sits at the top-left corner of the canvas
    (zero padding right/bottom, no shift);
  * boxes map as `x -> sx x - ox`, `y -> sy y - oy`, then are (optionally)
    jittered and clipped to the visible image region; objects whose box is
    narrower or shorter than `config.input.min_box_size` pixels, or whose
    centre is behind the camera, are dropped (counted in `iterator.stats`);
  * a frame with more usable objects than `config.input.max_instances` trains
    on another subset of them every epoch (`selection_keys`: every object
    within `ceil(N / max_instances)` epochs). The eval pipeline holds
    `eval_max_instances` boxes per example instead (by default every box of
    the largest frame of the split, so every GT box is predicted and scored);
    with a smaller explicit `config.eval.max_instances` it keeps the first
    ones in file order (the rest counted as `truncated_objects`).

Per-object targets on the `S x S` RoI grid (`S = 2 * config.model.roi_size`)
at `geometry.roi_grid_centers(box, S)`: each cell centre is mapped back to
the released maps (map pixel `(i, j)` is centred at `d (j + .5), d (i + .5)`),
and

  * `mask`, `mask_valid`, the instance id and the NOCS valid flag use the
    NEAREST map pixel (the one containing the cell centre);
  * `nocs` is, with `config.input.nocs_resample = "bilinear"` (default), the
    bilinear interpolation of the four surrounding map pixels renormalised
    over those that are valid NOCS of this object (so values of other objects,
    the background or unknown pixels never leak in); `"nearest"` takes the
    nearest pixel. Either way `nocs_valid` is the nearest pixel's validity, so
    it agrees with `mask`.

Targets exist twice: `compute_targets` (NumPy, built on `nocsformer_jax.geometry`,
the reference) and `compute_targets_tf` (the same maths in TF graph ops; the
tests check the two agree on every output). `config.input.targets_impl`
picks the one used in the tf.data map: `"tf"` (default) runs without the GIL
and was 1.0-1.6x faster (wall clock) than `"numpy"` (`tf.numpy_function`) in
interleaved runs on a shared 2-core CPU, with CPU time per example within
noise (`bench/data_pipeline.py`). Decoding, photometric jitter (at source
resolution) and resizing are TF ops.

The batch dict (what `create_train_iterator` / `create_eval_iterator` yield and
the model, losses and eval loop consume; NumPy arrays of this process's `B`
examples, made global by the caller; `R = config.input.max_instances`,
`S = 2 * config.model.roi_size`):

    image          (B, H, W, 3) float32 in [0, 1], H = W = image_size (padding = 0)
    intrinsics     (B, 4) float32 [fx, fy, cx, cy] of the model input
    image_valid    (B,) bool, False for the examples that pad the last eval batch
    boxes          (B, R, 4) float32 query boxes x1, y1, x2, y2, model-input pixels
    box_valid      (B, R) bool, False for padded instances
    category       (B, R) int32 index into `data.categories`
    object_id      (B, R) int32 release object id
    nocs           (B, R, S, S, 3) float32 GT NOCS in [0, 1] on the RoI grid
    nocs_valid     (B, R, S, S) bool: the cell's pixel is valid NOCS of this object
    mask           (B, R, S, S) float32 {0, 1} GT instance mask on the RoI grid
    mask_valid     (B, R, S, S) bool: not unknown, and the object has a mask
    size           (B, R, 3) float32 metres along object X, Y, Z
    rotation       (B, R, 3, 3) float32 egocentric, object -> camera
    rotation_allo  (B, R, 3, 3) float32 allocentric (ray through the projected centre)
    translation    (B, R, 3) float32 box centre, metres, camera frame
    centroid_2d    (B, R, 2) float32 projected 3D centre, model-input pixels
    frame_id       (B,) bytes, host only (`HOST_KEYS`), not sent to devices

Determinism and resumption: every random draw is a stateless function of
`(config.seed, global example index)`, and the training order is a per-epoch
shuffle seeded by `(config.seed, epoch)`. So the stream is a pure function of
the position, and `InputIterator.get_state()` (`{"examples": n}`, a JSON-able
dict for Orbax) plus `set_state()` resume exactly: the rebuilt pipeline starts
at epoch `n // N` and skips `n % N` still-encoded records (no decoding).
"""

import dataclasses
import math
from typing import Any, Callable, Iterator, Mapping

import jax
import ml_collections
import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds

from nocsformer_jax import geometry
from nocsformer_jax.data import conventions

UNKNOWN_ID = 65535  # Instance-map label "unknown" (release format, SPEC §3).
NOCS_MAX = 65535.0  # uint16 value of NOCS coordinate 1.0.

# Batch entries that stay on the host (strings); everything else goes to devices.
HOST_KEYS = ("frame_id",)
# Per-example counters removed from the batch and accumulated in `stats`.
_STAT_KEYS = ("num_dropped", "num_truncated")

_ENCODED = ("image", "nocs", "instances")
_AUG_STREAMS = 4  # Scale, crop, photometric, box jitter.
# Offsets the seed of the object order (`selection_keys`), which is keyed by
# frame, not by example index, so the four streams above are unchanged.
_SELECTION_STREAM = 7919


@dataclasses.dataclass(frozen=True)
class Params:
  """The input-pipeline settings read from `config` (one place)."""
  image_size: int
  max_instances: int
  roi_output_size: int
  scale_range: tuple[float, float]
  photometric_jitter: bool
  box_jitter: float
  min_box_size: float
  nocs_resample: str
  targets_impl: str
  shuffle_buffer: int
  prefetch: int
  seed: int
  # How the release's maps sit on the image grid (geometry.MAP_ALIGNMENTS), as measured.
  map_alignment: str = "block"

  @classmethod
  def from_config(cls, config: ml_collections.ConfigDict) -> "Params":
    inp = config.input
    resample = inp.nocs_resample
    if resample not in ("bilinear", "nearest"):
      raise ValueError(f"config.input.nocs_resample={resample!r}; expected bilinear or nearest")
    impl = inp.targets_impl
    if impl not in ("tf", "numpy"):
      raise ValueError(f"config.input.targets_impl={impl!r}; expected tf or numpy")
    alignment = config.data.map_alignment
    if alignment not in geometry.MAP_ALIGNMENTS:
      raise ValueError(f"config.data.map_alignment={alignment!r}; expected one of "
                       f"{geometry.MAP_ALIGNMENTS} ('auto' is resolved from the dataset by "
                       "with_data_conventions first)")
    lo, hi = (float(v) for v in inp.scale_range)
    if not 0 < lo <= hi:
      raise ValueError(f"config.input.scale_range={inp.scale_range!r} must be 0 < lo <= hi")
    return cls(image_size=int(inp.image_size), max_instances=int(inp.max_instances),
               roi_output_size=2 * int(config.model.roi_size), scale_range=(lo, hi),
               photometric_jitter=bool(inp.photometric_jitter), box_jitter=float(inp.box_jitter),
               min_box_size=float(inp.min_box_size), nocs_resample=resample,
               targets_impl=impl,
               shuffle_buffer=int(inp.shuffle_buffer), prefetch=int(inp.prefetch),
               seed=int(config.seed), map_alignment=str(alignment))


# -- Targets (NumPy) -----------------------------------------------------------


def _sample_maps(grid_uv: np.ndarray, object_ids: np.ndarray, has_mask: np.ndarray,
                 nocs_raw: np.ndarray, instances: np.ndarray, downscale: float,
                 resample: str, alignment: str = "block") -> dict[str, np.ndarray]:
  """Samples the released maps at image points; `grid_uv (R, S, S, 2)` full-res image pixels."""
  h, w = instances.shape
  shift = geometry.map_pixel_shift(downscale, alignment)
  xm = grid_uv[..., 0] / downscale + shift  # Continuous map coordinates (pixel j: [j, j+1)).
  ym = grid_uv[..., 1] / downscale + shift
  col, row = np.floor(xm).astype(np.int64), np.floor(ym).astype(np.int64)
  inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
  rc, cc = np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)
  oid = object_ids[:, None, None]
  inst = instances[rc, cc]
  belongs = inside & (inst == oid)
  unknown = inst == UNKNOWN_ID
  nocs_valid = belongs & (nocs_raw[rc, cc, 3] != 0)
  if resample == "nearest":
    nocs = nocs_raw[rc, cc, :3].astype(np.float32) / np.float32(NOCS_MAX)
  else:
    xc, yc = xm - 0.5, ym - 0.5  # Bilinear between pixel centres.
    x0, y0 = np.floor(xc).astype(np.int64), np.floor(yc).astype(np.int64)
    fx, fy = xc - x0, yc - y0
    num = np.zeros(grid_uv.shape[:-1] + (3,), np.float64)
    den = np.zeros(grid_uv.shape[:-1], np.float64)
    for dy, dx, wgt in ((0, 0, (1 - fy) * (1 - fx)), (0, 1, (1 - fy) * fx),
                        (1, 0, fy * (1 - fx)), (1, 1, fy * fx)):
      r, c = y0 + dy, x0 + dx
      ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
      r, c = np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)
      good = ok & (instances[r, c] == oid) & (nocs_raw[r, c, 3] != 0)
      wk = np.where(good, wgt, 0.0)
      num += wk[..., None] * nocs_raw[r, c, :3]
      den += wk
    nocs = (num / np.maximum(den, 1e-12)[..., None] / NOCS_MAX).astype(np.float32)
  nocs = np.where(nocs_valid[..., None], nocs, np.float32(0))
  return {
      "nocs": nocs,
      "nocs_valid": nocs_valid,
      "mask": belongs.astype(np.float32),
      "mask_valid": inside & ~unknown & has_mask[:, None, None],
  }


def compute_targets(*, intrinsics, downscale, nocs_raw, instances, category, object_id, rotation,
                    translation, size, box2d, has_mask, scale, offset, visible, box_noise,
                    params: Params, selection_keys=None) -> dict[str, np.ndarray]:
  """Per-object targets of one augmented example (NumPy), padded to `max_instances`.

  Args:
    intrinsics: `(4,)` full-res `[fx, fy, cx, cy]`.
    downscale: image resolution / map resolution.
    nocs_raw: `(h, w, 4)` uint16 NOCS map as released.
    instances: `(h, w)` (or `(h, w, 1)`) uint16 instance map.
    category, object_id: `(N,)` ints; rotation `(N, 3, 3)`; translation, size
      `(N, 3)`; box2d `(N, 4)` full-res pixels; has_mask `(N,)` bool.
    scale: `(sx, sy)` resize factors; offset: `(ox, oy)` crop offset in
      resized pixels; visible: `(vw, vh)` extent of the image on the canvas.
    box_noise: `(N, 4)` standard normal draws (scaled by `params.box_jitter`
      and the box's width/height), or zeros.
    params: pipeline settings.
    selection_keys: `(N,)` floats, or None (= zeros). When more than
      `max_instances` objects are usable, those with the smallest keys are
      kept (ties and None: the first in file order), in file order. Training
      passes `selection_keys(frame_id, N, epoch)`, so each epoch trains on
      another subset.

  Returns:
    Dict with the per-object entries of the batch dict (module docstring) for one
    example, `intrinsics (4,)` of the model input, and the counters
    `num_dropped`, `num_truncated` (int32 scalars).
  """
  r_max, s = params.max_instances, params.roi_output_size
  sx, sy = (float(v) for v in scale)
  ox, oy = (float(v) for v in offset)
  vw, vh = (float(v) for v in visible)
  k_in = np.asarray(geometry.scale_intrinsics(np.asarray(intrinsics, np.float64), sx, sy))
  k_in = k_in - np.asarray([0.0, 0.0, ox, oy])
  instances = np.asarray(instances).reshape(np.shape(instances)[:2])
  n = len(object_id)
  boxes = np.asarray(box2d, np.float64).reshape(n, 4) * [sx, sy, sx, sy] - [ox, oy, ox, oy]
  if params.box_jitter > 0:
    wh = np.concatenate([boxes[:, 2:] - boxes[:, :2]] * 2, axis=1)
    boxes = boxes + params.box_jitter * wh * np.asarray(box_noise, np.float64).reshape(n, 4)
  boxes = np.clip(boxes, 0.0, [vw, vh, vw, vh])
  translation = np.asarray(translation, np.float64).reshape(n, 3)
  good = ((boxes[:, 2] - boxes[:, 0] >= params.min_box_size) &
          (boxes[:, 3] - boxes[:, 1] >= params.min_box_size) & (translation[:, 2] > 0))
  kept = np.flatnonzero(good)
  num_dropped, num_truncated = n - kept.size, max(0, kept.size - r_max)
  keys = np.zeros(n) if selection_keys is None else np.asarray(selection_keys, np.float64)
  chosen = np.argsort(keys.reshape(n)[kept], kind="stable")[:r_max]
  kept = kept[np.sort(chosen)]
  m = kept.size
  rot = np.asarray(rotation, np.float64).reshape(n, 3, 3)[kept]
  t = translation[kept]
  out = {
      "intrinsics": k_in.astype(np.float32),
      "boxes": np.zeros((r_max, 4), np.float32),
      "box_valid": np.arange(r_max) < m,
      "category": np.zeros(r_max, np.int32),
      "object_id": np.zeros(r_max, np.int32),
      "nocs": np.zeros((r_max, s, s, 3), np.float32),
      "nocs_valid": np.zeros((r_max, s, s), bool),
      "mask": np.zeros((r_max, s, s), np.float32),
      "mask_valid": np.zeros((r_max, s, s), bool),
      "size": np.zeros((r_max, 3), np.float32),
      "rotation": np.broadcast_to(np.eye(3, dtype=np.float32), (r_max, 3, 3)).copy(),
      "rotation_allo": np.broadcast_to(np.eye(3, dtype=np.float32), (r_max, 3, 3)).copy(),
      "translation": np.zeros((r_max, 3), np.float32),
      "centroid_2d": np.zeros((r_max, 2), np.float32),
      "num_dropped": np.int32(num_dropped),
      "num_truncated": np.int32(num_truncated),
  }
  if m == 0:
    return out
  ids = np.asarray(object_id).reshape(n)[kept]
  out["boxes"][:m] = boxes[kept]
  out["category"][:m] = np.asarray(category).reshape(n)[kept]
  out["object_id"][:m] = ids
  out["size"][:m] = np.asarray(size, np.float64).reshape(n, 3)[kept]
  out["rotation"][:m] = rot
  # The ray through the projected 3D centre is the direction of t (SPEC §2).
  out["rotation_allo"][:m] = geometry.egocentric_to_allocentric(rot, t)
  out["translation"][:m] = t
  out["centroid_2d"][:m] = geometry.project(t[:, None, :], k_in)[:, 0]
  grid = geometry.roi_grid_centers(boxes[kept], s)  # (m, S, S, 2) model-input pixels.
  grid_image = (grid + [ox, oy]) / [sx, sy]  # -> full-res image pixels.
  sampled = _sample_maps(grid_image, ids, np.asarray(has_mask, bool).reshape(n)[kept],
                         np.asarray(nocs_raw), instances, float(downscale),
                         params.nocs_resample, params.map_alignment)
  for key, value in sampled.items():
    out[key][:m] = value
  return out


def _target_signature(params: Params) -> dict[str, tuple[tf.DType, tuple[int, ...]]]:
  r, s = params.max_instances, params.roi_output_size
  return {
      "intrinsics": (tf.float32, (4,)),
      "boxes": (tf.float32, (r, 4)),
      "box_valid": (tf.bool, (r,)),
      "category": (tf.int32, (r,)),
      "object_id": (tf.int32, (r,)),
      "nocs": (tf.float32, (r, s, s, 3)),
      "nocs_valid": (tf.bool, (r, s, s)),
      "mask": (tf.float32, (r, s, s)),
      "mask_valid": (tf.bool, (r, s, s)),
      "size": (tf.float32, (r, 3)),
      "rotation": (tf.float32, (r, 3, 3)),
      "rotation_allo": (tf.float32, (r, 3, 3)),
      "translation": (tf.float32, (r, 3)),
      "centroid_2d": (tf.float32, (r, 2)),
      "num_dropped": (tf.int32, ()),
      "num_truncated": (tf.int32, ()),
  }


# -- Targets (TF graph; same maths, checked equal to `compute_targets`) ---------


def _tf_ray_rotation(ray: tf.Tensor) -> tf.Tensor:
  """`geometry.ray_rotation` in TF ops: minimal rotation taking +Z onto `ray` `(M, 3)`."""
  r = ray / tf.norm(ray, axis=-1, keepdims=True)
  zero = tf.zeros_like(r[:, 0])
  kx, ky = -r[:, 1], r[:, 0]  # k = z x r (k_z = 0).
  skew = tf.stack([tf.stack([zero, zero, ky], -1), tf.stack([zero, zero, -kx], -1),
                   tf.stack([-ky, kx, zero], -1)], -2)
  c = r[:, 2][:, None, None]
  return tf.eye(3, dtype=ray.dtype)[None] + skew + (skew @ skew) / (1.0 + c)


def compute_targets_tf(*, intrinsics, downscale, nocs_raw, instances, category, object_id,
                       rotation, translation, size, box2d, has_mask, scale, offset, visible,
                       box_noise, params: Params, selection_keys=None) -> dict[str, tf.Tensor]:
  """`compute_targets` in TF graph ops (runs inside tf.data without the GIL).

  Same arguments and outputs as `compute_targets` (TF tensors). The
  conventions it spells out in TF (roi grid, pixel centres, map downscale,
  `ray_rotation`) are those of `nocsformer_jax.geometry`; the test suite
  checks both implementations agree on every output.
  """
  f64 = tf.float64
  r_max, s = params.max_instances, params.roi_output_size
  scale = tf.cast(scale, f64)
  off = tf.cast(offset, f64)
  vis = tf.cast(visible, f64)
  sx, sy, ox, oy = scale[0], scale[1], off[0], off[1]
  k = tf.cast(intrinsics, f64)
  k_in = k * tf.stack([sx, sy, sx, sy]) - tf.stack([0.0, 0.0, ox, oy])
  n = tf.shape(object_id)[0]
  boxes = tf.reshape(tf.cast(box2d, f64), [n, 4]) * tf.stack([sx, sy, sx, sy])
  boxes = boxes - tf.stack([ox, oy, ox, oy])
  if params.box_jitter > 0:
    wh = tf.tile(boxes[:, 2:] - boxes[:, :2], [1, 2])
    boxes = boxes + params.box_jitter * wh * tf.reshape(tf.cast(box_noise, f64), [n, 4])
  boxes = tf.clip_by_value(boxes, 0.0, tf.stack([vis[0], vis[1], vis[0], vis[1]]))
  t_all = tf.reshape(tf.cast(translation, f64), [n, 3])
  good = ((boxes[:, 2] - boxes[:, 0] >= params.min_box_size) &
          (boxes[:, 3] - boxes[:, 1] >= params.min_box_size) & (t_all[:, 2] > 0))
  kept = tf.where(good)[:, 0]
  num_good = tf.size(kept)
  if selection_keys is None:
    kept = kept[:r_max]
  else:  # The r_max smallest keys (stable: ties in file order), kept in file order.
    keys = tf.gather(tf.reshape(tf.cast(selection_keys, f64), [n]), kept)
    kept = tf.gather(kept, tf.sort(tf.argsort(keys, stable=True)[:r_max]))
  m = tf.size(kept)
  pad = r_max - m
  box = tf.gather(boxes, kept)
  t = tf.gather(t_all, kept)
  rot = tf.gather(tf.reshape(tf.cast(rotation, f64), [n, 3, 3]), kept)
  ids = tf.cast(tf.gather(tf.reshape(object_id, [n]), kept), tf.int32)
  mask_ok = tf.gather(tf.reshape(tf.cast(has_mask, tf.bool), [n]), kept)
  rot_allo = tf.linalg.matrix_transpose(_tf_ray_rotation(t)) @ rot
  centroid = tf.stack([k_in[0] * t[:, 0] / t[:, 2] + k_in[2],
                       k_in[1] * t[:, 1] / t[:, 2] + k_in[3]], -1)
  # RoI grid (geometry.roi_grid_centers) -> full-res image -> map coordinates.
  steps = (tf.range(s, dtype=f64) + geometry.PIXEL_CENTER_OFFSET) / s
  u = box[:, 0:1] + steps[None] * (box[:, 2:3] - box[:, 0:1])  # (m, S)
  v = box[:, 1:2] + steps[None] * (box[:, 3:4] - box[:, 1:2])
  d = tf.cast(downscale, f64)
  # geometry.map_pixel_shift, spelled in TF (d is a tensor here).
  shift = 0.5 - 0.5 / d if params.map_alignment == "subsample" else tf.zeros([], f64)
  xm = tf.broadcast_to(((u + ox) / sx / d + shift)[:, None, :], [m, s, s])
  ym = tf.broadcast_to(((v + oy) / sy / d + shift)[:, :, None], [m, s, s])
  inst_map = tf.reshape(instances, tf.shape(instances)[:2])
  h, w = tf.shape(inst_map)[0], tf.shape(inst_map)[1]
  oid = ids[:, None, None]

  def lookup(rows, cols):
    """(inside, instance id, nocs raw (…, 4) int32) at integer map pixels."""
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    idx = tf.stack([tf.clip_by_value(rows, 0, h - 1), tf.clip_by_value(cols, 0, w - 1)], -1)
    return (inside, tf.cast(tf.gather_nd(inst_map, idx), tf.int32),
            tf.cast(tf.gather_nd(nocs_raw, idx), tf.int32))

  col = tf.cast(tf.floor(xm), tf.int32)
  row = tf.cast(tf.floor(ym), tf.int32)
  inside, inst, raw = lookup(row, col)
  belongs = inside & (inst == oid)
  nocs_valid = belongs & (raw[..., 3] != 0)
  if params.nocs_resample == "nearest":
    nocs = tf.cast(raw[..., :3], tf.float32) / NOCS_MAX
  else:
    xc, yc = xm - 0.5, ym - 0.5
    x0, y0 = tf.floor(xc), tf.floor(yc)
    fx, fy = xc - x0, yc - y0
    x0, y0 = tf.cast(x0, tf.int32), tf.cast(y0, tf.int32)
    num = tf.zeros([m, s, s, 3], f64)
    den = tf.zeros([m, s, s], f64)
    for dy, dx, wgt in ((0, 0, (1 - fy) * (1 - fx)), (0, 1, (1 - fy) * fx),
                        (1, 0, fy * (1 - fx)), (1, 1, fy * fx)):
      ok, inst_k, raw_k = lookup(y0 + dy, x0 + dx)
      wk = tf.where(ok & (inst_k == oid) & (raw_k[..., 3] != 0), wgt, 0.0)
      num += wk[..., None] * tf.cast(raw_k[..., :3], f64)
      den += wk
    nocs = tf.cast(num / tf.maximum(den, 1e-12)[..., None] / NOCS_MAX, tf.float32)
  nocs = tf.where(nocs_valid[..., None], nocs, 0.0)
  mask_valid = inside & (inst != UNKNOWN_ID) & mask_ok[:, None, None]

  def padded(x, dtype, fill=None):
    x = tf.cast(x, dtype)
    paddings = [[0, pad]] + [[0, 0]] * (len(x.shape) - 1)
    return tf.pad(x, paddings) if fill is None else tf.concat(
        [x, tf.broadcast_to(tf.cast(fill, dtype), tf.concat([[pad], tf.shape(x)[1:]], 0))], 0)

  eye = tf.eye(3)
  return {
      "intrinsics": tf.cast(k_in, tf.float32),
      "boxes": padded(box, tf.float32),
      "box_valid": tf.range(r_max) < m,
      "category": padded(tf.gather(tf.reshape(category, [n]), kept), tf.int32),
      "object_id": padded(ids, tf.int32),
      "nocs": padded(nocs, tf.float32),
      "nocs_valid": padded(nocs_valid, tf.bool),
      "mask": padded(belongs, tf.float32),
      "mask_valid": padded(mask_valid, tf.bool),
      "size": padded(tf.gather(tf.reshape(tf.cast(size, f64), [n, 3]), kept), tf.float32),
      "rotation": padded(rot, tf.float32, eye),
      "rotation_allo": padded(rot_allo, tf.float32, eye),
      "translation": padded(t, tf.float32),
      "centroid_2d": padded(centroid, tf.float32),
      "num_dropped": tf.cast(n - num_good, tf.int32),
      "num_truncated": tf.cast(tf.maximum(num_good - r_max, 0), tf.int32),
  }


# -- One example (TF) ----------------------------------------------------------


def augmentation_params(index: tf.Tensor, height: tf.Tensor, width: tf.Tensor, params: Params,
                        train: bool) -> dict[str, tf.Tensor]:
  """Scale, crop offset and visible extent of one example (stateless in `index`).

  Returns:
    Dict with `size` (nh, nw) int32, `scale` (sx, sy) float64, `offset`
    (ox, oy) int32, `visible` (vw, vh) int32 and `seeds` (`_AUG_STREAMS`, 2).
  """
  seed = tf.stack([tf.cast(params.seed, tf.int64), tf.cast(index, tf.int64)])
  seeds = tf.random.experimental.stateless_split(seed, num=_AUG_STREAMS)
  canvas = params.image_size
  h = tf.cast(height, tf.float64)
  w = tf.cast(width, tf.float64)
  base = canvas / tf.maximum(h, w)
  if train:
    lo, hi = params.scale_range
    s_aug = tf.random.stateless_uniform([], seeds[0], lo, hi, dtype=tf.float64)
  else:
    s_aug = tf.constant(1.0, tf.float64)
  nh = tf.maximum(tf.cast(tf.round(base * s_aug * h), tf.int32), 1)
  nw = tf.maximum(tf.cast(tf.round(base * s_aug * w), tf.int32), 1)
  if train:
    u = tf.random.stateless_uniform([2], seeds[1], dtype=tf.float64)
    slack = tf.cast(tf.maximum(tf.stack([nw, nh]) - canvas, 0), tf.float64)
    offset = tf.cast(tf.floor(u * (slack + 1.0)), tf.int32)  # Integer in [0, slack].
    offset = tf.minimum(offset, tf.cast(slack, tf.int32))
  else:
    offset = tf.zeros([2], tf.int32)
  visible = tf.minimum(tf.stack([nw, nh]) - offset, canvas)
  scale = tf.stack([tf.cast(nw, tf.float64) / w, tf.cast(nh, tf.float64) / h])
  return {"size": tf.stack([nh, nw]), "scale": scale, "offset": offset, "visible": visible,
          "seeds": seeds}


def _photometric(image: tf.Tensor, seeds: tf.Tensor) -> tf.Tensor:
  """Mild colour jitter (brightness, contrast, saturation, hue); image in [0, 1]."""
  s = tf.random.experimental.stateless_split(seeds, num=4)
  image = tf.image.stateless_random_brightness(image, 0.15, s[0])
  image = tf.image.stateless_random_contrast(image, 0.8, 1.2, s[1])
  image = tf.image.stateless_random_saturation(image, 0.8, 1.2, s[2])
  image = tf.image.stateless_random_hue(image, 0.03, s[3])
  return tf.clip_by_value(image, 0.0, 1.0)


def selection_keys(frame_id: tf.Tensor, num_objects: tf.Tensor, epoch: tf.Tensor,
                   params: Params) -> tf.Tensor:
  """`(N,)` keys choosing which of a crowded frame's objects train in `epoch` (smallest first).

  A fixed random order of the frame's objects (seeded by `params.seed` and the
  frame id) read from position `epoch * max_instances` on, cyclically: each
  epoch takes the next `max_instances`, so every usable object is trained on
  within `ceil(N / max_instances)` epochs, in an order drawn for each frame.
  A pure function of (seed, frame, epoch): the same after a resume.
  """
  frame_hash = tf.strings.to_hash_bucket_fast(frame_id, 2**62)
  seed = tf.stack([tf.cast(params.seed, tf.int64) + _SELECTION_STREAM, frame_hash])
  order = tf.argsort(tf.random.stateless_uniform([num_objects], seed, dtype=tf.float64))
  rank = tf.math.invert_permutation(tf.cast(order, tf.int32))
  count = tf.maximum(num_objects, 1)
  start = (tf.cast(epoch, tf.int32) * params.max_instances) % count
  return tf.cast((rank - start) % count, tf.float64)


def prepare_example(index: tf.Tensor, example: Mapping[str, Any], params: Params,
                    train: bool, epoch: tf.Tensor | int = 0) -> dict[str, tf.Tensor]:
  """Encoded TFDS example (images undecoded) -> model-input example.

  Args:
    index: global example index (int64 scalar): seeds every random draw.
    epoch: the training epoch (`index // examples per epoch`): which subset of a
      frame with more than `max_instances` usable objects is trained on
      (`selection_keys`).
    example: the TFDS features with `image`, `nocs`, `instances` still PNG bytes.
    params: pipeline settings.
    train: augment (random scale/crop, photometric and box jitter) or not.

  Returns:
    One example of the batch dict (module docstring) plus the counters.
  """
  image = tf.image.decode_image(example["image"], channels=3, dtype=tf.uint8,
                                expand_animations=False)
  nocs_raw = tf.io.decode_png(example["nocs"], channels=4, dtype=tf.uint16)
  instances = tf.io.decode_png(example["instances"], channels=1, dtype=tf.uint16)
  shape = tf.shape(image)
  aug = augmentation_params(index, shape[0], shape[1], params, train)
  canvas = params.image_size
  image = tf.cast(image, tf.float32) / 255.0
  if train and params.photometric_jitter:  # Pointwise-ish: cheaper at source resolution.
    image = _photometric(image, aug["seeds"][2])
  # Antialiasing only matters when shrinking, and costs ~4x: skip it otherwise
  # (for enlargement the antialiased and plain bilinear kernels coincide).
  shrink = tf.reduce_any(aug["size"] < shape[:2])
  resized = tf.cond(
      shrink, lambda: tf.image.resize(image, aug["size"], method="bilinear", antialias=True),
      lambda: tf.image.resize(image, aug["size"], method="bilinear", antialias=False))
  ox, oy = aug["offset"][0], aug["offset"][1]
  vw, vh = aug["visible"][0], aug["visible"][1]
  visible = tf.clip_by_value(resized[oy:oy + vh, ox:ox + vw], 0.0, 1.0)
  model_image = tf.image.pad_to_bounding_box(visible, 0, 0, canvas, canvas)  # Top-left anchored.
  model_image.set_shape((canvas, canvas, 3))

  objects = example["objects"]
  num_objects = tf.shape(objects["object_id"])[0]
  if train and params.box_jitter > 0:
    noise = tf.random.stateless_normal([num_objects, 4], aug["seeds"][3], dtype=tf.float64)
  else:
    noise = tf.zeros([num_objects, 4], tf.float64)
  selection = selection_keys(example["frame_id"], num_objects, epoch, params) if train else (
      tf.zeros([num_objects], tf.float64))  # Eval: the first usable objects, in file order.
  inputs = dict(
      intrinsics=example["intrinsics"], downscale=example["nocs_image_downscale"],
      nocs_raw=nocs_raw, instances=instances, category=objects["category"],
      object_id=objects["object_id"], rotation=objects["rotation"],
      translation=objects["translation"], size=objects["size"], box2d=objects["box2d"],
      has_mask=objects["has_mask"], scale=aug["scale"], offset=aug["offset"],
      visible=aug["visible"], box_noise=noise, selection_keys=selection)
  signature = _target_signature(params)
  if params.targets_impl == "tf":
    out = compute_targets_tf(params=params, **inputs)
  else:
    keys, names = list(signature), list(inputs)

    def _numpy(*args):
      result = compute_targets(params=params, **dict(zip(names, args)))
      return [result[key] for key in keys]

    values = tf.numpy_function(_numpy, [inputs[k] for k in names],
                               [signature[k][0] for k in keys], stateful=False,
                               name="omninocs_targets")
    out = dict(zip(keys, values))
  for key, value in out.items():
    value.set_shape(signature[key][1])
  out["image"] = model_image
  out["image_valid"] = tf.constant(True)
  out["frame_id"] = example["frame_id"]
  return out


# -- Datasets ------------------------------------------------------------------


def _decoders() -> dict[str, Any]:
  return {k: tfds.decode.SkipDecoding() for k in _ENCODED}


def read_config(seed: int) -> tfds.ReadConfig:
  """The deterministic `tfds.ReadConfig` of both iterators (file order fixed, no auto-cache)."""
  options = tf.data.Options()
  options.deterministic = True
  # No auto-cache: each training epoch re-reads the split (partially, at the end).
  return tfds.ReadConfig(shuffle_seed=seed, interleave_cycle_length=1, options=options,
                         try_autocache=False)


def eval_read_config(seed: int) -> tfds.ReadConfig:
  """ReadConfig of `create_eval_iterator`: reading the same split with it (and
  `shuffle_files=False`) yields the raw examples in eval-batch order."""
  return read_config(seed)


def _num_parallel() -> int:
  return tf.data.AUTOTUNE


def process_split(builder: tfds.core.DatasetBuilder, split: str, process_index: int,
                  process_count: int) -> tuple[str, int, int]:
  """(this process's split string, its example count, the max count over processes)."""
  mine = tfds.split_for_jax_process(split, process_index=process_index,
                                    process_count=process_count)
  # The counts of all processes (eval pads every process to the largest).
  splits = tfds.even_splits(split, n=process_count, drop_remainder=False)
  counts = [builder.info.splits[s].num_examples for s in splits]
  return mine, builder.info.splits[mine].num_examples, max(counts)


def _options() -> tf.data.Options:
  options = tf.data.Options()
  options.deterministic = True
  options.experimental_optimization.map_parallelization = True
  return options


def train_dataset(raw: tf.data.Dataset, num_examples: int, params: Params, batch_size: int,
                  start_example: int = 0) -> tf.data.Dataset:
  """Infinite training stream of `batch_size` batches starting at example `start_example`.

  Epoch `e` is `raw` shuffled with seed `(params.seed, e)` (buffer
  `params.shuffle_buffer`); example `n` of the stream gets augmentation seed
  `(params.seed, n)`. So the stream depends only on the position.
  """
  if num_examples <= 0:
    raise ValueError("training split is empty")
  start_epoch, within = divmod(int(start_example), num_examples)
  buffer = max(1, min(params.shuffle_buffer, num_examples))

  def epoch(e):
    seed = tf.bitwise.bitwise_xor(tf.cast(params.seed, tf.int64) * 1_000_003, e)
    shuffled = raw.shuffle(buffer, seed=seed, reshuffle_each_iteration=False)
    return shuffled.enumerate().map(lambda i, ex: (e * num_examples + i, ex))

  ds = tf.data.Dataset.range(start_epoch, 2**62).flat_map(epoch)
  ds = ds.skip(within)  # Still-encoded records: cheap.
  ds = ds.map(lambda i, ex: prepare_example(i, ex, params, train=True,
                                            epoch=i // num_examples),
              num_parallel_calls=_num_parallel(), deterministic=True)
  ds = ds.batch(batch_size, drop_remainder=True)
  return ds.with_options(_options()).prefetch(params.prefetch)


def eval_dataset(raw: tf.data.Dataset, num_examples: int, max_examples: int, params: Params,
                 batch_size: int) -> tuple[tf.data.Dataset, int]:
  """Deterministic eval batches padded to `ceil(max_examples / batch_size)` steps.

  Padding examples are all-zero with `image_valid = False` (and no valid boxes),
  so every process runs the same number of steps.
  """
  num_steps = max(1, math.ceil(max_examples / batch_size))
  ds = raw.enumerate().map(lambda i, ex: prepare_example(i, ex, params, train=False),
                           num_parallel_calls=_num_parallel(), deterministic=True)
  pad = num_steps * batch_size - num_examples
  if pad:
    blank = tf.nest.map_structure(lambda s: tf.zeros(s.shape, s.dtype), ds.element_spec)
    ds = ds.concatenate(tf.data.Dataset.from_tensors(blank).repeat(pad))
  ds = ds.batch(batch_size, drop_remainder=True)
  return ds.with_options(_options()).prefetch(params.prefetch), num_steps


class InputIterator:
  """Iterator of NumPy batches with a checkpointable position.

  `get_state()` returns `{"examples": n}` (examples this process consumed);
  `set_state(state)` rebuilds the stream so the next batch is the one that
  followed position `n`. `stats` accumulates `dropped_objects` (degenerate
  box after augmentation / behind the camera) and `truncated_objects` (beyond
  `max_instances`). Eval iterators also carry `num_steps`.
  """

  def __init__(self, make_dataset: Callable[[int], tf.data.Dataset], batch_size: int,
               num_steps: int | None = None):
    self._make = make_dataset
    self.batch_size = batch_size
    self.num_steps = num_steps
    self._examples = 0
    self._it: Iterator | None = None
    self.stats = {"dropped_objects": 0, "truncated_objects": 0}

  def __iter__(self) -> "InputIterator":
    return self

  def __next__(self) -> dict[str, np.ndarray]:
    if self._it is None:
      self._it = iter(tfds.as_numpy(self._make(self._examples)))
    batch = dict(next(self._it))
    self.stats["dropped_objects"] += int(batch.pop("num_dropped").sum())
    self.stats["truncated_objects"] += int(batch.pop("num_truncated").sum())
    self._examples += self.batch_size
    return batch

  def get_state(self) -> dict[str, int]:
    return {"examples": int(self._examples)}

  def set_state(self, state: Mapping[str, Any]) -> None:
    examples = int(state["examples"])
    if examples < 0 or examples % self.batch_size:
      raise ValueError(f"iterator state {dict(state)} is not a multiple of the per-process "
                       f"batch size {self.batch_size}")
    self._examples = examples
    self._it = None  # Rebuilt lazily at the new position.


def _local_batch_size(global_batch: int, process_count: int) -> int:
  if global_batch % process_count:
    raise ValueError(f"global batch size {global_batch} is not divisible by the "
                     f"{process_count} processes")
  return global_batch // process_count


def dataset_builder(config: ml_collections.ConfigDict, data_dir: str | None = None):
  """The prepared TFDS dataset `config.data.name`, read by name (never imports the builder)."""
  return tfds.builder(config.data.name, data_dir=data_dir or config.data.data_dir)


def with_data_conventions(config: ml_collections.ConfigDict,
                          data_dir: str | None = None) -> ml_collections.ConfigDict:
  """A copy of `config` with the prepared dataset's conventions (`data.conventions`).

  `config.data.nocs_normalization = "auto"` and `config.data.map_alignment =
  "auto"` take what the TFDS build measured and recorded; an explicit value is
  checked against that record. `data.nocs_normalization` and
  `model.nocs_normalization` (the localization's) hold the normalisation, and
  `data.map_alignment` the alignment, so the run's `config.json` does too and the
  predictor and later evals use the same ones.

  Raises:
    conventions.ConventionError: no usable record for `auto`, or a contradiction.
  """
  metadata = dataset_builder(config, data_dir).info.metadata
  record = conventions.recorded_convention(metadata)
  value = conventions.resolve(str(config.data.nocs_normalization), record, config.data.name)
  alignment = conventions.resolve(
      str(config.data.map_alignment),
      conventions.recorded_convention(metadata, conventions.ALIGNMENT_METADATA_KEY),
      config.data.name, conventions.ALIGNMENT_METADATA_KEY)
  if config.model.nocs_normalization not in (conventions.AUTO, config.data.nocs_normalization):
    raise conventions.ConventionError(
        f"config.model.nocs_normalization={config.model.nocs_normalization!r} differs from "
        f"config.data.nocs_normalization={config.data.nocs_normalization!r}; the model must "
        "read NOCS as the data writes it (leave it a reference to data's)")
  resolved = config.copy_and_resolve_references()
  with resolved.unlocked():
    resolved.data.nocs_normalization = value
    resolved.model.nocs_normalization = value
    resolved.data.map_alignment = alignment
  return resolved


def create_train_iterator(config: ml_collections.ConfigDict, *, data_dir: str | None = None,
                          split: str | None = None, process_index: int | None = None,
                          process_count: int | None = None) -> InputIterator:
  """Training iterator over this process's share of `config.data.train_split`.

  Yields process-local batches of `config.batch_size / process_count`
  examples (NumPy; pass them through `make_global`). Infinite.
  """
  params = Params.from_config(config)
  pi = jax.process_index() if process_index is None else process_index
  pc = jax.process_count() if process_count is None else process_count
  builder = dataset_builder(config, data_dir)
  split_name, count, _ = process_split(builder, split or config.data.train_split, pi, pc)
  batch = _local_batch_size(config.batch_size, pc)
  raw = builder.as_dataset(split=split_name, shuffle_files=False, decoders=_decoders(),
                           read_config=read_config(params.seed))
  return InputIterator(lambda start: train_dataset(raw, count, params, batch, start), batch)


def max_objects_per_frame(builder: tfds.core.DatasetBuilder, split: str) -> int:
  """The most objects any frame of `split` has (all processes get the same number).

  From the build's record (`conventions.MAX_OBJECTS_METADATA_KEY`) when there is
  one, else counted over the split (the maps and images are not decoded).
  """
  metadata = builder.info.metadata
  record = dict(metadata.items()).get(conventions.MAX_OBJECTS_METADATA_KEY) if metadata else None
  if isinstance(record, Mapping) and split in record:
    return int(record[split])
  raw = builder.as_dataset(split=split, shuffle_files=False, decoders=_decoders(),
                           read_config=read_config(0))
  counts = raw.map(lambda ex: tf.shape(ex["objects"]["object_id"])[0],
                   num_parallel_calls=_num_parallel())
  return int(counts.reduce(tf.constant(0, tf.int32), tf.maximum))


def eval_max_instances(config: ml_collections.ConfigDict, builder: tfds.core.DatasetBuilder,
                       split: str) -> int:
  """Boxes per eval example: `config.eval.max_instances`, or with 0 the largest frame of
  `split` (at least `config.input.max_instances`, the shapes training compiled), so the
  eval predicts every ground-truth box (as `predict` + `benchmark` do)."""
  cap = int(config.eval.max_instances)
  if cap > 0:
    return cap
  return max(int(config.input.max_instances), max_objects_per_frame(builder, split))


def create_eval_iterator(config: ml_collections.ConfigDict, *, data_dir: str | None = None,
                         split: str | None = None, batch_size: int | None = None,
                         process_index: int | None = None,
                         process_count: int | None = None,
                         max_instances: int | None = None) -> InputIterator:
  """One deterministic pass over this process's share of the eval split.

  Every process yields exactly `iterator.num_steps` batches of
  `config.eval.batch_size / process_count`; padding examples have
  `image_valid = False`. Examples hold `eval_max_instances` boxes (with
  `config.eval.max_instances = 0`, every box of the largest frame), not
  `config.input.max_instances`: training samples a frame's objects, the eval
  scores them all (`max_instances` overrides both). Iterating again after
  exhaustion needs `set_state({"examples": 0})`.
  """
  pi = jax.process_index() if process_index is None else process_index
  pc = jax.process_count() if process_count is None else process_count
  builder = dataset_builder(config, data_dir)
  split = split or config.eval.split
  if max_instances is None:
    max_instances = eval_max_instances(config, builder, split)
  params = dataclasses.replace(Params.from_config(config), max_instances=int(max_instances))
  split_name, count, max_count = process_split(builder, split, pi, pc)
  batch = _local_batch_size(batch_size or config.eval.batch_size, pc)
  raw = builder.as_dataset(split=split_name, shuffle_files=False, decoders=_decoders(),
                           read_config=read_config(params.seed))
  ds, num_steps = eval_dataset(raw, count, max_count, params, batch)

  def make(start):
    return ds.skip(start // batch)

  return InputIterator(make, batch, num_steps=num_steps)


def make_global(batch: Mapping[str, np.ndarray], sharding: Any) -> dict[str, Any]:
  """Process-local NumPy batch -> global `jax.Array`s (host-only keys stay NumPy).

  Args:
    batch: one process-local batch (leading axis = local batch).
    sharding: a `jax.sharding.Sharding` for every entry (e.g.
      `NamedSharding(mesh, P("data"))`), or a mapping key -> sharding.

  Returns:
    The batch with every device entry a global array of leading size
    `local batch * process_count`.
  """
  out = {}
  for key, value in batch.items():
    if key in HOST_KEYS:
      out[key] = value
      continue
    s = sharding[key] if isinstance(sharding, Mapping) else sharding
    out[key] = jax.make_array_from_process_local_data(s, np.asarray(value))
  return out
