"""Random scenes: a pinhole camera above a ground plane, looking slightly down at 3-6 objects.

Scenes come in three regimes so object sizes stay metric and plausible: `tabletop` (mug,
bottle, bowl, can, books, laptop, monitor), `room` (chair, table, sofa, box) and `street`
(car), drawn so that every category is 1/12 of the objects. The camera's horizontal FOV is
35-65 degrees, its principal point jittered. Objects get random size, yaw (mostly front
towards the camera), position on the ground (no interpenetration, occlusion between them),
some are tilted (resting on a box corner), a palette and a procedural texture
(`appearance`); the background is a sky gradient or a back wall over a textured ground,
lit by a random light.
"""

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data.synthetic import appearance
from nocsformer_jax.data.synthetic.shapes import sample_shape
from nocsformer_jax.data.synthetic.shapes import uniform

# Each of the 12 categories is in one regime and `sample_scene` draws a regime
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


def rot_z(a):
  """`(3, 3)` rotation by angle `a` (radians) about +Z."""
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, -s, 0.], [s, c, 0.], [0., 0., 1.]])


def sample_scene(rng: np.random.Generator, image_size: tuple[int, int],
                 num_objects: tuple[int, int]) -> dict:
  """One random scene for a camera of `image_size` `(H, W)`.

  Returns a dict: `regime`, `intrinsics (4,)`, `r_cw (3, 3)` (world -> camera) and `cam (3,)`
  (camera centre, world frame), `objects` (dicts of `category`, `size (3,)`, `parts`,
  `rotation`, `translation` (object -> camera), `palette`, `texture`; `num_objects` is the
  inclusive range tried, placement may drop some), `light (3,)` (unit, camera frame) and
  `background` (sky, ground and wall colours and textures).
  """
  height, width = image_size
  names = list(REGIMES)
  counts = np.array([len(REGIMES[n][2]) for n in names], np.float64)
  regime = names[rng.choice(len(names), p=counts / counts.sum())]
  cam_h_range, dist_range, cats = REGIMES[regime]
  fov = uniform(rng, *FOV_RANGE_DEG)
  intr = geometry.intrinsics_from_fov(width, height, fov)
  intr[2:] += rng.uniform(-0.02, 0.02, 2) * np.array([width, height])
  cam_h = uniform(rng, *cam_h_range)
  pitch = np.arctan2(cam_h, np.mean(dist_range)) + np.deg2rad(uniform(rng, -6, 6))
  roll = np.deg2rad(uniform(rng, -3, 3))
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
      dist = uniform(rng, *dist_range)
      lateral = uniform(rng, -0.85, 0.85) * dist * tan_half
      pos = np.array([dist, lateral])
      if all(np.linalg.norm(pos - q) > footprint + r for q, r in placed):
        break
    else:
      continue
    placed.append((pos, footprint))
    if rng.random() < FACING_PROB:  # Front (+X) towards the camera, give or take.
      yaw = np.arctan2(-pos[1], -pos[0]) + np.deg2rad(
          uniform(rng, -FACING_SPREAD_DEG, FACING_SPREAD_DEG))
    else:
      yaw = uniform(rng, 0, 2 * np.pi)
    r_ow = rot_z(yaw)
    if rng.random() < 0.2:  # Tilted: rests on a box edge or corner.
      axis = np.array([*rng.normal(size=2), 0.])
      r_ow = geometry.axis_angle_to_matrix(axis, np.deg2rad(uniform(rng, 8, 30))) @ r_ow
    lift = np.abs(r_ow[2]) @ size / 2  # Lowest box corner on the ground.
    t_w = np.array([pos[0], pos[1], lift])
    palette = appearance.object_palette(rng, category)
    objects.append(dict(category=category, size=size, parts=parts, rotation=r_wc @ r_ow,
                        translation=r_wc @ (t_w - cam), palette=palette,
                        texture=appearance.sample_texture(rng)))
  light = np.array([uniform(rng, -.6, .6), uniform(rng, -1, -.3), uniform(rng, -.8, .2)])
  colour = appearance.random_colour
  background = dict(  # Keyword arguments are drawn in the order written.
      kind=int(rng.integers(0, 2)), sky=(colour(rng), colour(rng)),
      ground=(colour(rng), colour(rng)),
      ground_tile=uniform(rng, .2, 1.5) * np.mean(dist_range) / 3,
      ground_kind=int(rng.integers(0, 3)), wall=colour(rng),
      wall_tex=appearance.sample_texture(rng), wall_dist=uniform(rng, 1.3, 2.5) * dist_range[1])
  return dict(regime=regime, intrinsics=intr, r_cw=r_cw, cam=cam, objects=objects,
              light=light / np.linalg.norm(light), background=background)
