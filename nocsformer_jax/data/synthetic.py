"""Procedural ray-cast scenes in release format: the embedded, no-download dataset.

Each frame is a pinhole camera (horizontal FOV 35-65 degrees, principal point
jittered) above a ground plane, looking slightly down at 3-6 objects of
composite shapes with a semantic front. Scenes come in three regimes so object
sizes stay metric and plausible: `tabletop` (mug, bottle, bowl, can, books,
laptop, monitor), `room` (chair, table, sofa, box) and `street` (car), drawn
so that every category is 1/12 of the objects. Every object is built in its
canonical frame (SPEC §2: +X front, +Y left, +Z up) from axis-aligned boxes
and cylinders whose union exactly fills the object's box (so `size` is the
tight box):

  chair    seat + 4 legs + back at -X (front = +X)
  table    top + 4 legs (180-degree symmetric)
  sofa     base + back at -X + two arms
  car      body + cabin set back towards -X (hood at +X) + 4 wheels
  mug      Z cylinder + C-shaped handle on +Y
  monitor  foot + neck at the back + screen panel, dark display facing +X
  laptop   base + open lid at -X, keyboard facing +X
  books    cover block + page block (longest edge Z, shortest X)
  box      one textured box
  bottle   body + shoulder + neck cylinders (Z symmetric)
  bowl     foot + body cylinders (Z symmetric)
  can      body + rim cylinders (Z symmetric)

Symmetric categories are labelled the way real annotations are: the label frame of
a bottle, bowl or can (`"z"` in `data.categories`) is the rendered frame turned
about +Z by a uniform angle, that of a table, box or books (`"z180"`) by 0 or 180
degrees with equal odds, so the label's heading is arbitrary while the image is
the same (the shape maps onto itself; the texture stays with the rendered frame).
The turn comes from its own stream (`rng.spawn`): every image, and every other
label, is that of dataset 1.3.0. `symmetric_labels="as_rendered"` turns it off.

Objects get random size, yaw (mostly front towards the camera), position on
the ground (no interpenetration, occlusion between them), some are tilted
(resting on a box corner), colours (the main one usually of a category-typical
hue) and procedural textures, Lambertian shading under a random light, and
varied backgrounds (sky gradient or back wall, textured ground).

Rendering is vectorised NumPy ray casting with analytic ray-box and
ray-cylinder intersections over all pixels at once, giving exact depth (camera
Z) at every pixel centre. The NOCS and instance maps of the release are NOT
taken from the renderer: they are computed by `nocs_prep.compute_maps` from the
rendered depth and the rendered instance ids, the same code that prepares real
RGB-D data. Objects with fewer than `min_pixels` visible pixels are dropped
from the annotation and their pixels become unknown (65535).

Sparse ground truth (`LidarPattern`, the `lidar_splits` of `generate_release`):
the LiDAR subsets of OmniNOCS (KITTI, nuScenes, Waymo) have NOCS only where a
scan point landed and dense masks (human-labelled or from a segmentation
model, paper Table 2). To imitate them, the depth handed to `nocs_prep` is kept
only on the returns of a spinning LiDAR at the camera (beams at equal
elevation steps, points at equal azimuth steps, random dropout), while the
rendered instance ids stay the dense mask: NOCS valid on a few % of an
object's pixels, masks whole. The image, the boxes and the mask of a frame are
those of its dense version (the pattern is drawn after everything else).

Output layout of `generate_release(out_dir, ...)` (that of the TFDS builder's
`manual_dir`):

  out_dir/omninocs/synthetic_<split>_metadata.json      release root (returned)
  out_dir/omninocs/synthetic/<split>/<index>_nocs.png   ..._instances.png
  out_dir/images/synthetic/<split>/<index>.png          RGB, uint8
  out_dir/depth/synthetic/<split>/<index>.png           depth, uint16 millimetres
                                                        (0 = no depth, e.g. sky)

`image_name` is `<split>/<index>.png`, relative to the images root
`out_dir/images/synthetic`. Frames are deterministic per `(seed, split,
index)`, independent of how many frames are generated.
"""

import dataclasses
import pathlib
from typing import Any, Mapping

import cv2
import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data import categories
from nocsformer_jax.data import nocs_prep
from nocsformer_jax.data import release
from nocsformer_jax.data import worker_pool

SUBSET = "synthetic"
RELEASE_DIR = "omninocs"
IMAGES_DIR = "images"
DEPTH_DIR = "depth"
DEPTH_UNITS = 0.001  # Metres per depth-PNG unit.
SPLIT_SEEDS = {"train": 0, "val": 1, "test": 2}
_EPS = 1e-6

# Each of the 12 categories is in one regime and `_sample_scene` draws a regime
# with probability proportional to its category count, so every category is
# 1/12 of the objects: the benchmark averages per category, and a category seen
# in 1 % of the objects would be both hard to learn and a noisy term of that mean.
REGIMES = {
    # name: (camera height m, ground distance m, categories)
    "tabletop": ((0.25, 0.5), (0.4, 0.9),
                 ("mug", "bottle", "bowl", "can", "books", "laptop", "monitor")),
    "room": ((1.0, 1.6), (2.2, 4.2), ("chair", "table", "sofa", "box")),
    "street": ((1.4, 2.0), (6.0, 13.0), ("car",)),
}
# Photographs favour an object's front: with FACING_PROB its +X faces the
# camera within +-FACING_SPREAD_DEG of yaw, otherwise the yaw is uniform (with uniform
# yaw alone a 40 px object's horizontal NOCS is near unpredictable: configs/README.md).
FACING_PROB = 0.75
FACING_SPREAD_DEG = 60.0
FOV_RANGE_DEG = (35.0, 65.0)  # Horizontal. Median box ~38 x 47 px at the 168 px input.
CATEGORIES = ("chair", "car", "mug", "table", "sofa", "monitor", "books", "box", "bottle",
              "bowl", "can", "laptop")


