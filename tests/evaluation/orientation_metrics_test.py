"""Gravity / heading accuracies for axes rotated by known angles."""

import math

import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.evaluation import orientation_metrics
from nocsformer_jax.evaluation.symmetry import SymmetryTable

SYM = SymmetryTable.from_vocabulary()


def _about(axis, deg):
  return geometry.axis_angle_to_matrix(axis, math.radians(deg))


def _accuracies(category, delta, base=None):
  base = np.eye(3) if base is None else base
  acc = orientation_metrics.OrientationAccumulator()
  acc.add(category, base @ delta, base, SYM)
  return acc.finalize()


def test_errors_in_degrees():
  r = geometry.random_rotations(np.random.default_rng(0), 1)[0]
  assert orientation_metrics.gravity_error_deg(r @ _about([1, 0, 0], 3), r) == pytest.approx(3)
  assert orientation_metrics.heading_error_deg(r @ _about([0, 0, 1], 7), r) == pytest.approx(7)
  assert orientation_metrics.heading_error_deg(r @ _about([0, 0, 1], 170), r,
                                               z180=True) == pytest.approx(10)


def test_tilt_of_three_degrees():
  # Rotation about X by 3 deg: Z moves by 3 deg, X does not move.
  out = _accuracies("car", _about([1, 0, 0], 3))
  assert (out["gravity_acc@1"], out["gravity_acc@5"], out["gravity_acc@90"]) == (0, 100, 100)
  assert (out["heading_acc@5"], out["heading_acc@10"], out["heading_acc@90"]) == (100, 100, 100)


def test_yaw_of_seven_and_hundred_degrees():
  out = _accuracies("car", _about([0, 0, 1], 7))
  assert (out["gravity_acc@1"], out["gravity_acc@5"], out["gravity_acc@90"]) == (100, 100, 100)
  assert (out["heading_acc@5"], out["heading_acc@10"], out["heading_acc@90"]) == (0, 100, 100)
  out = _accuracies("car", _about([0, 1, 0], 100))  # Both Z and X move by 100 deg.
  assert out["gravity_acc@90"] == 0 and out["heading_acc@90"] == 0
  # A 180-degree-symmetric class folds the heading: 100 -> 80 deg.
  out = _accuracies("table", _about([0, 0, 1], 100))
  assert out["heading_acc@90"] == 100 and out["heading_acc@10"] == 0


def test_z_symmetric_has_no_heading_and_categories_are_averaged():
  acc = orientation_metrics.OrientationAccumulator()
  acc.add("bottle", _about([0, 0, 1], 120), np.eye(3), SYM)
  assert acc.finalize()["heading_acc@90"] is None
  assert acc.finalize()["gravity_acc@1"] == 100
  # car: 1 hit of 2 at 5 deg (50 %); chair: 1 of 1 (100 %) -> 75, not 66.7.
  acc = orientation_metrics.OrientationAccumulator()
  acc.add("car", _about([1, 0, 0], 2), np.eye(3), SYM)
  acc.add("car", _about([1, 0, 0], 6), np.eye(3), SYM)
  acc.add("chair", np.eye(3), np.eye(3), SYM)
  assert acc.finalize()["gravity_acc@5"] == pytest.approx(75.0)
  # A symmetry override removes the heading of chairs.
  sym = SYM.with_overrides(z_symmetric=["chair"])
  acc = orientation_metrics.OrientationAccumulator()
  acc.add("chair", np.eye(3), np.eye(3), sym)
  assert acc.finalize()["heading_acc@5"] is None


def test_accuracy_threshold_is_inclusive():
  # "at most T degrees" (module docstring; SPEC "within"): an error of exactly
  # T counts. Exact quarter turns give errors of exactly 90.0 degrees
  # (arccos(0) = pi / 2).
  rx90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # Z -> -Y.
  rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # X -> Y.
  assert orientation_metrics.gravity_error_deg(rx90, np.eye(3)) == 90.0
  assert orientation_metrics.heading_error_deg(rz90, np.eye(3)) == 90.0
  out = _accuracies("car", rx90)
  assert (out["gravity_acc@5"], out["gravity_acc@90"]) == (0, 100)
  out = _accuracies("car", rz90)
  assert (out["heading_acc@10"], out["heading_acc@90"]) == (0, 100)
