"""NOCS and instance maps from depth + intrinsics + canonical 3D boxes (paper §3).

The one implementation used by `tools/prepare_nocs` (real RGB-D data) and by
the synthetic generator (rendered depth + rendered instance ids), so the
release path is exercised on every build.

Algorithm (`compute_maps`), for a full-resolution depth map `(H, W)`:

  1. Every pixel with finite depth > 0 is lifted to the camera frame at its
     pixel centre (`geometry.unproject`, pixel-centre convention of
     `geometry.cameras`).
  2. Ownership. With an instance mask, a point belongs to the object whose
     `object_id` the mask holds there *and* only if it lies inside that
     object's box (grown by `box_margin * ||size||` on every side), so mask
     bleed onto the background never gets NOCS (paper: "using its 3D bounding
     box and instance mask"). Without a mask, a point belongs to the object
     whose (grown) box contains it; among several, the nearest box centre
     wins; in none, it is background.
  3. NOCS of owned points by `geometry.nocs_from_camera` (paper eq. 1,
     `normalization` switch), quantised to uint16 (`release.raw_from_nocs`).
  4. Points are splatted into the map at `downscale d` (map pixel
     `(floor(v / d), floor(u / d))` of their projection: block-centred maps,
     `geometry.MAP_ALIGNMENTS`); where several land in one map pixel the
     nearest (smallest depth) wins (z-buffer), so with `d = 1` each pixel
     keeps its own point. With `d > 1` the winner is anywhere in its block,
     not at its centre: the build's alignment measurement sees such maps as
     block-centred on average (within a fraction of a pixel), not exactly.
  5. Instance map: with a mask, the mask sampled (nearest) at the map pixel
     centres `(d (j + .5), d (i + .5))`; mask ids that are not objects of the
     frame become unknown (65535). Without a mask, the owner of the winning
     point (0 = background); map pixels that received no depth point at all
     are unknown (65535): with sparse depth we cannot tell object from
     background there. A NOCS pixel is valid only where its point's owner
     equals the instance id of the map pixel (NOCS can be sparse inside a
     mask; never outside it).

Canonical orientation (paper §3.2, appendix "Canonical orientation
labeling"): source datasets orient boxes differently. `OrientationOffsets`
holds the one table `(source subset, category) -> offset O` plus per-instance
overrides; `R_canonical = R_source @ O` (O maps canonical object coordinates
to source object coordinates, `x_src = O x_canon`) and
`size_canonical = |O|^T size_source`. Offsets must be signed permutation
matrices (the six-orientations-of-a-box labelling of the paper), which keeps
the boxes tight.
"""

import dataclasses
import json
import logging
import math
import pathlib
from typing import Any

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data import categories
from nocsformer_jax.data import release
from nocsformer_jax.data import validation

_LOG = logging.getLogger(__name__)

DEFAULT_BOX_MARGIN = 0.01  # Fraction of the box diagonal added on every side.

# Frame conversions used to fill the offsets table (canonical -> source axes,
# `x_src = O x_canon`; canonical = +X front, +Y left, +Z up).
IDENTITY = np.eye(3)
# Source frame with +Y up and +X front (e.g. NOCS-style Y-up object frames).
Y_UP_TO_Z_UP = np.array([[1., 0., 0.], [0., 0., 1.], [0., -1., 0.]])
# Camera-style object frame: +X right (width), +Y down (height), +Z front
# (length), as in Omni3D-style boxes (dimensions W, H, L along X, Y, Z).
CAMERA_STYLE_TO_Z_UP = np.array([[0., -1., 0.], [0., 0., -1.], [1., 0., 0.]])
# Turns about the canonical +Z (up) axis, for flipped fronts.
YAW_90 = np.array([[0., -1., 0.], [1., 0., 0.], [0., 0., 1.]])
YAW_180 = np.array([[-1., 0., 0.], [0., -1., 0.], [0., 0., 1.]])

WILDCARD = "*"

# THE table (source subset, category) -> offset. Category "*" applies to
# every category of the subset that has no row of its own. The paper does not
# publish its offsets (they came from manual labelling), so only rows that
# follow from a format definition are built in; add dataset rows here (or load
# them with `OrientationOffsets.from_json`). The synthetic scenes are modelled
# in the canonical frame.
CANONICAL_OFFSETS: dict[tuple[str, str], np.ndarray] = {
    ("synthetic", WILDCARD): IDENTITY,
}


