"""6D and allocentric rotation round trips; NumPy and JAX agree."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax import geometry


def test_6d_round_trip_numpy_and_jax():
  rots = geometry.random_rotations(np.random.default_rng(0), 100)
  six = geometry.matrix_to_rotation_6d(rots)
  assert six.shape == (100, 6)
  np.testing.assert_allclose(six[:, :3], rots[:, :, 0])
  np.testing.assert_allclose(geometry.rotation_6d_to_matrix(six), rots, atol=1e-12)
  back = geometry.rotation_6d_to_matrix(jnp.asarray(six, jnp.float32))
  assert isinstance(back, jax.Array)
  np.testing.assert_allclose(np.asarray(back), rots, atol=1e-5)


def test_6d_gram_schmidt_of_unnormalised_input():
  # Columns scaled and the second skewed towards the first: Gram-Schmidt
  # must recover the rotation.
  r = geometry.axis_angle_to_matrix([1, 2, 3], 0.7)
  six = np.concatenate([3.0 * r[:, 0], 2.0 * r[:, 1] + 0.5 * r[:, 0]])
  np.testing.assert_allclose(geometry.rotation_6d_to_matrix(six), r, atol=1e-12)


def test_6d_is_differentiable_in_jax():
  six = jnp.asarray(geometry.matrix_to_rotation_6d(np.eye(3)) + 0.1)
  grad = jax.grad(lambda x: jnp.sum(geometry.rotation_6d_to_matrix(x) ** 3))(six)
  assert np.all(np.isfinite(np.asarray(grad)))


def test_allocentric_round_trip():
  rng = np.random.default_rng(1)
  rots = geometry.random_rotations(rng, 50)
  rays = rng.normal(size=(50, 3)) * [1, 1, 0.2] + [0, 0, 2]
  allo = geometry.egocentric_to_allocentric(rots, rays)
  np.testing.assert_allclose(geometry.allocentric_to_egocentric(allo, rays), rots, atol=1e-12)
  for r in allo:
    assert geometry.rotation_error(r) is None


def test_allocentric_equals_egocentric_on_optical_axis():
  rots = geometry.random_rotations(np.random.default_rng(2), 10)
  np.testing.assert_allclose(
      geometry.egocentric_to_allocentric(rots, np.array([0, 0, 5.0])), rots, atol=1e-12)


def test_ray_rotation_is_minimal_and_maps_z_to_ray():
  ray = np.array([0.3, -0.4, 1.0])
  r = geometry.ray_rotation(ray)
  np.testing.assert_allclose(r @ [0, 0, 1], ray / np.linalg.norm(ray), atol=1e-12)
  assert geometry.rotation_error(r) is None
  # Minimal: the rotation axis is perpendicular to both Z and the ray, so
  # the vector z x ray is left unchanged.
  axis = np.cross([0, 0, 1], ray)
  np.testing.assert_allclose(r @ axis, axis, atol=1e-12)
  # Angle equals the angle between Z and the ray.
  angle = np.arccos((np.trace(r) - 1) / 2)
  assert angle == pytest.approx(np.arccos(ray[2] / np.linalg.norm(ray)), abs=1e-12)


def test_allocentric_same_appearance_for_translated_object():
  # An object that keeps its egocentric rotation while moving sideways
  # changes its allocentric rotation by the ray rotation (it looks turned).
  r = np.eye(3)
  allo = geometry.egocentric_to_allocentric(r, [1.0, 0, 1.0])
  np.testing.assert_allclose(allo, geometry.axis_angle_to_matrix([0, 1, 0], -np.pi / 4),
                             atol=1e-12)



def test_allocentric_hand_value_with_a_turned_object():
  # Ray (1, 0, 1): R_ray = Ry(+45 deg) takes +Z onto it (SPEC §2, minimal
  # rotation about z x ray = +Y). R_ego = Rz(90 deg) = [[0, -1, 0], [1, 0, 0],
  # [0, 0, 1]]. By hand, with h = 1 / sqrt(2), Ry(-45) = [[h, 0, -h], [0, 1, 0],
  # [h, 0, h]] and R_allo = R_ray^T R_ego = Ry(-45) Rz(90) (rows of Ry(-45)
  # times the columns of Rz(90)). The other order, R_ego R_ray^T, gives
  # [[0, -1, 0], [h, 0, -h], [h, 0, h]] instead.
  h = 1 / np.sqrt(2)
  ray = np.array([1.0, 0.0, 1.0])
  r_ego = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
  r_allo = np.array([[0.0, -h, -h], [1.0, 0.0, 0.0], [0.0, -h, h]])
  np.testing.assert_allclose(geometry.ray_rotation(ray),
                             [[h, 0, h], [0, 1, 0], [-h, 0, h]], atol=1e-12)
  np.testing.assert_allclose(geometry.egocentric_to_allocentric(r_ego, ray), r_allo, atol=1e-12)
  np.testing.assert_allclose(geometry.allocentric_to_egocentric(r_allo, ray), r_ego, atol=1e-12)

@pytest.mark.parametrize("matrix, message", [
    (np.diag([1.0, 1.0, -1.0]), "det"),
    (np.eye(3) * 1.1, "orthonormal"),
    (np.full((3, 3), np.nan), "NaN"),
    (np.eye(2), "shape"),
])
def test_rotation_error_messages(matrix, message):
  assert message in geometry.rotation_error(matrix)


def test_random_rotations_are_rotations():
  for r in geometry.random_rotations(np.random.default_rng(3), 20):
    assert geometry.rotation_error(r, atol=1e-10) is None


def test_angle_between_axes():
  r = geometry.axis_angle_to_matrix([0, 0, 1], np.deg2rad(30))
  assert np.rad2deg(geometry.angle_between_axes(np.eye(3), r, 0)) == pytest.approx(30)
  assert np.rad2deg(geometry.angle_between_axes(np.eye(3), r, 2)) == pytest.approx(0, abs=1e-6)
