"""Synthetic appearance: category hues at the stated rate, textures around one."""

import cv2
import numpy as np

from nocsformer_jax.data import synthetic
from nocsformer_jax.data.synthetic import appearance


def test_main_colour_has_the_category_hue_at_the_stated_rate():
  rng = np.random.default_rng(2)
  hits, total = 0, 0
  for _ in range(100):
    for category in synthetic.CATEGORIES:
      main = appearance.object_palette(rng, category)[0]
      rgb = np.uint8(np.round(main * 255))[None, None]
      hue = int(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)[0, 0, 0])
      diff = abs((hue - synthetic.CATEGORY_HUES[category] + 90) % 180 - 90)
      hits += diff <= 7  # +-6 jitter, +-1 for the uint8 HSV round trip.
      total += 1
  # A random hue lands within +-7 of the category's with p = 15 / 180.
  expected = synthetic.CATEGORY_HUE_PROB + (1 - synthetic.CATEGORY_HUE_PROB) * 15 / 180
  assert abs(hits / total - expected) < 0.05, (hits, total)


def test_the_twelve_category_hues_are_distinct_and_around_the_circle():
  hues = sorted(synthetic.CATEGORY_HUES.values())
  assert len(hues) == len(synthetic.CATEGORIES) == 12
  assert hues == list(range(0, 180, 15))


def test_textures_modulate_brightness_around_one():
  rng = np.random.default_rng(4)
  points = rng.uniform(-1, 1, (500, 3))
  kinds = set()
  for _ in range(40):
    texture = appearance.sample_texture(rng)
    kind, _, amp, _ = texture
    kinds.add(kind)
    factor = appearance.apply_texture(texture, points)
    assert factor.shape == (500,)
    if kind == 0:
      np.testing.assert_array_equal(factor, 1.0)
    else:  # 1 + amp * pattern, pattern in [-1, 1].
      assert np.all(np.abs(factor - 1) <= amp + 1e-12) and factor.std() > 0
  assert kinds == {0, 1, 2, 3}