@dataclasses.dataclass
class Part:
  """One primitive in the object frame: an axis-aligned box or a cylinder."""
  kind: str  # "box" | "cyl".
  centre: np.ndarray  # (3,)
  half: np.ndarray  # box: (3,) half extents; cyl: (radius, half length, 0).
  axis: int = 2  # Cylinder axis (0 = X, 1 = Y, 2 = Z).
  colour: int = 0  # Index into the object's palette.


def _box(lo, hi, colour=0) -> Part:
  lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
  return Part("box", (lo + hi) / 2, (hi - lo) / 2, colour=colour)


def _cyl(centre, radius, half_length, axis=2, colour=0) -> Part:
  return Part("cyl", np.asarray(centre, np.float64), np.asarray([radius, half_length, 0.0]),
              axis=axis, colour=colour)


# -- Shapes ---------------------------------------------------------------------
# Each sampler returns (size (3,), parts); parts fill the box [-size/2, size/2].


def _u(rng, lo, hi):
  return float(rng.uniform(lo, hi))


def _legs(x, y, z0, z1, t, colour):
  return [_box([sx * x - (t if sx > 0 else 0), sy * y - (t if sy > 0 else 0), z0],
               [sx * x + (0 if sx > 0 else t), sy * y + (0 if sy > 0 else t), z1], colour)
          for sx in (-1, 1) for sy in (-1, 1)]


def _chair(rng, regime):
  s = np.array([_u(rng, .42, .6), _u(rng, .4, .55), _u(rng, .75, 1.0)])
  x, y, z = s / 2
  seat0, seat1 = -z + _u(rng, .4, .5) * s[2], -z + _u(rng, .5, .56) * s[2]
  t = _u(rng, .03, .05)
  back = _u(rng, .05, .09)
  return s, ([_box([-x, -y, seat0], [x, y, seat1], 0), _box([-x, -y, seat1], [-x + back, y, z], 0)]
             + _legs(x, y, -z, seat0, t, 1))


def _table(rng, regime):
  s = np.array([_u(rng, .6, 1.6), _u(rng, .6, 1.0), _u(rng, .65, .8)])
  x, y, z = s / 2
  top = _u(rng, .03, .07)
  return s, [_box([-x, -y, z - top], [x, y, z], 0)] + _legs(x, y, -z, z - top, _u(rng, .04, .08), 1)


def _sofa(rng, regime):
  s = np.array([_u(rng, .8, 1.0), _u(rng, 1.5, 2.2), _u(rng, .75, .95)])
  x, y, z = s / 2
  base, back, arm, arm_h = _u(rng, .4, .5) * s[2], _u(rng, .2, .3) * s[0], _u(rng, .1, .2), _u(rng, .6, .7) * s[2]
  return s, [_box([-x, -y, -z], [x, y, -z + base], 0), _box([-x, -y, -z + base], [-x + back, y, z], 0),
             _box([-x + back, -y, -z + base], [x, -y + arm, -z + arm_h], 1),
             _box([-x + back, y - arm, -z + base], [x, y, -z + arm_h], 1)]


def _car(rng, regime):
  s = np.array([_u(rng, 3.8, 4.8), _u(rng, 1.6, 1.9), _u(rng, 1.35, 1.6)])
  x, y, z = s / 2
  r = _u(rng, .3, .36)
  body0, body1 = -z + r * 0.8, -z + _u(rng, .5, .6) * s[2]
  cab0, cab1 = -x + _u(rng, .12, .2) * s[0], x - _u(rng, .33, .42) * s[0]  # Set back from +X.
  wheel_w = _u(rng, .18, .24)
  wheels = [_cyl([sx * (x - _u(rng, .18, .22) * s[0]), sy * (y - wheel_w / 2), -z + r], r, wheel_w / 2,
                 axis=1, colour=2) for sx in (-1, 1) for sy in (-1, 1)]
  cabin = _box([cab0, -y + .12, body1], [cab1, y - .12, z], 1)
  return s, [_box([-x, -y + .02, body0], [x, y - .02, body1], 0), cabin] + wheels


def _mug(rng, regime):
  radius, handle, h = _u(rng, .035, .05), _u(rng, .022, .035), _u(rng, .08, .11)
  s = np.array([2 * radius, 2 * radius + handle, h])
  x, y, z = s / 2
  t, hz = _u(rng, .006, .01), _u(rng, .25, .35) * h
  cy = -y + radius
  e = cy + radius * 0.7  # The handle starts inside the body wall.
  return s, [_cyl([0, cy, 0], radius, z, 2, 0), _box([-t / 2, y - t, -hz], [t / 2, y, hz], 1),
             _box([-t / 2, e, hz - t], [t / 2, y, hz], 1), _box([-t / 2, e, -hz], [t / 2, y, -hz + t], 1)]