def check_offset(o: Any, what: str) -> np.ndarray:
  o = np.asarray(o, np.float64)
  err = geometry.rotation_error(o)
  if err is not None:
    raise ValueError(f"orientation offset {what}: {err}")
  if not np.allclose(np.abs(o).sum(0), 1.0, atol=1e-6) or not np.allclose(
      np.abs(o).max(0), 1.0, atol=1e-6):
    raise ValueError(f"orientation offset {what} is not a signed permutation matrix "
                     "(a box re-orientation must map box axes onto box axes)")
  return np.round(o)


def _subset_key(subset: str) -> str:
  try:
    return release.canonical_subset(subset)
  except release.ReleaseError:
    return subset


@dataclasses.dataclass
class OrientationOffsets:
  """Canonical-orientation offsets: table + per-instance overrides.

  Attributes:
    table: `(subset, category) -> (3, 3)` offset (category `"*"` = any).
    instances: `(subset, frame omninocs_name, object_id) -> (3, 3)` overrides
      (intra-dataset inconsistency, e.g. Hypersim); win over the table.
  """
  table: dict[tuple[str, str], np.ndarray] = dataclasses.field(
      default_factory=lambda: dict(CANONICAL_OFFSETS))
  instances: dict[tuple[str, str, int], np.ndarray] = dataclasses.field(default_factory=dict)

  def __post_init__(self):
    self.table = {(_subset_key(s), c if c == WILDCARD else categories.normalize_name(c)):
                  check_offset(o, f"({s}, {c})") for (s, c), o in self.table.items()}
    self.instances = {(_subset_key(s), f, int(i)): check_offset(o, f"({s}, {f}, {i})")
                      for (s, f, i), o in self.instances.items()}

  def offset(self, subset: str, category: str, frame_name: str | None = None,
             object_id: int | None = None) -> np.ndarray:
    """The offset for one object: instance override > (subset, category) > (subset, "*") > I."""
    subset = _subset_key(subset)
    if frame_name is not None and object_id is not None:
      key = (subset, frame_name, int(object_id))
      if key in self.instances:
        return self.instances[key]
    for key in ((subset, categories.normalize_name(category)), (subset, WILDCARD)):
      if key in self.table:
        return self.table[key]
    return IDENTITY

  def apply(self, obj: release.ObjectAnnotation, subset: str,
            frame_name: str | None = None) -> release.ObjectAnnotation:
    """`obj` re-oriented to the canonical frame (rotation and size)."""
    o = self.offset(subset, obj.category, frame_name, obj.object_id)
    return apply_offset(obj, o)

  @classmethod
  def from_json(cls, path: Any, include_defaults: bool = True) -> "OrientationOffsets":
    """Loads `{"table": [{subset, category, rotation}], "instances": [{subset, frame, object_id, rotation}]}`."""
    with open(path, "r", encoding="utf-8") as f:
      d = json.load(f)
    table = dict(CANONICAL_OFFSETS) if include_defaults else {}
    for row in d.get("table", []):
      table[(row["subset"], row["category"])] = np.asarray(row["rotation"], np.float64)
    instances = {(row["subset"], row["frame"], int(row["object_id"])):
                 np.asarray(row["rotation"], np.float64) for row in d.get("instances", [])}
    return cls(table=table, instances=instances)


def apply_offset(obj: release.ObjectAnnotation, offset: Any) -> release.ObjectAnnotation:
  """`R @ O`, `|O|^T size`: the same box described in the re-oriented object frame."""
  o = check_offset(offset, f"for object {obj.object_id}")
  return dataclasses.replace(
      obj, rotation=np.asarray(obj.rotation, np.float64) @ o,
      size=np.abs(o).T @ np.asarray(obj.size, np.float64))


def map_size(image_hw: tuple[int, int], downscale: float) -> tuple[int, int]:
  """Map size at `downscale`: `(floor(H / d), floor(W / d))`."""
  return (int(math.floor(image_hw[0] / downscale + 1e-6)),
          int(math.floor(image_hw[1] / downscale + 1e-6)))


