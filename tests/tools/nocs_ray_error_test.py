"""`tools/nocs_ray_error`: the error split along / across each cell's ray (hand-made cells)."""

import command_lines  # tests/helpers (conftest.py puts it on the path)
import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.tools import nocs_ray_error


def test_errors_along_and_across_the_ray_hand_made():
  # One 1x1 cell centred on the principal point: its ray is the camera +Z; the object is
  # turned 90 degrees about X (object -> camera), so in the object frame the ray is R^T e_z.
  rotation = geometry.axis_angle_to_matrix([1.0, 0.0, 0.0], np.pi / 2)
  ray_obj = rotation.T @ np.array([0.0, 0.0, 1.0])
  boxes = np.array([[[40.0, 40.0, 60.0, 60.0]]])
  k = np.array([[100.0, 100.0, 50.0, 50.0]])
  gt = np.full((1, 1, 1, 1, 3), 0.5)
  known = np.ones((1, 1, 1, 1), bool)
  across_dir = np.cross(ray_obj, [1.0, 0.0, 0.0])
  for error, want_along, want_across in ((0.1 * ray_obj, 0.1, 0.0),
                                         (0.2 * across_dir, 0.0, 0.2),
                                         (0.3 * ray_obj + 0.4 * across_dir, 0.3, 0.4)):
    along, across, l1 = nocs_ray_error.ray_error_components(
        gt + error, gt, known, boxes, k, rotation[None, None])
    np.testing.assert_allclose(along, [want_along], atol=1e-12)
    np.testing.assert_allclose(across, [want_across], atol=1e-12)
    np.testing.assert_allclose(l1, [np.abs(error).mean()], atol=1e-12)
  # Unknown cells are left out.
  along, _, _ = nocs_ray_error.ray_error_components(gt, gt, ~known, boxes, k, rotation[None, None])
  assert along.shape == (0,)


def test_a_missing_run_is_a_one_line_error(tmp_path, capsys):
  assert command_lines.run(nocs_ray_error, tmp_path) == 2
  assert capsys.readouterr().err.startswith("error: ")
