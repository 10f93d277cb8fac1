"""Synthetic scenes: variety, category balance, fronts towards the camera."""

import numpy as np

from nocsformer_jax.data import categories
from nocsformer_jax.data import synthetic
from nocsformer_jax.data.synthetic import scenes


def test_scene_variety():
  rng = np.random.default_rng(0)
  seen, tilted, fovs = set(), 0, []
  for _ in range(40):
    scene = scenes.sample_scene(rng, (64, 64), (3, 6))
    fovs.append(2 * np.degrees(np.arctan(32 / scene["intrinsics"][0])))
    for obj in scene["objects"]:
      seen.add(obj["category"])
      up = scene["r_cw"] @ obj["rotation"][:, 2]  # Object +Z in the world.
      tilted += up[2] < np.cos(np.radians(5))
  assert len(seen) >= 8 and all(categories.is_known(c) for c in seen)
  assert tilted > 0
  lo, hi = synthetic.FOV_RANGE_DEG
  assert lo - 1e-6 <= min(fovs) and max(fovs) <= hi + 1e-6 and max(fovs) - min(fovs) > 15


def test_every_category_is_one_twelfth_of_the_objects():
  rng = np.random.default_rng(1)
  counts = dict.fromkeys(synthetic.CATEGORIES, 0)
  for _ in range(1500):
    for obj in scenes.sample_scene(rng, (64, 64), (1, 1))["objects"]:
      counts[obj["category"]] += 1
  total = sum(counts.values())
  # Binomial sd at p = 1/12 over ~1500 draws is ~0.007: 0.03 is > 4 sd.
  assert all(abs(n / total - 1 / 12) < 0.03 for n in counts.values()), counts


def test_fronts_face_the_camera_at_the_stated_rate():
  rng = np.random.default_rng(3)
  within, total = 0, 0
  for _ in range(300):
    scene = scenes.sample_scene(rng, (64, 64), (3, 6))
    up = scene["r_cw"].T @ np.array([0., 0., 1.])  # World up in the camera frame.
    for obj in scene["objects"]:
      front, to_camera = obj["rotation"][:, 0], -obj["translation"]
      front, to_camera = (v - (v @ up) * up for v in (front, to_camera))  # On the ground.
      cos = front @ to_camera / np.linalg.norm(front) / np.linalg.norm(to_camera)
      within += cos >= np.cos(np.deg2rad(synthetic.FACING_SPREAD_DEG))
      total += 1
  # Facing objects are within the spread (a tilt, 20 % of objects, shifts the
  # heading by a few degrees: only near the edges), uniform ones with p = 2 * spread / 360.
  p_uniform = 2 * synthetic.FACING_SPREAD_DEG / 360
  expected = synthetic.FACING_PROB + (1 - synthetic.FACING_PROB) * p_uniform
  assert abs(within / total - expected) < 0.05, (within, total, expected)