def compute_maps(depth: np.ndarray, intrinsics: Any, objects: list[release.ObjectAnnotation],
                 instance_mask: np.ndarray | None = None, *, downscale: float = 1.0,
                 normalization: str = "diagonal",
                 box_margin: float = DEFAULT_BOX_MARGIN) -> tuple[np.ndarray, np.ndarray]:
  """NOCS + instance maps of one frame (algorithm in the module doc).

  Args:
    depth: `(H, W)` depth (camera Z, metres); 0 / NaN / Inf = no depth.
    intrinsics: `[fx, fy, cx, cy]` (or dict / 3x3) of the `(H, W)` image.
    objects: boxes in the canonical object frame (offsets already applied).
    instance_mask: optional `(H, W)` integer map of object ids (0 background,
      65535 unknown).
    downscale: image resolution / map resolution (>= 1).
    normalization: `"diagonal"` (paper) or `"per_axis"`.
    box_margin: box growth on every side, as a fraction of its diagonal.

  Returns:
    `nocs_raw` uint16 `(h, w, 4)` (X, Y, Z, valid) and `instances` uint16
    `(h, w)`, with `(h, w) = map_size((H, W), downscale)`.
  """
  depth = np.asarray(depth, np.float64)
  if depth.ndim != 2:
    raise ValueError(f"depth must be (H, W), got {depth.shape}")
  if downscale < 1:
    raise ValueError(f"downscale must be >= 1, got {downscale}")
  big_h, big_w = depth.shape
  h, w = map_size(depth.shape, downscale)
  ids = np.asarray([o.object_id for o in objects], np.int64)
  if len(set(ids.tolist())) != len(ids):
    raise ValueError(f"duplicate object ids {ids.tolist()}")
  if instance_mask is not None:
    instance_mask = np.asarray(instance_mask)
    if instance_mask.shape != depth.shape:
      raise ValueError(f"instance mask {instance_mask.shape} must match depth {depth.shape}")

  rows, cols = np.nonzero(np.isfinite(depth) & (depth > 0))
  z = depth[rows, cols]
  uv = np.stack([cols + geometry.PIXEL_CENTER_OFFSET, rows + geometry.PIXEL_CENTER_OFFSET], -1)
  points = geometry.unproject(uv, z, intrinsics)  # (N, 3)

  num = len(z)
  owner = np.full(num, -1, np.int64)  # Index into objects; -1 = none.
  if objects:
    rot = np.stack([np.asarray(o.rotation, np.float64) for o in objects])  # (K, 3, 3)
    trans = np.stack([np.asarray(o.translation, np.float64) for o in objects])  # (K, 3)
    size = np.stack([np.asarray(o.size, np.float64) for o in objects])  # (K, 3)
    half = size / 2 + box_margin * np.linalg.norm(size, axis=-1, keepdims=True)
    if instance_mask is not None:
      # Each object tests only the points its mask id names (ids are unique): the
      # background and the other objects' pixels need no box test.
      point_ids = instance_mask[rows, cols].astype(np.int64)
      for k in range(len(objects)):
        sel = np.nonzero(point_ids == ids[k])[0]
        local = (points[sel] - trans[k]) @ rot[k]  # R^T (x - t), row-wise.
        owner[sel[np.all(np.abs(local) <= half[k], axis=-1)]] = k
    else:
      local = np.einsum("knj,kji->kni", points[None] - trans[:, None], rot)  # R^T (x - t)
      inside = np.all(np.abs(local) <= half[:, None], axis=-1)  # (K, N)
      dist = np.linalg.norm(points[None] - trans[:, None], axis=-1)  # (K, N)
      dist = np.where(inside, dist, np.inf)
      k_of = np.argmin(dist, axis=0)
      owner = np.where(np.isfinite(dist[k_of, np.arange(num)]), k_of, -1)
    nocs = np.zeros((num, 3))
    for k in range(len(objects)):
      sel = owner == k
      if sel.any():
        nocs[sel] = geometry.nocs_from_camera(points[sel], rot[k], trans[k], size[k],
                                              normalization)
  else:
    nocs = np.zeros((num, 3))

  # Splat with a z-buffer: per map cell keep the nearest point.
  mr = np.floor(uv[:, 1] / downscale).astype(np.int64)
  mc = np.floor(uv[:, 0] / downscale).astype(np.int64)
  keep = (mr < h) & (mc < w)
  cell = (mr * w + mc)[keep]
  idx = np.nonzero(keep)[0]
  order = np.lexsort((z[idx], cell))  # By cell, then depth.
  cell, idx = cell[order], idx[order]
  first = np.unique(cell, return_index=True)[1]
  win_cell, win = cell[first], idx[first]

  obj_id_of = np.concatenate([ids, [0]])  # owner -1 -> background id 0.
  if instance_mask is not None:
    # Nearest sample of the mask at the map pixel centres.
    vi = np.minimum(np.floor((np.arange(h) + 0.5) * downscale).astype(np.int64), big_h - 1)
    uj = np.minimum(np.floor((np.arange(w) + 0.5) * downscale).astype(np.int64), big_w - 1)
    instances = instance_mask[vi[:, None], uj[None, :]].astype(np.int64)
    unlisted = (instances != release.BACKGROUND_ID) & (instances != release.UNKNOWN_ID) & (
        ~np.isin(instances, ids))
    instances[unlisted] = release.UNKNOWN_ID
    instances = instances.reshape(-1)
  else:
    instances = np.full(h * w, release.UNKNOWN_ID, np.int64)
    instances[win_cell] = obj_id_of[owner[win]]

  valid = np.zeros(h * w, bool)
  values = np.zeros((h * w, 3))
  win_owner = owner[win]
  good = (win_owner >= 0) & (obj_id_of[win_owner] == instances[win_cell])
  valid[win_cell[good]] = True
  values[win_cell[good]] = nocs[win[good]]
  raw = release.raw_from_nocs(values.reshape(h, w, 3), valid.reshape(h, w))
  return raw, instances.reshape(h, w).astype(np.uint16)


