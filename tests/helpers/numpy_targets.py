"""A NumPy reference of the input pipeline's per-object targets (`compute_targets_tf`).

Built on `nocsformer_jax.geometry` (RoI grid, map pixel shift, ray rotation,
projection) rather than on the TF code's own spelling of those conventions, so the
parity test in tests/input_pipeline_test.py checks one against the other.
"""

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.input_pipeline.targets import MIN_BOX_SIZE
from nocsformer_jax.input_pipeline.targets import NOCS_MAX
from nocsformer_jax.input_pipeline.targets import UNKNOWN_ID


def _sample_maps(grid_uv: np.ndarray, object_ids: np.ndarray, has_mask: np.ndarray,
                 nocs_raw: np.ndarray, instances: np.ndarray, downscale: float,
                 alignment: str = "block") -> dict[str, np.ndarray]:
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
                    translation, size, box2d, has_mask, scale, offset, visible,
                    params, selection_keys=None, data_normalization=None,
                    data_alignment=None) -> dict[str, np.ndarray]:
  """`targets.compute_targets_tf` in NumPy on `geometry`, for one augmented example.

  Args:
    intrinsics: `(4,)` full-res `[fx, fy, cx, cy]`.
    downscale: image resolution / map resolution.
    nocs_raw: `(h, w, 4)` uint16 NOCS map as released.
    instances: `(h, w)` (or `(h, w, 1)`) uint16 instance map.
    category, object_id: `(N,)` ints; rotation `(N, 3, 3)`; translation, size
      `(N, 3)`; box2d `(N, 4)` full-res pixels; has_mask `(N,)` bool.
    scale: `(sx, sy)` resize factors; offset: `(ox, oy)` crop offset in
      resized pixels; visible: `(vw, vh)` extent of the image on the canvas.
    params: pipeline settings.
    data_normalization, data_alignment: the example's conventions (None: the run's,
      `params`); the NOCS targets are in `params.nocs_normalization`.
    selection_keys: `(N,)` floats, or None (= zeros). When more than
      `max_instances` objects are usable, those with the smallest keys are
      kept (ties and None: the first in file order), in file order. Training
      passes `selection_keys(frame_id, N, epoch)`, so each epoch trains on
      another subset.

  Returns:
    Dict with the per-object entries of the batch dict (the input_pipeline docstring) for one
    example, `intrinsics (4,)` of the model input, and the counters
    `num_dropped`, `num_truncated` (int32 scalars).
  """
  r_max, s = params.max_instances, params.roi_output_size
  data_normalization = data_normalization or params.nocs_normalization
  data_alignment = data_alignment or params.map_alignment
  sx, sy = (float(v) for v in scale)
  ox, oy = (float(v) for v in offset)
  vw, vh = (float(v) for v in visible)
  k_in = np.asarray(geometry.scale_intrinsics(np.asarray(intrinsics, np.float64), sx, sy))
  k_in = k_in - np.asarray([0.0, 0.0, ox, oy])
  instances = np.asarray(instances).reshape(np.shape(instances)[:2])
  n = len(object_id)
  boxes = np.asarray(box2d, np.float64).reshape(n, 4) * [sx, sy, sx, sy] - [ox, oy, ox, oy]
  boxes = np.clip(boxes, 0.0, [vw, vh, vw, vh])
  translation = np.asarray(translation, np.float64).reshape(n, 3)
  good = ((boxes[:, 2] - boxes[:, 0] >= MIN_BOX_SIZE) &
          (boxes[:, 3] - boxes[:, 1] >= MIN_BOX_SIZE) & (translation[:, 2] > 0))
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
      "nocs_per_axis": np.bool_(data_normalization == "per_axis"),
      "map_subsample": np.bool_(data_alignment == "subsample"),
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
                         data_alignment)
  # The data's NOCS in the run's normalisation.
  converted = geometry.convert_nocs(sampled["nocs"].reshape(m, s * s, 3), out["size"][:m],
                                    data_normalization, params.nocs_normalization)
  sampled["nocs"] = np.where(sampled["nocs_valid"][..., None],
                             converted.reshape(m, s, s, 3), 0.0)
  for key, value in sampled.items():
    out[key][:m] = value
  return out
