"""Small scene builders shared by the evaluation tests."""

import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.data.release import ObjectAnnotation, UNKNOWN_ID
from nocsformer_jax.evaluation.evaluator import FrameMaps

_CATEGORIES = ("car", "chair", "bottle", "table", "mug")


def make_objects(rng, n, first_id=1, categories=_CATEGORIES, score=None):
  """`n` random, well-separated GT boxes in front of the camera."""
  rots = geometry.random_rotations(rng, n)
  out = []
  for i in range(n):
    out.append(ObjectAnnotation(
        object_id=first_id + i, category=categories[i % len(categories)], rotation=rots[i],
        translation=np.array([3.0 * i - 3.0, rng.uniform(-0.5, 0.5), 8.0 + rng.uniform(0, 1)]),
        size=rng.uniform(0.5, 2.0, size=3), score=score))
  return out


def make_maps(rng, objects, h=24, w=32, unknown=True):
  """GT maps: one rectangle per object (ids), random NOCS in [0, 0.9], a few unknown pixels."""
  instances = np.zeros((h, w), np.uint16)
  for k, obj in enumerate(objects):
    r0, c0 = 2 + (k % 3) * 7, 2 + (k // 3) * 10
    instances[r0:r0 + 6, c0:c0 + 8] = obj.object_id
  if unknown:
    instances[-2:, :] = UNKNOWN_ID
  nocs = rng.uniform(0.0, 0.9, size=(h, w, 3))
  valid = (instances != 0) & (instances != UNKNOWN_ID)
  valid[3, 3] = False  # A hole in the NOCS of the first object.
  return FrameMaps(nocs, valid, instances)


def as_prediction(objects, score=1.0):
  import dataclasses
  return [dataclasses.replace(o, score=score) for o in objects]


@pytest.fixture
def scenes():
  class _S:
    make_objects = staticmethod(make_objects)
    make_maps = staticmethod(make_maps)
    as_prediction = staticmethod(as_prediction)
  return _S
