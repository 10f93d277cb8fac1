"""Localization from NOCS (paper §4.2): metric points, closed-form depth, PnP, Umeyama.

The model's path (JAX, batched, jit-able, never NaN) is `solve_depth`: with the
predicted size, NOCS `n_i` become metric object points
`x_i = geometry.object_from_nocs(n_i, size)`; with the egocentric rotation R
and the projected centroid c (pixels), the box centre is `t = z * d` with
`d = K^-1 [c, 1] = ((cu - cx) / fx, (cv - cy) / fy, 1)`, so `z` is the
camera-Z depth of the box centre. A NOCS cell at pixel `p_i = (u_i, v_i)`
with normalised coordinates `(a_i, b_i) = ((u_i - cx) / fx, (v_i - cy) / fy)`
must satisfy `a_i * (R x_i + t)_z = (R x_i + t)_x` (and the same with `b_i`
and y): multiplied out, linear in `z`:

    z * (a_i - d_x) = (R x_i)_x - a_i (R x_i)_z
    z * (b_i - d_y) = (R x_i)_y - b_i (R x_i)_z

Weighted least squares over the masked cells, each row scaled by `fx` (resp.
`fy`) so the residuals are in pixels (times depth), gives `z` in closed form.
It is exact for noise-free correspondences. Degenerate cases (fewer than
`min_points` masked cells, all cells on the centroid ray, non-finite inputs,
`z <= min_depth`) give `pose_valid = False` and a finite fallback depth
`z = sqrt(fx fy) * ||size|| / ||box diagonal||` (the pinhole size ratio).

The NumPy/OpenCV alternatives (inference only) are `solve_pnp`
(`cv2.solvePnPRansac` on NOCS<->pixel correspondences scaled by the predicted
size) and `umeyama` / `pose_from_depth` (similarity alignment to back-projected
depth). `boxes_and_points` gives the 3D box corners and metric point cloud.
"""

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nocsformer_jax import geometry


def centroid_ray(centroid_2d: jax.Array, intrinsics: jax.Array) -> jax.Array:
  """`K^-1 [c, 1]`: `(..., 2)` pixels, `(..., 4)` intrinsics -> `(..., 3)` with z = 1."""
  x = (centroid_2d[..., 0] - intrinsics[..., 2]) / intrinsics[..., 0]
  y = (centroid_2d[..., 1] - intrinsics[..., 3]) / intrinsics[..., 1]
  return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)


def solve_depth(nocs: jax.Array, weights: jax.Array, pixels: jax.Array, size: jax.Array,
                rotation: jax.Array, centroid_2d: jax.Array, intrinsics: jax.Array,
                boxes: jax.Array, normalization: str = "diagonal", min_points: int = 4,
                min_depth: float = 1e-3) -> dict:
  """Closed-form depth along the centroid ray (batched over any leading axes `...`).

  Args:
    nocs: `(..., N, 3)` NOCS of the cells.
    weights: `(..., N)` non-negative cell weights (e.g. the binarised mask).
    pixels: `(..., N, 2)` pixel coordinates of the cells (`roi_grid_centers`).
    size: `(..., 3)` metric size.
    rotation: `(..., 3, 3)` egocentric rotation.
    centroid_2d: `(..., 2)` projected box centre, pixels.
    intrinsics: `(..., 4)` `[fx, fy, cx, cy]`.
    boxes: `(..., 4)` 2D boxes (only for the fallback depth).
    normalization: NOCS normalisation (SPEC §2).
    min_points: fewer weighted cells (sum of weights) -> invalid.
    min_depth: solutions at or below this depth -> invalid.

  Returns:
    dict with `depth (...)`, `translation (..., 3)`, `pose_valid (...)` bool
    (float32 or the inputs' dtype; always finite).
  """
  dtype = jnp.result_type(nocs.dtype, jnp.float32)
  nocs, pixels, size = nocs.astype(dtype), pixels.astype(dtype), size.astype(dtype)
  rotation, centroid_2d = rotation.astype(dtype), centroid_2d.astype(dtype)
  intrinsics, boxes = intrinsics.astype(dtype), boxes.astype(dtype)
  w = jnp.maximum(weights.astype(dtype), 0.0)
  fx, fy = intrinsics[..., 0:1], intrinsics[..., 1:2]
  points = geometry.object_from_nocs(nocs, size, normalization)  # (..., N, 3)
  rotated = jnp.einsum("...ij,...nj->...ni", rotation, points)  # R x_i
  ray = centroid_ray(centroid_2d, intrinsics)  # (..., 3)
  a = (pixels[..., 0] - intrinsics[..., 2:3]) / fx  # (..., N)
  b = (pixels[..., 1] - intrinsics[..., 3:4]) / fy
  coef_x = fx * (a - ray[..., 0:1])
  coef_y = fy * (b - ray[..., 1:2])
  rhs_x = fx * (rotated[..., 0] - a * rotated[..., 2])
  rhs_y = fy * (rotated[..., 1] - b * rotated[..., 2])
  num = jnp.sum(w * (coef_x * rhs_x + coef_y * rhs_y), axis=-1)
  den = jnp.sum(w * (coef_x**2 + coef_y**2), axis=-1)
  count = jnp.sum(w, axis=-1)
  # Scale-free degeneracy test: the mean squared coefficient (pixels^2 / px of
  # spread around the ray) must exceed a small floor.
  well_posed = (count >= min_points) & (den > 1e-6 * jnp.maximum(count, 1.0))
  safe_den = jnp.where(well_posed, den, 1.0)  # double-where: no NaN/Inf gradients
  depth = jnp.where(well_posed, num / safe_den, 0.0)
  box_diag = jnp.hypot(boxes[..., 2] - boxes[..., 0], boxes[..., 3] - boxes[..., 1])
  fallback = (jnp.sqrt(jnp.abs(intrinsics[..., 0] * intrinsics[..., 1]))
              * jnp.linalg.norm(size, axis=-1) / jnp.maximum(box_diag, 1.0))
  valid = well_posed & jnp.isfinite(depth) & (depth > min_depth)
  depth = jnp.where(valid, depth, jnp.nan_to_num(fallback, nan=1.0, posinf=1.0, neginf=1.0))
  depth = jnp.where(jnp.isfinite(depth), depth, 1.0)
  translation = jnp.nan_to_num(depth[..., None] * ray, nan=0.0, posinf=0.0, neginf=0.0)
  return {"depth": depth, "translation": translation, "pose_valid": valid}


