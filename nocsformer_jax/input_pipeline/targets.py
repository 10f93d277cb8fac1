"""Per-object training targets on the RoI grid, in TF graph ops (run inside tf.data).

`compute_targets_tf` spells the conventions of `nocsformer_jax.geometry` in TF ops (the
package docstring says how the cells sample the released maps); the tests check it against
a NumPy reference built on `geometry` and against targets written out by hand.
"""

import tensorflow as tf

from nocsformer_jax import geometry
from nocsformer_jax.data import categories

from nocsformer_jax.input_pipeline.settings import Params

UNKNOWN_ID = 65535  # Instance-map label "unknown" (release format, SPEC §3).
NOCS_MAX = 65535.0  # uint16 value of NOCS coordinate 1.0.
# Boxes narrower or shorter than this (pixels, after augmentation) are dropped: their RoI
# grid would sample less than a pixel.
MIN_BOX_SIZE = 1.0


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
      "nocs_per_axis": (tf.bool, ()),
      "map_subsample": (tf.bool, ()),
  }


def subset_conventions_tf(subset, params: Params) -> tuple[tf.Tensor, tf.Tensor]:
  """`(per_axis, subsample)` bool scalars: the example's NOCS normalisation and map
  alignment (`params.subset_conventions`; the run's for a subset not listed or None)."""
  per_axis = tf.constant(params.nocs_normalization == "per_axis")
  subsample = tf.constant(params.map_alignment == "subsample")
  if subset is None or not params.subset_conventions:
    return per_axis, subsample
  names, norms, aligns = zip(*params.subset_conventions)
  same = tf.equal(tf.reshape(subset, []), tf.constant(names))
  listed = tf.reduce_any(same)
  return (tf.where(listed, tf.reduce_any(same & tf.constant([v == "per_axis" for v in norms])),
                   per_axis),
          tf.where(listed, tf.reduce_any(same & tf.constant([v == "subsample" for v in aligns])),
                   subsample))


def category_ids(names: tf.Tensor) -> tf.Tensor:
  """`(N,)` stored category names (tf.string) -> `(N,)` int32 batch ids: the index in
  `data.categories.CATEGORIES`, `categories.OTHER_ID` for a name the table does not know."""
  table = tf.constant(categories.CATEGORIES)
  same = tf.equal(tf.reshape(names, [-1, 1]), table[None, :])
  return tf.where(tf.reduce_any(same, axis=1),
                  tf.cast(tf.argmax(tf.cast(same, tf.int32), axis=1), tf.int32),
                  tf.constant(categories.OTHER_ID, tf.int32))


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
                       params: Params, selection_keys=None, subset=None) -> dict[str, tf.Tensor]:
  """Per-object targets of one augmented example, padded to `max_instances` (TF tensors).

  The conventions it spells out in TF (RoI grid, pixel centres, map downscale,
  `ray_rotation`) are those of `nocsformer_jax.geometry`.

  Args:
    intrinsics: `(4,)` full-res `[fx, fy, cx, cy]`.
    downscale: image resolution / map resolution.
    nocs_raw: `(h, w, 4)` uint16 NOCS map as released.
    instances: `(h, w, 1)` uint16 instance map.
    category, object_id: `(N,)` ints; rotation `(N, 3, 3)`; translation, size
      `(N, 3)`; box2d `(N, 4)` full-res pixels; has_mask `(N,)` bool.
    scale: `(sx, sy)` resize factors; offset: `(ox, oy)` crop offset in
      resized pixels; visible: `(vw, vh)` extent of the image on the canvas.
    params: pipeline settings.
    selection_keys: `(N,)` floats, or None. When more than `max_instances`
      objects are usable, those with the smallest keys are kept (ties and None:
      the first in file order), in file order. Training passes
      `augmentation.selection_keys(frame_id, N, epoch)`, so each epoch trains on
      another subset.
    subset: the example's subset name (tf.string scalar), whose conventions
      (`subset_conventions_tf`) say where its maps sit on the image and how its
      NOCS are normalised; the NOCS targets are in the run's normalisation
      (`params.nocs_normalization`, converted as `geometry.convert_nocs`).

  Returns:
    Dict with the per-object entries of the batch dict (package docstring) for one
    example, `intrinsics (4,)` of the model input, the counters `num_dropped`,
    `num_truncated` (int32 scalars) and the example's conventions `nocs_per_axis`,
    `map_subsample` (bool scalars).
  """
  f64 = tf.float64
  data_per_axis, subsample = subset_conventions_tf(subset, params)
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
  boxes = tf.clip_by_value(boxes, 0.0, tf.stack([vis[0], vis[1], vis[0], vis[1]]))
  t_all = tf.reshape(tf.cast(translation, f64), [n, 3])
  good = ((boxes[:, 2] - boxes[:, 0] >= MIN_BOX_SIZE) &
          (boxes[:, 3] - boxes[:, 1] >= MIN_BOX_SIZE) & (t_all[:, 2] > 0))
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
  shift = tf.where(subsample, 0.5 - 0.5 / d, tf.zeros([], f64))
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
  # Bilinear between map pixel centres, renormalised over the four neighbours that are
  # valid NOCS of this object (other objects and the background never leak in).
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
  # The data's normalisation -> the run's (geometry.convert_nocs, spelled in TF).
  obj_size = tf.gather(tf.reshape(tf.cast(size, f64), [n, 3]), kept)
  diagonal = tf.broadcast_to(tf.norm(obj_size, axis=-1, keepdims=True), tf.shape(obj_size))
  run_per_axis = params.nocs_normalization == "per_axis"
  run_scale = obj_size if run_per_axis else diagonal
  ratio = tf.cast(tf.where(data_per_axis, obj_size, diagonal) / run_scale, tf.float32)
  converted = (nocs - 0.5) * ratio[:, None, None, :] + 0.5
  nocs = tf.where(tf.equal(data_per_axis, run_per_axis), nocs, converted)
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
      "size": padded(obj_size, tf.float32),
      "rotation": padded(rot, tf.float32, eye),
      "rotation_allo": padded(rot_allo, tf.float32, eye),
      "translation": padded(t, tf.float32),
      "centroid_2d": padded(centroid, tf.float32),
      "num_dropped": tf.cast(n - num_good, tf.int32),
      "num_truncated": tf.cast(tf.maximum(num_good - r_max, 0), tf.int32),
      "nocs_per_axis": data_per_axis,
      "map_subsample": subsample,
  }