def _monitor(rng, regime):
  s = np.array([_u(rng, .16, .24), _u(rng, .45, .7), _u(rng, .35, .5)])
  x, y, z = s / 2
  panel0 = -z + _u(rng, .25, .35) * s[2]
  px0, px1 = -x + .35 * s[0], -x + .6 * s[0]
  return s, [_box([-x, -y * .4, -z], [x, y * .4, -z + .015], 1),
             _box([-x + .2 * s[0], -.03, -z], [-x + .35 * s[0], .03, panel0 + .05], 1),
             _box([px0, -y, panel0], [px1, y, z], 1),
             _box([px1, -y * .94, panel0 + .02 * s[2]], [px1 + .01, y * .94, z - .02 * s[2]], 2)]


def _laptop(rng, regime):
  s = np.array([_u(rng, .22, .28), _u(rng, .3, .37), _u(rng, .2, .26)])
  x, y, z = s / 2
  t, lid = _u(rng, .015, .025), _u(rng, .008, .012)
  return s, [_box([-x, -y, -z], [x, y, -z + t], 0), _box([-x, -y, -z + t], [-x + lid, y, z], 0),
             _box([-x + .3 * s[0], -y * .85, -z + t], [x * .8, y * .85, -z + t + .002], 2)]


def _books(rng, regime):
  s = np.sort(np.array([_u(rng, .02, .06), _u(rng, .13, .2), _u(rng, .2, .3)]))
  x, y, z = s / 2
  c = _u(rng, .003, .006)
  return s, [_box([-x, -y, -z], [x, -y + 2 * c, z], 0), _box([-x + c, -y + 2 * c, -z + c], [x - c, y, z - c], 2),
             _box([-x, -y, -z], [x, y, -z + c], 0), _box([-x, -y, z - c], [x, y, z], 0)]


def _boxobj(rng, regime):
  lo, hi = {"tabletop": (.06, .3), "room": (.25, .8), "street": (.4, 1.2)}[regime]
  return rng.uniform(lo, hi, 3), None  # Filled below.


def _bottle(rng, regime):
  radius, h = _u(rng, .03, .045), _u(rng, .2, .32)
  s = np.array([2 * radius, 2 * radius, h])
  z = h / 2
  b1, s1 = -z + _u(rng, .55, .65) * h, -z + _u(rng, .72, .8) * h
  return s, [_cyl([0, 0, (-z + b1) / 2], radius, (b1 + z) / 2, 2, 0),
             _cyl([0, 0, (b1 + s1) / 2], .65 * radius, (s1 - b1) / 2, 2, 0),
             _cyl([0, 0, (s1 + z) / 2], .3 * radius, (z - s1) / 2, 2, 1)]


def _bowl(rng, regime):
  radius, h = _u(rng, .06, .1), _u(rng, .05, .09)
  z = h / 2
  f = -z + .25 * h
  return np.array([2 * radius, 2 * radius, h]), [
      _cyl([0, 0, (-z + f) / 2], .55 * radius, (f + z) / 2, 2, 1),
      _cyl([0, 0, (f + z) / 2], radius, (z - f) / 2, 2, 0)]


def _can(rng, regime):
  radius, h = _u(rng, .03, .035), _u(rng, .1, .13)
  z = h / 2
  return np.array([2 * radius, 2 * radius, h]), [
      _cyl([0, 0, -.005], radius, z - .005, 2, 0), _cyl([0, 0, z - .005], .9 * radius, .005, 2, 1)]


_SHAPES = {"chair": _chair, "table": _table, "sofa": _sofa, "car": _car, "mug": _mug,
           "monitor": _monitor, "laptop": _laptop, "books": _books, "box": _boxobj,
           "bottle": _bottle, "bowl": _bowl, "can": _can}


def sample_shape(rng: np.random.Generator, category: str, regime: str = "room"):
  """`(size (3,), parts)` of a random instance of `category` in its canonical frame."""
  size, parts = _SHAPES[category](rng, regime)
  if parts is None:
    parts = [_box(-size / 2, size / 2, 0)]
  return np.asarray(size, np.float64), parts


# -- Ray casting ------------------------------------------------------------------


def _ray_box(o, d, inv_d, centre, half, with_normal: bool = True):
  """Entry distance (M,) (inf = miss) and object-frame normal (M, 3) (None unless
  `with_normal`) of rays o + t d."""
  t1 = (centre - half - o) * inv_d
  t2 = (centre + half - o) * inv_d
  tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
  # The three slabs combined column by column: the same values as `tn.max(1)` and
  # `tf.min(1)` (a max is exact), ~5x faster than NumPy's reductions over 3-long rows,
  # which were a fifth of the renderer's time.
  tnear = np.maximum(np.maximum(tn[:, 0], tn[:, 1]), tn[:, 2])
  tfar = np.minimum(np.minimum(tf[:, 0], tf[:, 1]), tf[:, 2])
  hit = (tfar >= tnear) & (tnear > _EPS)
  t = np.where(hit, tnear, np.inf)
  if not with_normal:
    return t, None
  # The entry slab: `tn.argmax(1)` (the first of equal maxima; the t are never NaN).
  axis = np.where(tn[:, 0] == tnear, 0, np.where(tn[:, 1] == tnear, 1, 2))
  normal = np.zeros_like(d)
  rows = np.arange(len(d))
  normal[rows, axis] = -np.sign(d[rows, axis])
  return t, normal