# ---------------------------------------------------------------------------
# NumPy / OpenCV alternatives (inference, evaluation).


def solve_pnp(nocs: np.ndarray, pixels: np.ndarray, size: np.ndarray, intrinsics: Any,
              normalization: str = "diagonal", ransac: bool = True,
              reprojection_error: float = 3.0, iterations: int = 200, seed: int = 0) -> dict:
  """6DoF pose from NOCS<->pixel correspondences with OpenCV PnP (+RANSAC).

  Args:
    nocs: `(N, 3)` NOCS of the foreground cells.
    pixels: `(N, 2)` their pixel coordinates.
    size: `(3,)` metric size (predicted) that scales NOCS to object points.
    intrinsics: `[fx, fy, cx, cy]` (or dict / 3x3).
    normalization: NOCS normalisation.
    ransac: `solvePnPRansac` (EPnP hypotheses, LM refinement on the inliers)
      rather than plain iterative `solvePnP`.
    reprojection_error: RANSAC inlier threshold in pixels.
    iterations: RANSAC iterations.
    seed: OpenCV RNG seed (RANSAC is deterministic given it).

  Returns:
    `{"rotation" (3, 3), "translation" (3,), "valid" bool, "inliers" (N,) bool}`;
    identity / zeros with `valid=False` when fewer than 6 points or OpenCV fails.
  """
  import cv2  # pylint: disable=g-import-not-at-top
  nocs = np.asarray(nocs, np.float64).reshape(-1, 3)
  pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
  if nocs.shape[0] != pixels.shape[0]:
    raise ValueError(f"solve_pnp: {nocs.shape[0]} NOCS points but {pixels.shape[0]} pixels")
  failed = {"rotation": np.eye(3), "translation": np.zeros(3), "valid": False,
            "inliers": np.zeros(nocs.shape[0], bool)}
  finite = np.all(np.isfinite(nocs), -1) & np.all(np.isfinite(pixels), -1)
  nocs, pixels = nocs[finite], pixels[finite]
  if nocs.shape[0] < 6:
    return failed
  obj = geometry.object_from_nocs(nocs, np.asarray(size, np.float64), normalization)
  k = geometry.intrinsics_matrix(np.asarray(geometry.intrinsics_vector(intrinsics), np.float64))
  try:
    if ransac:
      cv2.setRNGSeed(seed)
      ok, rvec, tvec, idx = cv2.solvePnPRansac(
          obj, pixels, k, None, iterationsCount=iterations,
          reprojectionError=reprojection_error, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
      if ok and idx is not None and len(idx) >= 6:
        sel = idx.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[sel], pixels[sel], k, None, rvec, tvec)
    else:
      ok, rvec, tvec = cv2.solvePnP(obj, pixels, k, None, flags=cv2.SOLVEPNP_EPNP)
      if ok:
        rvec, tvec = cv2.solvePnPRefineLM(obj, pixels, k, None, rvec, tvec)
      idx = np.arange(obj.shape[0])[:, None]
  except cv2.error:
    return failed
  if not ok or not np.all(np.isfinite(rvec)) or not np.all(np.isfinite(tvec)):
    return failed
  rotation = cv2.Rodrigues(rvec)[0]
  inliers = np.zeros(finite.shape[0], bool)
  if idx is not None:
    inliers[np.flatnonzero(finite)[np.asarray(idx).ravel()]] = True
  translation = tvec.ravel()
  return {"rotation": rotation, "translation": translation, "valid": bool(translation[2] > 0),
          "inliers": inliers}


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
            with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
  """Least-squares similarity `dst ~ s R src + t` (Umeyama 1991), optionally weighted.

  Args:
    src, dst: `(N, 3)` corresponding points (N >= 3, not collinear).
    weights: `(N,)` non-negative, or None.
    with_scale: fit `s` (else `s = 1`).

  Returns:
    `(s, R (3, 3), t (3,))`, `det R = +1`.
  """
  src = np.asarray(src, np.float64)
  dst = np.asarray(dst, np.float64)
  w = np.ones(src.shape[0]) if weights is None else np.asarray(weights, np.float64)
  if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or w.sum() <= 0:
    raise ValueError(f"umeyama: need matching (N, 3) points and positive weights, got "
                     f"{src.shape}, {dst.shape}")
  w = w / w.sum()
  mu_s, mu_d = w @ src, w @ dst
  xs, xd = src - mu_s, dst - mu_d
  cov = (xd * w[:, None]).T @ xs
  u, sig, vt = np.linalg.svd(cov)
  d = np.ones(3)
  if np.linalg.det(u) * np.linalg.det(vt) < 0:
    d[2] = -1.0
  rotation = u @ np.diag(d) @ vt
  var_s = np.sum(w * np.sum(xs**2, -1))
  scale = float(np.sum(sig * d) / var_s) if with_scale and var_s > 0 else 1.0
  return scale, rotation, mu_d - scale * rotation @ mu_s


