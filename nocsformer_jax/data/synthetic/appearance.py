"""How the synthetic objects and backgrounds look: colours, palettes and procedural textures.

Real images tell categories apart by appearance as well as shape (a pretrained DINOv2 has
learned both); random colours would leave only the silhouette. So an object's main colour
has its category's hue (12 hues around the circle, +-6 OpenCV units) with probability
`CATEGORY_HUE_PROB`, else a random one; its secondary and dark colours are random.
"""

import cv2
import numpy as np

from nocsformer_jax.data.synthetic.shapes import CATEGORIES
from nocsformer_jax.data.synthetic.shapes import uniform

CATEGORY_HUE_PROB = 0.75
CATEGORY_HUES = {name: 15 * k for k, name in enumerate(CATEGORIES)}


def sample_texture(rng):
  """Random procedural texture: (kind, frequency, amplitude, axis weights)."""
  return (int(rng.integers(0, 4)), uniform(rng, 6, 30), uniform(rng, .08, .3),
          rng.normal(size=3))


def apply_texture(tex, points):
  """`(N,)` brightness factors of texture `tex` (`sample_texture`) at `points (N, 3)`."""
  kind, freq, amp, w = tex
  if kind == 0:
    return np.ones(len(points))
  if kind == 1:  # Stripes.
    pattern = np.sin(freq * points @ (w / np.linalg.norm(w)))
  elif kind == 2:  # 3D checker.
    pattern = np.sign(np.sin(freq * points[:, 0]) * np.sin(freq * points[:, 1])
                      * np.sin(freq * points[:, 2]))
  else:  # Smooth blotches.
    pattern = (np.sin(freq * points[:, 0] + 2 * np.sin(1.7 * freq * points[:, 1]))
               * np.cos(freq * points[:, 2]))
  return 1 + amp * pattern


def random_colour(rng, dark=False, hue=None):
  """RGB in [0, 1]; `hue` (OpenCV 0..180) fixes the hue and keeps it saturated."""
  if hue is None:
    h, sat = rng.integers(0, 180), rng.integers(40, 255)
  else:
    h, sat = hue, rng.integers(120, 255)
  value = rng.integers(40, 120) if dark else rng.integers(90, 255)
  hsv = np.array([[[h, sat, value]]], np.uint8)
  return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255


def object_palette(rng, category):
  """Main, secondary and dark colours of one object."""
  hue = None
  if rng.random() < CATEGORY_HUE_PROB:
    hue = (CATEGORY_HUES[category] + int(rng.integers(-6, 7))) % 180
  return [random_colour(rng, hue=hue), random_colour(rng), random_colour(rng, dark=True)]

