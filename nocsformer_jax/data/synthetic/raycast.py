"""Ray casting of the synthetic scenes: vectorised NumPy over all rays at once.

Analytic ray-box and ray-cylinder intersections give the exact depth (camera Z) at every
pixel centre, the surface normal, the owning object, its object-frame hit point and the
unshaded colour. The NOCS and instance maps of a release are NOT taken from here: they are
computed by `nocs_prep.compute_maps` from the rendered depth and ids (`render`).
"""

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data.synthetic import appearance

EPS = 1e-6  # Hits nearer than this along a ray are its own origin, not a surface.


def ray_box(o, d, inv_d, centre, half, with_normal: bool = True):
  """Entry distance (M,) (inf = miss) and object-frame normal (M, 3) (None unless
  `with_normal`) of rays o + t d."""
  t1 = (centre - half - o) * inv_d
  t2 = (centre + half - o) * inv_d
  tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
  # The three slabs combined column by column: the same values as `tn.max(1)` and
  # `tf.min(1)` (a max is exact), without NumPy's slow reductions over 3-long rows.
  tnear = np.maximum(np.maximum(tn[:, 0], tn[:, 1]), tn[:, 2])
  tfar = np.minimum(np.minimum(tf[:, 0], tf[:, 1]), tf[:, 2])
  hit = (tfar >= tnear) & (tnear > EPS)
  t = np.where(hit, tnear, np.inf)
  if not with_normal:
    return t, None
  # The entry slab: `tn.argmax(1)` (the first of equal maxima; the t are never NaN).
  axis = np.where(tn[:, 0] == tnear, 0, np.where(tn[:, 1] == tnear, 1, 2))
  normal = np.zeros_like(d)
  rows = np.arange(len(d))
  normal[rows, axis] = -np.sign(d[rows, axis])
  return t, normal


def ray_cylinder(o, d, centre, radius, half_length, axis):
  """Entry distance and normal for a solid cylinder along object `axis`."""
  b, c = [a for a in range(3) if a != axis]
  p = o - centre
  dx, dy, dz = d[:, b], d[:, c], d[:, axis]
  qa = dx * dx + dy * dy
  qb = 2 * (p[b] * dx + p[c] * dy)
  qc = p[b] ** 2 + p[c] ** 2 - radius ** 2
  disc = qb * qb - 4 * qa * qc
  with np.errstate(divide="ignore", invalid="ignore"):
    t_side = (-qb - np.sqrt(np.maximum(disc, 0))) / (2 * qa)
    side_ok = ((disc >= 0) & (qa > 1e-18) & (t_side > EPS)
               & (np.abs(p[axis] + t_side * dz) <= half_length))
    safe_dz = np.where(np.abs(dz) < 1e-18, 1e-18, dz)
    t_cap = np.minimum((half_length - p[axis]) / safe_dz, (-half_length - p[axis]) / safe_dz)
  cx, cy = p[b] + t_cap * dx, p[c] + t_cap * dy
  cap_ok = (t_cap > EPS) & (cx * cx + cy * cy <= radius ** 2) & (np.abs(dz) >= 1e-18)
  t_side = np.where(side_ok, t_side, np.inf)
  t_cap = np.where(cap_ok, t_cap, np.inf)
  use_side = t_side <= t_cap
  t = np.minimum(t_side, t_cap)
  normal = np.zeros_like(d)
  normal[:, b] = np.where(use_side, (p[b] + t_side * dx) / radius, 0)
  normal[:, c] = np.where(use_side, (p[c] + t_side * dy) / radius, 0)
  normal[:, axis] = np.where(use_side, 0, -np.sign(dz))
  return t, normal


def cast_object(o, d, size, parts):
  """Nearest hit of rays (object frame) with the object's parts.

  Returns (t (M,), normal (M, 3), part index (M,)); t = inf on a miss.
  """
  t_best = np.full(len(d), np.inf)
  n_best = np.zeros_like(d)
  part_best = np.zeros(len(d), np.int64)
  safe = np.where(np.abs(d) < 1e-15, 1e-15, d)
  inv_d = 1.0 / safe
  for k, part in enumerate(parts):
    if part.kind == "box":
      t, n = ray_box(o, safe, inv_d, part.centre, part.half)
    else:
      t, n = ray_cylinder(o, safe, part.centre, part.half[0], part.half[1], part.axis)
    closer = t < t_best
    t_best = np.where(closer, t, t_best)
    n_best[closer] = n[closer]
    part_best[closer] = k
  return t_best, n_best, part_best


