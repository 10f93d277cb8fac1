"""Oriented 3D boxes: corners and exact intersection-over-union.

A box is `(rotation (3, 3), translation (3,), size (3,))`: centre `t`, full
extents `size` along the object axes, `x_cam = R x_obj + t` (SPEC §2).

Corner order: corner `k` has object-frame signs
`((k >> 2) & 1, (k >> 1) & 1, k & 1)` on (X, Y, Z), 0 -> -size/2, 1 -> +size/2.
So corner 0 is (-,-,-), corner 7 is (+,+,+), and the +X (front) face is
corners 4..7. `BOX_EDGES` and `BOX_FACES` use these indices.

`iou_3d` is exact: the intersection of two boxes is a convex polytope whose
vertices are the corners of each box inside the other and the points where an
edge of one crosses a face plane of the other; its volume is that of their
convex hull (Qhull), all in float64 and in A's own frame (so the result is
invariant to a common rigid transform and unaffected by large coordinates).
Coplanar faces, containment and touching boxes are handled by a scale-relative
tolerance; zero-volume boxes give 0.
"""

from typing import Any

import numpy as np
from scipy import spatial

_SIGNS = np.array([[(k >> 2) & 1, (k >> 1) & 1, k & 1] for k in range(8)], np.float64) * 2 - 1

# Twelve edges (pairs of corners that differ in one axis).
BOX_EDGES = tuple((a, b) for a in range(8) for b in range(a + 1, 8)
                  if bin(a ^ b).count("1") == 1)

# Six faces as corner loops, counter-clockwise seen from outside:
# -X, +X, -Y, +Y, -Z, +Z.
BOX_FACES = ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4),
             (1, 5, 7, 3))


def box_corners(rotation: Any, translation: Any, size: Any) -> np.ndarray:
  """`(..., 8, 3)` corners of boxes `rotation (..., 3, 3)`, `translation (..., 3)`, `size (..., 3)`."""
  rotation = np.asarray(rotation, np.float64)
  translation = np.asarray(translation, np.float64)
  size = np.asarray(size, np.float64)
  local = _SIGNS * (size[..., None, :] / 2)
  return local @ np.swapaxes(rotation, -1, -2) + translation[..., None, :]


def box_volume(size: Any) -> float:
  return float(np.prod(np.asarray(size, np.float64)))


# Corner index pairs of the twelve edges as arrays, for the vectorised edge / plane cuts.
_EDGE_START = np.array([a for a, _ in BOX_EDGES])
_EDGE_END = np.array([b for _, b in BOX_EDGES])


def _edge_plane_cuts(corners: np.ndarray, normals: np.ndarray, offsets: np.ndarray,
                     eps: float) -> np.ndarray:
  """Points where the box edges `corners (8, 3)` cross the planes `normals (P, 3) . x =
  offsets (P,)` strictly between their ends (`(K, 3)`; an end on a plane is a corner)."""
  dist = corners @ normals.T - offsets  # (8, P)
  d0, d1 = dist[_EDGE_START], dist[_EDGE_END]  # (12, P)
  edge, plane = np.nonzero(((d0 < -eps) & (d1 > eps)) | ((d0 > eps) & (d1 < -eps)))
  s = d0[edge, plane] / (d0[edge, plane] - d1[edge, plane])
  p, q = corners[_EDGE_START[edge]], corners[_EDGE_END[edge]]
  return p + s[:, None] * (q - p)


