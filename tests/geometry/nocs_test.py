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


def test_z_turns_are_exact_at_identity_and_half_turn():
  turns = geometry.z_turns(12)
  assert turns.shape == (12, 3, 3)
  np.testing.assert_array_equal(turns[0], np.eye(3))
  np.testing.assert_array_equal(turns[6], np.diag([-1.0, -1.0, 1.0]))
  np.testing.assert_allclose(turns[3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
  for t in turns:
    np.testing.assert_allclose(t @ t.T, np.eye(3), atol=1e-15)
  with pytest.raises(ValueError):
    geometry.z_turns(0)


def test_turn_nocs_hand_values():
  half = geometry.z_turns(2)[1]
  np.testing.assert_allclose(geometry.turn_nocs(np.asarray([0.2, 0.3, 0.7]), half),
                             [0.8, 0.7, 0.7], atol=1e-15)
  quarter = geometry.z_turns(4)[1]  # +90 deg about Z: (x, y) -> (-y, x) about the centre.
  np.testing.assert_allclose(geometry.turn_nocs(np.asarray([0.9, 0.5, 0.1]), quarter),
                             [0.5, 0.9, 0.1], atol=1e-15)


@pytest.mark.parametrize("normalization,size", [("diagonal", (0.3, 0.5, 0.9)),
                                                ("per_axis", (0.4, 0.4, 0.9))])
def test_a_turned_label_describes_the_same_camera_points(normalization, size):
  # (R, n) and (R g^T, turn_nocs(n, g)) are the same object (turn_nocs's docstring).
  rng = np.random.default_rng(0)
  rotation = geometry.random_rotations(rng, 1)[0]
  translation, size = np.asarray([0.2, -0.1, 3.0]), np.asarray(size)
  nocs = rng.uniform(0.1, 0.9, size=(50, 3))
  want = geometry.camera_from_nocs(nocs, rotation, translation, size, normalization)
  for turn in geometry.z_turns(12):
    got = geometry.camera_from_nocs(geometry.turn_nocs(nocs, turn), rotation @ turn.T,
                                    translation, size, normalization)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_turn_nocs_takes_jax_arrays_and_broadcasts():
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  nocs = np.random.default_rng(1).uniform(size=(2, 5, 3))
  turns = geometry.z_turns(4)
  got = geometry.turn_nocs(jnp.asarray(nocs, jnp.float32)[:, None], jnp.asarray(turns)[None, :, None])
  assert got.shape == (2, 4, 5, 3)
  np.testing.assert_allclose(got[1, 2], geometry.turn_nocs(nocs[1], turns[2]), atol=1e-6)
