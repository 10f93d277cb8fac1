"""Per-object training targets on the RoI grid, in NumPy (the reference) and in TF graph ops.

`compute_targets` is built on `nocsformer_jax.geometry`; `compute_targets_tf` is the same
maths in TF ops (runs without the GIL inside tf.data); the tests check the two agree on
every output. `config.input.targets_impl` picks one (the package docstring says how
the cells sample the released maps).
"""


import numpy as np
import tensorflow as tf

from nocsformer_jax import geometry

from nocsformer_jax.input_pipeline.settings import Params

UNKNOWN_ID = 65535  # Instance-map label "unknown" (release format, SPEC §3).
NOCS_MAX = 65535.0  # uint16 value of NOCS coordinate 1.0.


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


def target_signature(params: Params) -> dict[str, tuple[tf.DType, tuple[int, ...]]]:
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