def prepare_frame(root: Any, frame: release.Frame, depth: np.ndarray,
                  instance_mask: np.ndarray | None = None, *,
                  offsets: OrientationOffsets | None = None, normalization: str = "diagonal",
                  box_margin: float = DEFAULT_BOX_MARGIN) -> release.Frame:
  """Canonicalises the frame's boxes, computes its maps and writes them under root.

  `frame.objects` are in the source dataset's orientation; the returned frame
  holds the canonical boxes (write it with `release.write_metadata`).
  `frame.nocs_image_downscale` sets the map resolution; `frame.image_size`
  defaults to the depth size.

  Raises:
    release.ReleaseError: naming the frame, for an empty category, a depth map of the
      wrong size, or metadata that breaks the release rules
      (`validation.check_frame_metadata`: NaN/Inf, non-orthonormal rotation, size <= 0,
      object_id out of range, ...); nothing is written then.
  """
  offsets = OrientationOffsets() if offsets is None else offsets
  objects = []
  for obj in frame.objects:
    category = categories.category_name(obj.category)
    if not category:
      raise release.ReleaseError(f"frame {frame.omninocs_name!r}: object {obj.object_id} has "
                                 f"an empty category name {obj.category!r}")
    objects.append(dataclasses.replace(offsets.apply(obj, frame.subset, frame.omninocs_name),
                                       category=category))
  depth = np.asarray(depth)
  image_size = frame.image_size or tuple(depth.shape[:2])
  if tuple(depth.shape[:2]) != tuple(image_size):
    raise release.ReleaseError(f"frame {frame.omninocs_name!r}: depth is {depth.shape[:2]}, "
                               f"image_size is {tuple(image_size)}")
  out = dataclasses.replace(frame, objects=objects, image_size=tuple(int(v) for v in image_size))
  # The release rules on the canonical boxes, before any map is computed or written: a NaN
  # translation or a non-orthonormal rotation would otherwise give a garbage map silently.
  problems = validation.check_frame_metadata(out)
  if problems:
    raise release.ReleaseError(f"frame {frame.omninocs_name!r}: " + "; ".join(problems))
  try:
    raw, inst = compute_maps(depth, frame.intrinsics, objects, instance_mask,
                             downscale=frame.nocs_image_downscale, normalization=normalization,
                             box_margin=box_margin)
  except ValueError as e:
    raise release.ReleaseError(f"frame {frame.omninocs_name!r}: {e}") from None
  release.write_frame_maps(root, out, raw, inst)
  empty = [obj.object_id for obj in objects if not np.any(inst == obj.object_id)]
  if empty:  # Kept (the box is still a label), but the NOCS and mask targets are empty.
    _LOG.warning("frame %r: object(s) %s have no pixel in the maps (no valid depth inside "
                 "the box, or an empty mask)", frame.omninocs_name, empty)
  return out


def read_depth(path: Any, depth_scale: float | None = None) -> np.ndarray:
  """Depth in metres: `.npy` x depth_scale (default 1) or 16-bit PNG x depth_scale (default 1e-3)."""
  import cv2  # Local: only the file readers need OpenCV.
  path = pathlib.Path(path)
  if path.suffix == ".npy":
    return np.load(path).astype(np.float64) * (1.0 if depth_scale is None else depth_scale)
  depth_scale = 0.001 if depth_scale is None else depth_scale
  image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
  if image is None:
    raise release.ReleaseError(f"cannot read depth {str(path)!r}")
  if image.ndim != 2:
    raise release.ReleaseError(f"depth {str(path)!r} has shape {image.shape}, expected (H, W)")
  return image.astype(np.float64) * depth_scale


def read_mask(path: Any) -> np.ndarray:
  """Instance-id mask (single-channel 8/16-bit PNG or `.npy`)."""
  import cv2
  path = pathlib.Path(path)
  if path.suffix == ".npy":
    return np.load(path)
  image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
  if image is None or image.ndim != 2:
    raise release.ReleaseError(f"cannot read single-channel mask {str(path)!r}")
  return image
