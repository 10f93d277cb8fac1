"""Oriented 3D boxes: corners and exact intersection-over-union.

A box is `(rotation (3, 3), translation (3,), size (3,))`: centre `t`, full
extents `size` along the object axes, `x_cam = R x_obj + t` (SPEC §2).

Corner order: corner `k` has object-frame signs
`((k >> 2) & 1, (k >> 1) & 1, k & 1)` on (X, Y, Z), 0 -> -size/2, 1 -> +size/2.
So corner 0 is (-,-,-), corner 7 is (+,+,+), and the +X (front) face is
corners 4..7. `BOX_EDGES` and `BOX_FACES` use these indices.

`iou_3d` is exact: box A is clipped by the six half-spaces of box B (convex
polyhedron clipping, Sutherland-Hodgman on each face plus the cap polygon),
and the volume of the result comes from the divergence theorem, all in
float64 and in A's own frame (so the result is invariant to a common rigid
transform and unaffected by large coordinates). Coplanar faces, containment
and touching boxes are handled by a scale-relative tolerance; zero-volume
boxes give 0.
"""

from typing import Any

import numpy as np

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


def _clip(faces: list[np.ndarray], normal: np.ndarray, offset: float,
          eps: float) -> list[np.ndarray]:
  """Clips a closed convex polyhedron (outward CCW faces) to `normal . x <= offset`."""
  kept, cap = [], []
  for face in faces:
    dist = face @ normal - offset
    if np.all(np.abs(dist) <= eps):
      # The face lies in the clipping plane; the cap (built from the same
      # points) replaces it, so keeping it would count that area twice.
      cap.extend(face)
      continue
    out = []
    n = len(face)
    for i in range(n):
      p, dp = face[i], dist[i]
      q, dq = face[(i + 1) % n], dist[(i + 1) % n]
      if dp <= eps:
        out.append(p)
        if dp >= -eps:
          cap.append(p)
      if (dp < -eps and dq > eps) or (dp > eps and dq < -eps):
        x = p + (dp / (dp - dq)) * (q - p)
        out.append(x)
        cap.append(x)
    if len(out) >= 3:
      kept.append(np.asarray(out))
  if not kept:
    return []
  if len(cap) >= 3:
    cap = _unique_points(np.asarray(cap), eps)
    if len(cap) >= 3:
      kept.append(_order_on_plane(cap, normal))
  return kept


def _unique_points(points: np.ndarray, eps: float) -> np.ndarray:
  unique = []
  for p in points:
    if not any(np.abs(p - u).max() <= eps for u in unique):
      unique.append(p)
  return np.asarray(unique)


def _order_on_plane(points: np.ndarray, normal: np.ndarray) -> np.ndarray:
  """Orders coplanar points counter-clockwise seen from the `+normal` side."""
  centre = points.mean(axis=0)
  helper = np.eye(3)[np.argmin(np.abs(normal))]
  u = np.cross(normal, helper)
  u /= np.linalg.norm(u)
  v = np.cross(normal, u)  # u x v = normal
  rel = points - centre
  return points[np.argsort(np.arctan2(rel @ v, rel @ u))]


def _polyhedron_volume(faces: list[np.ndarray]) -> float:
  if not faces:
    return 0.0
  ref = np.concatenate(faces).mean(axis=0)
  volume = 0.0
  for face in faces:
    p0 = face[0] - ref
    for i in range(1, len(face) - 1):
      volume += np.dot(p0, np.cross(face[i] - ref, face[i + 1] - ref))
  return max(volume / 6.0, 0.0)


def intersection_volume(rot_a, t_a, size_a, rot_b, t_b, size_b) -> float:
  """Exact volume of the intersection of two oriented boxes (float64)."""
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
  corners = _SIGNS * half_a
  faces = [corners[list(f)] for f in BOX_FACES]
  for axis in range(3):
    normal = rot_ba[:, axis]
    centre = normal @ t_ba
    for sign in (1.0, -1.0):
      faces = _clip(faces, sign * normal, sign * centre + half_b[axis], eps)
      if not faces:
        return 0.0
  return min(_polyhedron_volume(faces), float(np.prod(size_a)), float(np.prod(size_b)))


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
