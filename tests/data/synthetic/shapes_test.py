"""Synthetic shapes: parts fill a tight box, fronts where the canonical frame puts them."""

import numpy as np
import pytest

from nocsformer_jax.data import synthetic


@pytest.mark.parametrize("category", synthetic.CATEGORIES)
def test_parts_fill_a_tight_box(category):
  rng = np.random.default_rng(0)
  for regime in ("tabletop", "room", "street"):
    size, parts = synthetic.sample_shape(rng, category, regime)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for p in parts:
      if p.kind == "box":
        ext = p.half
      else:
        ext = np.full(3, p.half[0])
        ext[p.axis] = p.half[1]
      lo, hi = np.minimum(lo, p.centre - ext), np.maximum(hi, p.centre + ext)
    np.testing.assert_allclose(lo, -size / 2, atol=1e-9)
    np.testing.assert_allclose(hi, size / 2, atol=1e-9)


def test_semantic_fronts():
  rng = np.random.default_rng(0)
  size, parts = synthetic.sample_shape(rng, "chair")
  back = max(parts, key=lambda p: p.centre[2])  # The highest part is the back ...
  assert back.centre[0] < -size[0] / 4  # ... at -X: the chair faces +X.
  size, parts = synthetic.sample_shape(rng, "car")
  cabin = parts[1]
  assert cabin.centre[0] < 0  # Cabin set back: the hood is at +X.
  size, parts = synthetic.sample_shape(rng, "mug")
  handle_y = max(p.centre[1] for p in parts[1:])
  assert handle_y > parts[0].centre[1] + parts[0].half[0] * 0.9  # Handle on +Y.