def _ray_cyl(o, d, centre, radius, half_length, axis):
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
    side_ok = (disc >= 0) & (qa > 1e-18) & (t_side > _EPS) & (np.abs(p[axis] + t_side * dz) <= half_length)
    safe_dz = np.where(np.abs(dz) < 1e-18, 1e-18, dz)
    t_cap = np.minimum((half_length - p[axis]) / safe_dz, (-half_length - p[axis]) / safe_dz)
  cx, cy = p[b] + t_cap * dx, p[c] + t_cap * dy
  cap_ok = (t_cap > _EPS) & (cx * cx + cy * cy <= radius ** 2) & (np.abs(dz) >= 1e-18)
  t_side = np.where(side_ok, t_side, np.inf)
  t_cap = np.where(cap_ok, t_cap, np.inf)
  use_side = t_side <= t_cap
  t = np.minimum(t_side, t_cap)
  normal = np.zeros_like(d)
  normal[:, b] = np.where(use_side, (p[b] + t_side * dx) / radius, 0)
  normal[:, c] = np.where(use_side, (p[c] + t_side * dy) / radius, 0)
  normal[:, axis] = np.where(use_side, 0, -np.sign(dz))
  return t, normal


def _cast_object(o, d, size, parts):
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
      t, n = _ray_box(o, safe, inv_d, part.centre, part.half)
    else:
      t, n = _ray_cyl(o, safe, part.centre, part.half[0], part.half[1], part.axis)
    closer = t < t_best
    t_best = np.where(closer, t, t_best)
    n_best[closer] = n[closer]
    part_best[closer] = k
  return t_best, n_best, part_best


# -- Scenes -----------------------------------------------------------------------


def _rot_z(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, -s, 0.], [s, c, 0.], [0., 0., 1.]])


def _texture(rng):
  """Random procedural texture: (kind, frequency, amplitude, axis weights)."""
  return (int(rng.integers(0, 4)), _u(rng, 6, 30), _u(rng, .08, .3), rng.normal(size=3))


def _apply_texture(tex, points):
  kind, freq, amp, w = tex
  if kind == 0:
    return np.ones(len(points))
  if kind == 1:  # Stripes.
    pattern = np.sin(freq * points @ (w / np.linalg.norm(w)))
  elif kind == 2:  # 3D checker.
    pattern = np.sign(np.sin(freq * points[:, 0]) * np.sin(freq * points[:, 1]) * np.sin(freq * points[:, 2]))
  else:  # Smooth blotches.
    pattern = np.sin(freq * points[:, 0] + 2 * np.sin(1.7 * freq * points[:, 1])) * np.cos(freq * points[:, 2])
  return 1 + amp * pattern


def _random_colour(rng, dark=False, hue=None):
  """RGB in [0, 1]; `hue` (OpenCV 0..180) fixes the hue and keeps it saturated."""
  if hue is None:
    h, sat = rng.integers(0, 180), rng.integers(40, 255)
  else:
    h, sat = hue, rng.integers(120, 255)
  value = rng.integers(40, 120) if dark else rng.integers(90, 255)
  hsv = np.array([[[h, sat, value]]], np.uint8)
  return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255


# Real images tell categories apart by appearance as well as shape (a pretrained
# DINOv2 has learned both); random colours would leave only the ~60 px silhouette.
# So an object's main colour has its category's hue (12 hues around the circle,
# +-6 OpenCV units) with probability CATEGORY_HUE_PROB, else a random one.
CATEGORY_HUE_PROB = 0.75
CATEGORY_HUES = {name: 15 * k for k, name in enumerate(CATEGORIES)}


def _object_palette(rng, category):
  """Main, secondary and dark colours of one object."""
  hue = None
  if rng.random() < CATEGORY_HUE_PROB:
    hue = (CATEGORY_HUES[category] + int(rng.integers(-6, 7))) % 180
  return [_random_colour(rng, hue=hue), _random_colour(rng), _random_colour(rng, dark=True)]


