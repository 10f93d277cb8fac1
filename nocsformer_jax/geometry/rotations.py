"""Rotation representations: 6D (Zhou et al. 2019), allocentric/egocentric, checks.

All functions are batched over leading axes and work on NumPy or JAX arrays
(the result has the input's array type).

6D layout: the first two *columns* of `R`, concatenated:
`[R00, R10, R20, R01, R11, R21]`. Back to a matrix by Gram-Schmidt.

Allocentric rotation (SPEC §2): `R_allo = R_ray^T @ R_ego`, where `R_ray` is
the minimal rotation taking the camera +Z axis onto the ray through the
object's projected 3D centre. An object on the optical axis has
`R_allo == R_ego`. Allocentric rotations are what an RoI crop "sees": two
objects with the same allocentric rotation look the same in their crops.
"""

from typing import Any

import numpy as np

from nocsformer_jax.geometry._array import array_namespace

_EPS = 1e-12


def _normalize(xp, v):
  return v / xp.maximum(xp.linalg.norm(v, axis=-1, keepdims=True), _EPS)


def rotation_6d_to_matrix(x: Any):
  """`(..., 6)` 6D rotation -> `(..., 3, 3)` rotation matrix by Gram-Schmidt."""
  xp = array_namespace(x)
  x = xp.asarray(x)
  a1, a2 = x[..., 0:3], x[..., 3:6]
  b1 = _normalize(xp, a1)
  b2 = _normalize(xp, a2 - xp.sum(b1 * a2, axis=-1, keepdims=True) * b1)
  b3 = xp.cross(b1, b2)
  return xp.stack([b1, b2, b3], axis=-1)


def matrix_to_rotation_6d(r: Any):
  """`(..., 3, 3)` rotation matrix -> `(..., 6)` (its first two columns)."""
  xp = array_namespace(r)
  r = xp.asarray(r)
  return xp.concatenate([r[..., :, 0], r[..., :, 1]], axis=-1)


def _skew(xp, k):
  zero = xp.zeros_like(k[..., 0])
  rows = [xp.stack([zero, -k[..., 2], k[..., 1]], -1),
          xp.stack([k[..., 2], zero, -k[..., 0]], -1),
          xp.stack([-k[..., 1], k[..., 0], zero], -1)]
  return xp.stack(rows, axis=-2)


def ray_rotation(ray: Any):
  """Minimal rotation taking camera +Z onto `ray`.

  Args:
    ray: `(..., 3)` direction (any non-zero length; e.g. the object centre
      `t`, or `K^-1 [u, v, 1]` of its projected centre). Must not point
      straight backwards (`-Z`), which no visible object does.

  Returns:
    `(..., 3, 3)` rotation `R_ray` with `R_ray @ [0, 0, 1] = ray / |ray|`.
  """
  xp = array_namespace(ray)
  r = _normalize(xp, xp.asarray(ray))
  # Rodrigues with k = z x r (|k| = sin), c = z . r:
  # R = I + [k]x + [k]x^2 / (1 + c); smooth, no division by sin.
  k = xp.stack([-r[..., 1], r[..., 0], xp.zeros_like(r[..., 0])], axis=-1)
  c = r[..., 2][..., None, None]
  kx = _skew(xp, k)
  eye = xp.broadcast_to(xp.eye(3, dtype=r.dtype), kx.shape)
  return eye + kx + (kx @ kx) / (1.0 + c)


def egocentric_to_allocentric(rotation: Any, ray: Any):
  """`R_allo = R_ray^T @ R_ego`; rotation `(..., 3, 3)`, ray `(..., 3)`."""
  xp = array_namespace(rotation, ray)
  r_ray = ray_rotation(ray)
  return xp.swapaxes(r_ray, -1, -2) @ xp.asarray(rotation)


def allocentric_to_egocentric(rotation: Any, ray: Any):
  """`R_ego = R_ray @ R_allo`; rotation `(..., 3, 3)`, ray `(..., 3)`."""
  xp = array_namespace(rotation, ray)
  return ray_rotation(ray) @ xp.asarray(rotation)


def rotation_error(r: np.ndarray, atol: float = 1e-4) -> str | None:
  """Why `r` is not a rotation matrix, or None if it is one.

  Checks shape (3, 3), finiteness, orthonormality (`|R^T R - I| <= atol`)
  and `det(R) = +1` (within `atol`).
  """
  r = np.asarray(r, dtype=np.float64)
  if r.shape != (3, 3):
    return f"rotation has shape {r.shape}, expected (3, 3)"
  if not np.all(np.isfinite(r)):
    return "rotation has NaN or Inf entries"
  err = np.abs(r.T @ r - np.eye(3)).max()
  if err > atol:
    return f"rotation is not orthonormal (max |R^T R - I| = {err:.3g})"
  det = np.linalg.det(r)
  if abs(det - 1.0) > atol:
    return f"rotation has det {det:.6g}, expected +1"
  return None


def axis_angle_to_matrix(axis: Any, angle: Any) -> np.ndarray:
  """Rotation by `angle` (radians) about `axis` (`(..., 3)`, any length); NumPy."""
  axis = np.asarray(axis, np.float64)
  axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
  angle = np.asarray(angle, np.float64)[..., None, None]
  kx = _skew(np, axis)
  return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * (kx @ kx)


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
  """`(n, 3, 3)` rotations uniformly distributed on SO(3) (unit quaternions)."""
  q = rng.normal(size=(n, 4))
  q /= np.linalg.norm(q, axis=-1, keepdims=True)
  w, x, y, z = q.T
  return np.stack([
      np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
      np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
      np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
  ], axis=-2)


def angle_between_axes(r_a: np.ndarray, r_b: np.ndarray, axis: int) -> np.ndarray:
  """Angle (radians) between column `axis` of `r_a` and of `r_b`; `(...)`."""
  a = np.asarray(r_a)[..., :, axis]
  b = np.asarray(r_b)[..., :, axis]
  cos = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
  return np.arccos(np.clip(cos, -1.0, 1.0))