def intersection_volume(rot_a, t_a, size_a, rot_b, t_b, size_b) -> float:
  """Exact volume of the intersection of two oriented boxes (float64).

  The intersection is a convex polytope whose vertices are corners of one box inside the
  other and points where an edge of one box crosses a face plane of the other; its volume
  is that of their convex hull (Qhull), computed without Python loops over faces or
  vertices (`bench/iou_3d.py` measures it against SciPy's halfspace intersection).
  """
  rot_a, t_a, size_a, rot_b, t_b, size_b = (
      np.asarray(x, np.float64) for x in (rot_a, t_a, size_a, rot_b, t_b, size_b))
  if np.any(size_a <= 0) or np.any(size_b <= 0):
    return 0.0
  # Work in A's frame: A is axis-aligned and centred at the origin.
  rot_ba = rot_a.T @ rot_b
  t_ba = rot_a.T @ (t_b - t_a)
  half_a, half_b = size_a / 2, size_b / 2
  if np.linalg.norm(t_ba) >= np.linalg.norm(half_a) + np.linalg.norm(half_b):
    return 0.0
  scale = max(np.abs(half_a).max(), np.abs(half_b).max(), np.abs(t_ba).max())
  eps = 1e-12 * scale
  corners_a = _SIGNS * half_a
  # B's corners from its face planes (below), not as R (+-h) + t: the two differ by ~1e-7
  # of the size for a float32 rotation (orthonormal to ~1e-7), and a corner outside
  # its own box's planes would be dropped as outside B. For an orthonormal R, inv(R) = R^T.
  corners_b = (_SIGNS * half_b) @ np.linalg.inv(rot_ba) + t_ba
  # Face planes n . x = c, outward normals: A's are the axes; B's its rotated axes.
  normals_a = np.concatenate([np.eye(3), -np.eye(3)])
  offsets_a = np.concatenate([half_a, half_a])
  normals_b = np.concatenate([rot_ba.T, -rot_ba.T])
  offsets_b = normals_b @ t_ba + np.concatenate([half_b, half_b])
  points = np.concatenate([corners_a, corners_b,
                           _edge_plane_cuts(corners_a, normals_b, offsets_b, eps),
                           _edge_plane_cuts(corners_b, normals_a, offsets_a, eps)])
  inside = (np.all(points @ normals_a.T - offsets_a <= eps, axis=1)
            & np.all(points @ normals_b.T - offsets_b <= eps, axis=1))
  points = points[inside]
  if len(points) < 4:
    return 0.0
  centred = points - points.mean(axis=0)
  # Touching boxes (a face, an edge or a corner in common) leave a flat set: volume 0.
  # Qhull would stop on it ("initial simplex is flat"), so it is not asked.
  if np.linalg.svd(centred, compute_uv=False)[-1] <= 1e-9 * scale:
    return 0.0
  try:
    volume = spatial.ConvexHull(centred).volume
  except spatial.QhullError:  # Flat to Qhull's own tolerance.
    return 0.0
  return min(float(volume), float(np.prod(size_a)), float(np.prod(size_b)))


def iou_3d(rot_a, t_a, size_a, rot_b, t_b, size_b) -> float:
  """Exact oriented 3D IoU in [0, 1]; 0 for disjoint, touching or zero-volume boxes."""
  vol_a = box_volume(size_a) if np.all(np.asarray(size_a) > 0) else 0.0
  vol_b = box_volume(size_b) if np.all(np.asarray(size_b) > 0) else 0.0
  if vol_a <= 0 or vol_b <= 0:
    return 0.0
  inter = intersection_volume(rot_a, t_a, size_a, rot_b, t_b, size_b)
  union = vol_a + vol_b - inter
  return float(np.clip(inter / union, 0.0, 1.0)) if union > 0 else 0.0


def iou_3d_matrix(boxes_a: dict[str, Any], boxes_b: dict[str, Any]) -> np.ndarray:
  """Pairwise exact 3D IoU.

  Args:
    boxes_a: `{"rotation": (N, 3, 3), "translation": (N, 3), "size": (N, 3)}`.
    boxes_b: the same with M boxes.

  Returns:
    `(N, M)` float64 IoU matrix.
  """
  ra, ta, sa = (np.asarray(boxes_a[k], np.float64) for k in ("rotation", "translation", "size"))
  rb, tb, sb = (np.asarray(boxes_b[k], np.float64) for k in ("rotation", "translation", "size"))
  out = np.zeros((len(ta), len(tb)), np.float64)
  if out.size == 0:
    return out
  # Bounding-sphere rejection for the common disjoint pairs.
  reach = np.linalg.norm(sa, axis=-1)[:, None] / 2 + np.linalg.norm(sb, axis=-1)[None, :] / 2
  close = np.linalg.norm(ta[:, None] - tb[None, :], axis=-1) < reach
  for i, j in zip(*np.nonzero(close)):
    out[i, j] = iou_3d(ra[i], ta[i], sa[i], rb[j], tb[j], sb[j])
  return out