def _sample_scene(rng, image_size, num_objects):
  height, width = image_size
  names = list(REGIMES)
  counts = np.array([len(REGIMES[n][2]) for n in names], np.float64)
  regime = names[rng.choice(len(names), p=counts / counts.sum())]
  cam_h_range, dist_range, cats = REGIMES[regime]
  fov = _u(rng, *FOV_RANGE_DEG)
  intr = geometry.intrinsics_from_fov(width, height, fov)
  intr[2:] += rng.uniform(-0.02, 0.02, 2) * np.array([width, height])
  cam_h = _u(rng, *cam_h_range)
  pitch = np.arctan2(cam_h, np.mean(dist_range)) + np.deg2rad(_u(rng, -6, 6))
  roll = np.deg2rad(_u(rng, -3, 3))
  fwd = np.array([np.cos(pitch), 0, -np.sin(pitch)])
  right = np.array([0., -1., 0.])
  down = np.cross(fwd, right)
  r_cw = np.stack([right, down, fwd], axis=1) @ geometry.axis_angle_to_matrix([0, 0, 1], roll)
  r_wc = r_cw.T
  cam = np.array([0., 0., cam_h])
  tan_half = np.tan(np.deg2rad(fov) / 2)

  count = int(rng.integers(num_objects[0], num_objects[1] + 1))
  objects, placed = [], []
  for _ in range(count):
    category = cats[rng.integers(len(cats))]
    size, parts = sample_shape(rng, category, regime)
    footprint = 0.5 * np.hypot(size[0], size[1])
    for _ in range(30):
      dist = _u(rng, *dist_range)
      lateral = _u(rng, -0.85, 0.85) * dist * tan_half
      pos = np.array([dist, lateral])
      if all(np.linalg.norm(pos - q) > footprint + r for q, r in placed):
        break
    else:
      continue
    placed.append((pos, footprint))
    if rng.random() < FACING_PROB:  # Front (+X) towards the camera, give or take.
      yaw = np.arctan2(-pos[1], -pos[0]) + np.deg2rad(_u(rng, -FACING_SPREAD_DEG, FACING_SPREAD_DEG))
    else:
      yaw = _u(rng, 0, 2 * np.pi)
    r_ow = _rot_z(yaw)
    if rng.random() < 0.2:  # Tilted: rests on a box edge or corner.
      axis = np.array([*rng.normal(size=2), 0.])
      r_ow = geometry.axis_angle_to_matrix(axis, np.deg2rad(_u(rng, 8, 30))) @ r_ow
    lift = np.abs(r_ow[2]) @ size / 2  # Lowest box corner on the ground.
    t_w = np.array([pos[0], pos[1], lift])
    palette = _object_palette(rng, category)
    objects.append(dict(category=category, size=size, parts=parts, rotation=r_wc @ r_ow,
                        translation=r_wc @ (t_w - cam), palette=palette, texture=_texture(rng)))
  light = np.array([_u(rng, -.6, .6), _u(rng, -1, -.3), _u(rng, -.8, .2)])
  background = dict(
      kind=int(rng.integers(0, 2)), sky=(_random_colour(rng), _random_colour(rng)),
      ground=(_random_colour(rng), _random_colour(rng)), ground_tile=_u(rng, .2, 1.5) * np.mean(dist_range) / 3,
      ground_kind=int(rng.integers(0, 3)), wall=_random_colour(rng), wall_tex=_texture(rng),
      wall_dist=_u(rng, 1.3, 2.5) * dist_range[1])
  return dict(regime=regime, intrinsics=intr, r_cw=r_cw, cam=cam, objects=objects,
              light=light / np.linalg.norm(light), background=background)


