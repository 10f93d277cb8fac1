"""NOCS <-> camera coordinates under both normalisations."""

import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax import geometry


@pytest.mark.parametrize("normalization", geometry.NORMALIZATIONS)
def test_round_trip(normalization):
  rng = np.random.default_rng(0)
  r = geometry.random_rotations(rng, 1)[0]
  t, size = rng.normal(size=3) + [0, 0, 5], rng.uniform(0.2, 3, size=3)
  points = rng.normal(size=(100, 3)) + t
  nocs = geometry.nocs_from_camera(points, r, t, size, normalization)
  np.testing.assert_allclose(geometry.camera_from_nocs(nocs, r, t, size, normalization), points,
                             atol=1e-12)
  jax_nocs = geometry.nocs_from_camera(jnp.asarray(points), jnp.asarray(r), jnp.asarray(t),
                                       jnp.asarray(size), normalization)
  np.testing.assert_allclose(np.asarray(jax_nocs), nocs, atol=1e-5)


def test_diagonal_normalisation_hand_values():
  # Box 3 x 4 x 12 (diagonal 13) at t, rotated 90 degrees about Z: object X
  # points along camera Y. The corner (+X, +Y, +Z) of the box maps to
  # 0.5 + (1.5, 2, 6) / 13.
  r = geometry.axis_angle_to_matrix([0, 0, 1], np.pi / 2)
  t, size = np.array([1.0, 2.0, 10.0]), np.array([3.0, 4.0, 12.0])
  corner = geometry.box_corners(r, t, size)[7]
  np.testing.assert_allclose(geometry.nocs_from_camera(corner[None], r, t, size)[0],
                             0.5 + np.array([1.5, 2, 6]) / 13, atol=1e-12)
  np.testing.assert_allclose(geometry.nocs_from_camera(corner[None], r, t, size, "per_axis")[0],
                             [1, 1, 1], atol=1e-12)
  np.testing.assert_allclose(geometry.nocs_from_camera(t[None], r, t, size)[0], [0.5] * 3)


def test_unknown_normalisation():
  with pytest.raises(ValueError, match="per_axis"):
    geometry.nocs_scale(np.ones(3), "cube")


def test_object_from_nocs():
  np.testing.assert_allclose(
      geometry.object_from_nocs(np.array([[1.0, 0.5, 0.0]]), np.array([3.0, 4.0, 0.0])),
      [[2.5, 0.0, -2.5]])