def pose_from_depth(nocs: np.ndarray, points: np.ndarray, size: np.ndarray,
                    normalization: str = "diagonal", weights: np.ndarray | None = None) -> dict:
  """Pose and size from NOCS and corresponding camera-frame points (from depth).

  The object points `object_from_nocs(nocs, size)` are aligned to `points` by
  a similarity; its scale corrects the predicted size (`size_out = s * size`).

  Returns:
    `{"rotation" (3, 3), "translation" (3,), "size" (3,), "valid" bool}`.
  """
  nocs = np.asarray(nocs, np.float64).reshape(-1, 3)
  points = np.asarray(points, np.float64).reshape(-1, 3)
  size = np.asarray(size, np.float64)
  ok = np.all(np.isfinite(nocs), -1) & np.all(np.isfinite(points), -1)
  if weights is not None:
    ok &= np.asarray(weights).reshape(-1) > 0
  obj = geometry.object_from_nocs(nocs[ok], size, normalization)
  if obj.shape[0] < 3 or np.linalg.matrix_rank(obj - obj.mean(0), tol=1e-9) < 2:
    return {"rotation": np.eye(3), "translation": np.zeros(3), "size": size, "valid": False}
  w = None if weights is None else np.asarray(weights, np.float64).reshape(-1)[ok]
  scale, rotation, translation = umeyama(obj, points[ok], w)
  return {"rotation": rotation, "translation": translation, "size": scale * size,
          "valid": bool(scale > 0)}


def boxes_and_points(nocs: Any, mask: Any, size: Any, rotation: Any, translation: Any,
                     normalization: str = "diagonal") -> dict:
  """3D boxes and metric point clouds of objects (NumPy).

  Args:
    nocs: `(..., N, 3)` NOCS per object (e.g. the head's `(B, R, S*S, 3)`).
    mask: `(..., N)` bool foreground cells.
    size, translation: `(..., 3)`; rotation: `(..., 3, 3)` egocentric.
    normalization: NOCS normalisation.

  Returns:
    `{"corners": (..., 8, 3), "points": (..., N, 3) camera frame, "points_valid": (..., N)}`
    (`geometry.box_corners` order; select `points[points_valid]` per object).
  """
  nocs, size = np.asarray(nocs, np.float64), np.asarray(size, np.float64)
  rotation, translation = np.asarray(rotation, np.float64), np.asarray(translation, np.float64)
  return {
      "corners": geometry.box_corners(rotation, translation, size),
      "points": geometry.camera_from_nocs(nocs, rotation, translation, size, normalization),
      "points_valid": np.asarray(mask, bool),
  }