def _rays_near_box(uv: np.ndarray, intrinsics: np.ndarray, rotation: np.ndarray,
                   translation: np.ndarray, half: np.ndarray, grid_width: int) -> np.ndarray:
  """Indices of the grid points `uv (N, 2)` whose rays may hit the box `(R, t, half)`.

  A box wholly in front of the camera projects into the convex hull of its
  projected corners, so a ray outside their bounding rectangle (grown by a pixel
  against rounding) misses it. This only skips rays; the hits of the others are
  computed as before, so the renders are bit-identical with and without it. A
  box reaching behind the image plane keeps every ray.

  `uv` is a row-major grid `grid_width` wide (`geometry.pixel_centers`: u the same down a
  column, v along a row), so the rectangle's columns and rows are found on one row and
  one column: the indices a test of every point would give, in the same order, for
  ~1/100 of the comparisons (that test was 13 % of the renderer's ray casting).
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


def _cast_rays(scene: dict, uv: np.ndarray, height: int,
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
      colour[sel] = bg["wall"] * _apply_texture(bg["wall_tex"], p_w / 3)[:, None]

  # Objects: cull with the object's box (its image rectangle, then the box), then
  # intersect its parts.
  for k, obj in enumerate(scene["objects"]):
    rot, trans = obj["rotation"], obj["translation"]
    o_obj = -trans @ rot  # R^T (0 - t)
    d_obj = d @ rot  # R^T d, row-wise (all rays: a row's product is the same in any subset).
    half = obj["size"] / 2 + 1e-6
    near = _rays_near_box(uv, intr, rot, trans, half, grid_width)
    safe = np.where(np.abs(d_obj[near]) < 1e-15, 1e-15, d_obj[near])
    t_box, _ = _ray_box(o_obj, safe, 1.0 / safe, np.zeros(3), half, with_normal=False)
    cand = near[t_box < depth[near]]
    if not len(cand):
      continue
    t, n, part = _cast_object(o_obj, d_obj[cand], obj["size"], obj["parts"])
    closer = t < depth[cand]
    sel, t, n, part = cand[closer], t[closer], n[closer], part[closer]
    depth[sel] = t
    owner[sel] = k
    normal[sel] = n @ rot.T
    hit = o_obj + t[:, None] * d_obj[sel]
    local[sel] = hit
    palette = np.stack(obj["palette"])
    colour_idx = np.array([p.colour for p in obj["parts"]])[part]
    colour[sel] = palette[colour_idx] * _apply_texture(obj["texture"], hit)[:, None]

  return dict(depth=depth, owner=owner, normal=normal, colour=colour, local=local, d=d)


@dataclasses.dataclass(frozen=True)
class LidarPattern:
  """Where a spinning LiDAR at the camera centre returns points, in image terms.

  Beams at equal elevation steps (`line_spacing_px` apart at the principal
  point: the curves `v = cy - fy tan(el) sqrt(1 + x^2)` with `x = (u - cx) / fx`),
  points along each beam at equal azimuth steps (`point_spacing_px` apart at
  the principal point), each return lost with probability `dropout`. A pixel
  of a grid of pitch `step` gets a return where a beam point falls within half
  a pitch of its centre in both directions. Defaults: 1 / (8 x 3) of the
  pixels less 10 % dropout, ~3.8 %, KITTI's order (its projected HDL-64 scans
  cover about 4-5 % of the image pixels they reach).
  """
  line_spacing_px: float = 8.0
  point_spacing_px: float = 3.0
  dropout: float = 0.1

  def returns(self, phase: tuple[float, float], uv: np.ndarray, intrinsics: Any,
              rng: np.random.Generator, step: float = 1.0) -> np.ndarray:
    """`(N, 2)` pixel centres `(u, v)` of a grid of pitch `step` -> `(N,)` bool hit.

    `phase`: the beam and azimuth grids' offsets as fractions of a step, in
    [0, 1)^2 (a frame draws them once); `rng` draws the dropout (one per pixel).
    """
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    d_el = np.arctan(self.line_spacing_px / fy)
    d_az = np.arctan(self.point_spacing_px / fx)
    el0, az0 = phase[0] * d_el, phase[1] * d_az
    x = (uv[:, 0] - cx) / fx
    y = -(uv[:, 1] - cy) / fy
    stretch = np.sqrt(1.0 + x * x)
    # The beam nearest in elevation, and where it crosses this pixel's column.
    beam = el0 + d_el * np.round((np.arctan2(y, stretch) - el0) / d_el)
    v_beam = cy - fy * np.tan(beam) * stretch
    az = az0 + d_az * np.round((np.arctan(x) - az0) / d_az)
    u_point = cx + fx * np.tan(az)
    hit = (np.abs(uv[:, 1] - v_beam) < step / 2) & (np.abs(uv[:, 0] - u_point) < step / 2)
    return hit & (rng.uniform(size=len(uv)) >= self.dropout)


SYMMETRIC_LABELS = ("arbitrary", "as_rendered")


def _label_turn(rng: np.random.Generator, category: str) -> np.ndarray | None:
  """The turn about +Z from the rendered frame to the label frame (None: the same)."""
  kind = categories.symmetry(category)
  if kind == "z":
    return _rot_z(rng.uniform(0, 2 * np.pi))
  if kind == "z180":
    return geometry.z_turns(2)[int(rng.random() < 0.5)]
  return None


def _check_symmetric_labels(symmetric_labels: str) -> None:
  if symmetric_labels not in SYMMETRIC_LABELS:
    raise ValueError(f"symmetric_labels must be one of {SYMMETRIC_LABELS}, got "
                     f"{symmetric_labels!r}")


def render_frame(rng: np.random.Generator, image_size: tuple[int, int] = (256, 256), *,
                 num_objects: tuple[int, int] = (3, 6), nocs_downscale: float = 1.0,
                 min_pixels: int | None = None, first_object_id: int | None = None,
                 normalization: str = "diagonal", map_alignment: str = "block",
                 lidar: LidarPattern | None = None,
                 symmetric_labels: str = "arbitrary") -> dict:
  """Renders one random scene and its release-format maps.

  Args:
    rng: the frame's generator (all randomness comes from it).
    image_size: `(H, W)` of the rendered image.
    num_objects: inclusive range of objects tried per scene (placement may drop some).
    nocs_downscale: image / NOCS-map resolution.
    min_pixels: objects with fewer visible pixels are dropped (their pixels
      become unknown); default `max(10, H * W / 2000)`.
    first_object_id: ids are `first, first + 1, ...`; default random in
      [1, 1000] so ids are not always 1..K.
    normalization: NOCS normalisation for `nocs_prep`.
    map_alignment: where the maps' pixels sit at `nocs_downscale > 1`
      (`geometry.MAP_ALIGNMENTS`); the NOCS of a map pixel is the surface
      point seen through its centre.
    lidar: NOCS (and the returned depth) only at this pattern's returns,
      masks dense (the module doc); None = dense NOCS.
    symmetric_labels: `"arbitrary"` (a symmetric object's label frame is its
      rendered frame turned by a random symmetry, the module doc) or
      `"as_rendered"`.

  Returns:
    dict with `image` uint8 `(H, W, 3)`, `depth` float32 `(H, W)` metres
    (0 = no surface or, with `lidar`, no return), `instance_ids` uint16
    `(H, W)` rendered ids (0 sky/ground, 65535 dropped objects), `intrinsics` `(4,)`, `objects`
    (list[release.ObjectAnnotation], canonical boxes), `nocs_raw` uint16
    `(h, w, 4)` and `instances` uint16 `(h, w)` (from `nocs_prep`),
    `object_coords` float32 `(H, W, 3)` the renderer's hit points in the
    object's (label) frame (for tests; NaN off objects), `regime` str.
  """
  _check_symmetric_labels(symmetric_labels)
  label_rng = rng.spawn(1)[0]  # Its own stream: the scene's draws are unchanged.
  height, width = image_size
  scene = _sample_scene(rng, image_size, num_objects)
  intr = scene["intrinsics"]
  uv = geometry.pixel_centers(height, width).reshape(-1, 2)
  depth, owner, normal, colour, local, d = _cast_rays(scene, uv, height, width).values()

  # Lambertian shading (normals facing the camera).
  hit_any = np.isfinite(depth)
  flip = np.sum(normal * d, -1) > 0
  normal[flip] *= -1
  lam = np.clip(-(normal @ scene["light"]), 0, 1)
  shade = np.where(hit_any, 0.35 + 0.65 * lam, 1.0)
  rgb = colour * shade[:, None] + rng.normal(0, 0.012, colour.shape)
  image = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(height, width, 3)
  depth = np.where(hit_any, depth, 0.0).reshape(height, width)

  # Annotations: visible objects only; ids from the rendered owner map.
  min_pixels = max(10, height * width // 2000) if min_pixels is None else min_pixels
  first = int(rng.integers(1, 1001)) if first_object_id is None else first_object_id
  owner = owner.reshape(height, width)
  instance_ids = np.zeros((height, width), np.uint16)
  objects = []
  id_of_owner = np.full(len(scene["objects"]) + 1, release.BACKGROUND_ID, np.int64)  # [-1]: none.
  for k, obj in enumerate(scene["objects"]):
    pixels = owner == k
    if pixels.sum() < min_pixels:
      instance_ids[pixels] = release.UNKNOWN_ID
      id_of_owner[k] = release.UNKNOWN_ID
      continue
    object_id = first + len(objects)
    instance_ids[pixels] = object_id
    id_of_owner[k] = object_id
    rotation = obj["rotation"]
    turn = _label_turn(label_rng, obj["category"]) if symmetric_labels == "arbitrary" else None
    if turn is not None:  # Label frame = rendered frame turned: (R g^T, turn_nocs(n, g)).
      rotation = rotation @ turn.T
      on_object = owner.reshape(-1) == k
      local[on_object] = local[on_object] @ turn.T  # Hit points in the label frame.
    objects.append(release.ObjectAnnotation(
        object_id=object_id, category=obj["category"], rotation=rotation,
        translation=obj["translation"], size=obj["size"]))
  if lidar is not None:  # Drawn last: the dense version of the frame is the same frame.
    phase = (float(rng.uniform()), float(rng.uniform()))
    depth = np.where(lidar.returns(phase, uv, intr, rng).reshape(height, width), depth, 0.0)
  if nocs_downscale == 1:
    nocs_raw, instances = nocs_prep.compute_maps(
        depth, intr, objects, instance_ids, normalization=normalization)
  else:
    # Maps at 1/d: rays through the map pixels' own centres (`map_alignment`), so each map
    # pixel's NOCS is the surface seen exactly there (a block-splat of the full-res points
    # would be off its block centre by up to (d - 1) / 2 px). The maps are then computed on
    # the map grid as an image of its own: intrinsics in map pixels.
    h, w = nocs_prep.map_size(image_size, nocs_downscale)
    map_uv = geometry.pixel_centers(h, w, nocs_downscale, map_alignment).reshape(-1, 2)
    cast = _cast_rays(scene, map_uv, height, w)
    map_depth = np.where(np.isfinite(cast["depth"]), cast["depth"], 0.0).reshape(h, w)
    map_ids = id_of_owner[cast["owner"]].reshape(h, w)
    if lidar is not None:  # The same beams on the map grid (a return per map pixel pitch).
      hits = lidar.returns(phase, map_uv, intr, rng, nocs_downscale).reshape(h, w)
      map_depth = np.where(hits, map_depth, 0.0)
    shift = geometry.map_pixel_shift(nocs_downscale, map_alignment)
    map_k = np.asarray(intr, np.float64) / nocs_downscale + [0.0, 0.0, shift, shift]
    nocs_raw, instances = nocs_prep.compute_maps(
        map_depth, map_k, objects, map_ids, normalization=normalization)
  return dict(image=image, depth=depth.astype(np.float32), instance_ids=instance_ids,
              intrinsics=intr, objects=objects, nocs_raw=nocs_raw, instances=instances,
              object_coords=local.reshape(height, width, 3).astype(np.float32),
              regime=scene["regime"])


def frame_rng(seed: int, split: str, index: int) -> np.random.Generator:
  """The generator of frame `index` of `split` (independent of the frame count)."""
  return np.random.default_rng([int(seed), SPLIT_SEEDS[split], int(index)])


def frame_names(split: str, index: int) -> tuple[str, str]:
  """(image_name relative to the images root, omninocs_name)."""
  return f"{split}/{index:06d}.png", f"{SUBSET}/{split}/{index:06d}"


def images_root(out_dir: Any) -> pathlib.Path:
  """Root that `image_name` is relative to."""
  return pathlib.Path(out_dir) / IMAGES_DIR / SUBSET


def depth_root(out_dir: Any) -> pathlib.Path:
  """Root of the depth PNGs (same relative names as the images)."""
  return pathlib.Path(out_dir) / DEPTH_DIR / SUBSET


def generate_release(out_dir: Any, num_frames_per_split: Mapping[str, int],
                     image_size: tuple[int, int] = (256, 256), seed: int = 0, *,
                     nocs_downscale: float = 1.0, num_objects: tuple[int, int] = (3, 6),
                     write_depth: bool = True, num_workers: int = 1,
                     normalization: str = "diagonal",
                     map_alignment: str = "block", lidar_splits: tuple[str, ...] = (),
                     lidar: LidarPattern = LidarPattern(),
                     symmetric_labels: str = "arbitrary") -> pathlib.Path:
  """Renders and writes a synthetic release (layout in the module doc).

  Args:
    out_dir: output folder (created).
    num_frames_per_split: e.g. `{"train": 64, "val": 16, "test": 16}`.
    image_size: `(H, W)` rendered image size.
    seed: dataset seed; frame i of a split is always the same frame.
    nocs_downscale: image / NOCS-map resolution.
    num_objects: inclusive range of objects per scene.
    write_depth: also write the 16-bit millimetre depth PNGs.
    num_workers: rendering processes (frames are independent; the output is
      the same for any count). 1 renders in this process.
    normalization: NOCS convention of the written maps, `"diagonal"` (paper
      eq. 1) or `"per_axis"` (the unit cube); the scenes are the same.
    map_alignment: where the map pixels sit at `nocs_downscale > 1`
      (`geometry.MAP_ALIGNMENTS`: block-centred or a `[::d]` subsample).
    lidar_splits: splits whose NOCS are sparse, on `lidar`'s returns (the
      module doc); the others are dense. Frame i is the same scene either way.
    lidar: the scan pattern of `lidar_splits`.
    symmetric_labels: `render_frame`'s: `"arbitrary"` (symmetric objects' label
      frames turned by a random symmetry) or `"as_rendered"`.

  Returns:
    The release root `out_dir/omninocs`.
  """
  out_dir = pathlib.Path(out_dir)
  root = out_dir / RELEASE_DIR
  for split in (*num_frames_per_split, *lidar_splits):
    if split not in release.SPLITS:
      raise ValueError(f"unknown split {split!r}; expected one of {release.SPLITS}")
  geometry.nocs_scale(np.ones(3), normalization)  # Refuses an unknown name before any work.
  geometry.map_pixel_shift(nocs_downscale, map_alignment)  # Likewise.
  _check_symmetric_labels(symmetric_labels)
  jobs = [_FrameJob(out_dir, seed, split, index, tuple(image_size), tuple(num_objects),
                    float(nocs_downscale), bool(write_depth), normalization, map_alignment,
                    lidar if split in lidar_splits else None, symmetric_labels)
          for split, count in num_frames_per_split.items() for index in range(int(count))]
  if num_workers > 1 and len(jobs) > 1:
    with worker_pool.process_pool(num_workers) as pool:
      # Chunks of 16 frames (~1 s): the last ones leave a core idle for that long, not for
      # the ~10 s of the 137-frame chunks that len / (8 workers) made of the default build.
      frames = list(pool.map(_render_and_write, jobs, chunksize=16))
  else:
    frames = [_render_and_write(job) for job in jobs]
  for split in num_frames_per_split:
    release.write_metadata(root, SUBSET, split, [f for f in frames if f.split == split])
  return root


@dataclasses.dataclass(frozen=True)
class _FrameJob:
  """Everything one worker needs to render and write one frame (picklable)."""
  out_dir: pathlib.Path
  seed: int
  split: str
  index: int
  image_size: tuple[int, int]
  num_objects: tuple[int, int]
  nocs_downscale: float
  write_depth: bool
  normalization: str = "diagonal"
  map_alignment: str = "block"
  lidar: LidarPattern | None = None
  symmetric_labels: str = "arbitrary"


def _render_and_write(job: _FrameJob) -> release.Frame:
  """Renders frame `job.index` of `job.split` and writes its maps, image and depth."""
  cv2.setNumThreads(1)  # One frame per process; the pool provides the parallelism.
  out = render_frame(frame_rng(job.seed, job.split, job.index), job.image_size,
                     num_objects=job.num_objects, nocs_downscale=job.nocs_downscale,
                     normalization=job.normalization, map_alignment=job.map_alignment,
                     lidar=job.lidar, symmetric_labels=job.symmetric_labels)
  image_name, omninocs_name = frame_names(job.split, job.index)
  frame = release.Frame(image_name=image_name, omninocs_name=omninocs_name,
                        nocs_image_downscale=job.nocs_downscale,
                        intrinsics=out["intrinsics"], objects=out["objects"], subset=SUBSET,
                        split=job.split, image_size=job.image_size)
  release.write_frame_maps(job.out_dir / RELEASE_DIR, frame, out["nocs_raw"], out["instances"])
  _write_png(images_root(job.out_dir) / image_name, cv2.cvtColor(out["image"], cv2.COLOR_RGB2BGR))
  if job.write_depth:
    mm = np.round(out["depth"] / DEPTH_UNITS)
    _write_png(depth_root(job.out_dir) / image_name,
               np.where(mm < 65535, mm, 0).astype(np.uint16))  # Beyond 65.5 m: no depth.
  return frame


def _write_png(path: pathlib.Path, image: np.ndarray) -> None:
  path.parent.mkdir(parents=True, exist_ok=True)
  if not cv2.imwrite(str(path), image):
    raise OSError(f"cannot write {path}")