def rays_near_box(uv: np.ndarray, intrinsics: np.ndarray, rotation: np.ndarray,
                  translation: np.ndarray, half: np.ndarray, grid_width: int) -> np.ndarray:
  """Indices of the grid points `uv (N, 2)` whose rays may hit the box `(R, t, half)`.

  A box wholly in front of the camera projects into the convex hull of its
  projected corners, so a ray outside their bounding rectangle (grown by a pixel
  against rounding) misses it. This only skips rays; the hits of the others are
  computed in full, so the renders are bit-identical with and without it. A
  box reaching behind the image plane keeps every ray.

  `uv` is a row-major grid `grid_width` wide (`geometry.pixel_centers`: u the same down a
  column, v along a row), so the rectangle's columns and rows are found on one row and
  one column: the indices a test of every point would give, in the same order, for
  ~1/100 of the comparisons.
  """
  corners = geometry.box_corners(rotation, translation, 2 * half)  # (8, 3) camera frame.
  if np.any(corners[:, 2] <= 1e-3):
    return np.arange(len(uv))
  projected = geometry.project(corners, intrinsics)  # (8, 2)
  lo, hi = projected.min(0) - 1, projected.max(0) + 1
  u, v = uv[:grid_width, 0], uv[::grid_width, 1]
  cols = np.nonzero((u >= lo[0]) & (u <= hi[0]))[0]
  rows = np.nonzero((v >= lo[1]) & (v <= hi[1]))[0]
  return (rows[:, None] * grid_width + cols[None, :]).reshape(-1)


def cast_rays(scene: dict, uv: np.ndarray, height: int,
              grid_width: int) -> dict[str, np.ndarray]:
  """Casts the camera rays through image points `uv (N, 2)`, a row-major grid
  `grid_width` wide, into the scene.

  Returns (in this order) `depth (N,)` (inf: no surface), `owner (N,)` (object
  index, -1: none), `normal (N, 3)`, `colour (N, 3)` (unshaded), `local (N, 3)`
  (object-frame hit points, NaN off objects) and the ray directions `d (N, 3)`.
  """
  intr = scene["intrinsics"]
  d = np.stack([(uv[:, 0] - intr[2]) / intr[0], (uv[:, 1] - intr[3]) / intr[1],
                np.ones(len(uv))], -1)  # d_z = 1: the ray parameter is the depth.
  n_rays = len(d)
  depth = np.full(n_rays, np.inf)
  owner = np.full(n_rays, -1, np.int64)
  normal = np.zeros((n_rays, 3))
  colour = np.zeros((n_rays, 3))
  local = np.full((n_rays, 3), np.nan)

  # Ground (world z = 0) and optional back wall, in world coordinates.
  r_cw, cam, bg = scene["r_cw"], scene["cam"], scene["background"]
  d_w = d @ r_cw.T
  with np.errstate(divide="ignore", invalid="ignore"):
    t_ground = np.where(d_w[:, 2] < -1e-9, -cam[2] / d_w[:, 2], np.inf)
    t_wall = np.where((bg["kind"] == 1) & (d_w[:, 0] > 1e-9), bg["wall_dist"] / d_w[:, 0], np.inf)
  sky_t = np.clip(uv[:, 1] / height + 0.2 * d_w[:, 1], 0, 1)[:, None]
  colour[:] = (1 - sky_t) * bg["sky"][0] + sky_t * bg["sky"][1]
  for t_plane, n_w, is_ground in ((t_ground, np.array([0., 0., 1.]), True),
                                  (t_wall, np.array([-1., 0., 0.]), False)):
    sel = np.nonzero(t_plane < depth)[0]
    if not len(sel):
      continue
    p_w = cam + t_plane[sel, None] * d_w[sel]
    depth[sel] = t_plane[sel]
    normal[sel] = r_cw.T @ n_w
    if is_ground:
      q = p_w[:, :2] / bg["ground_tile"]
      if bg["ground_kind"] == 0:
        m = ((np.floor(q[:, 0]) + np.floor(q[:, 1])) % 2)[:, None]
      elif bg["ground_kind"] == 1:
        m = (0.5 + 0.5 * np.sin(3 * q[:, 0]) * np.cos(2 * q[:, 1]))[:, None]
      else:
        m = np.full((len(sel), 1), 0.5)
      colour[sel] = (1 - m) * bg["ground"][0] + m * bg["ground"][1]
    else:
      colour[sel] = bg["wall"] * appearance.apply_texture(bg["wall_tex"], p_w / 3)[:, None]

  # Objects: cull with the object's box (its image rectangle, then the box), then
  # intersect its parts.
  for k, obj in enumerate(scene["objects"]):
    rot, trans = obj["rotation"], obj["translation"]
    o_obj = -trans @ rot  # R^T (0 - t)
    d_obj = d @ rot  # R^T d, row-wise (all rays: a row's product is the same in any subset).
    half = obj["size"] / 2 + 1e-6
    near = rays_near_box(uv, intr, rot, trans, half, grid_width)
    safe = np.where(np.abs(d_obj[near]) < 1e-15, 1e-15, d_obj[near])
    t_box, _ = ray_box(o_obj, safe, 1.0 / safe, np.zeros(3), half, with_normal=False)
    cand = near[t_box < depth[near]]
    if not len(cand):
      continue
    t, n, part = cast_object(o_obj, d_obj[cand], obj["size"], obj["parts"])
    closer = t < depth[cand]
    sel, t, n, part = cand[closer], t[closer], n[closer], part[closer]
    depth[sel] = t
    owner[sel] = k
    normal[sel] = n @ rot.T
    hit = o_obj + t[:, None] * d_obj[sel]
    local[sel] = hit
    palette = np.stack(obj["palette"])
    colour_idx = np.array([p.colour for p in obj["parts"]])[part]
    colour[sel] = palette[colour_idx] * appearance.apply_texture(obj["texture"], hit)[:, None]

  return dict(depth=depth, owner=owner, normal=normal, colour=colour, local=local, d=d)

