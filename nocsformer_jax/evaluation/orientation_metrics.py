"""Orientation accuracies on the gravity (Z) and heading (X) axes (paper §5.3).

For each matched instance (the pairs of `box_metrics.match_frame`):

  * gravity error = angle between the predicted and GT object +Z axes;
  * heading error = angle between the predicted and GT object +X axes, folded
    to `min(theta, 180 - theta)` for categories marked 180-degree symmetric
    (their +X is only defined up to sign); categories rotationally symmetric
    about Z have no heading and are left out.

`gravity_acc@T` / `heading_acc@T` = percentage of instances whose error is
at most T degrees, per category, then averaged over categories.
"""

import dataclasses
import math
from typing import Iterable, Sequence

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.evaluation.sums import CategorySums
from nocsformer_jax.evaluation.symmetry import SymmetryTable

GRAVITY_THRESHOLDS = (1, 5, 90)  # degrees
HEADING_THRESHOLDS = (5, 10, 90)


def metric_keys(gravity: Sequence[float] = GRAVITY_THRESHOLDS,
                heading: Sequence[float] = HEADING_THRESHOLDS) -> tuple[str, ...]:
  return (tuple(f"gravity_acc@{_fmt(t)}" for t in gravity) +
          tuple(f"heading_acc@{_fmt(t)}" for t in heading))


def _fmt(t: float) -> str:
  return str(int(t)) if float(t).is_integer() else str(t)


def gravity_error_deg(rot_pred, rot_gt) -> float:
  """Angle (degrees) between the object +Z axes."""
  return math.degrees(float(geometry.angle_between_axes(rot_pred, rot_gt, 2)))


def heading_error_deg(rot_pred, rot_gt, z180: bool = False) -> float:
  """Angle (degrees) between the object +X axes (folded if 180-symmetric)."""
  theta = math.degrees(float(geometry.angle_between_axes(rot_pred, rot_gt, 0)))
  return min(theta, 180.0 - theta) if z180 else theta


@dataclasses.dataclass
class OrientationAccumulator:
  """Per-category hit counts (`sums`) of every accuracy key."""
  sums: CategorySums = dataclasses.field(default_factory=CategorySums)
  gravity_thresholds: tuple[float, ...] = GRAVITY_THRESHOLDS
  heading_thresholds: tuple[float, ...] = HEADING_THRESHOLDS

  def add(self, category: str, rot_pred: np.ndarray, rot_gt: np.ndarray,
          symmetry: SymmetryTable) -> None:
    g = gravity_error_deg(rot_pred, rot_gt)
    for t in self.gravity_thresholds:
      self.sums.add(f"gravity_acc@{_fmt(t)}", category, 100.0 * (g <= t))
    if symmetry.is_z_symmetric(category):
      return
    h = heading_error_deg(rot_pred, rot_gt, symmetry.is_z180_symmetric(category))
    for t in self.heading_thresholds:
      self.sums.add(f"heading_acc@{_fmt(t)}", category, 100.0 * (h <= t))

  def add_frame(self, gt_objects: Sequence, pred_objects: Sequence,
                pairs: Iterable[tuple[int, int]], symmetry: SymmetryTable) -> None:
    for gi, pi in pairs:
      g = gt_objects[gi]
      self.add(g.category, pred_objects[pi].rotation, g.rotation, symmetry)

  def _check(self, other: "OrientationAccumulator") -> None:
    if (tuple(self.gravity_thresholds), tuple(self.heading_thresholds)) != (
        tuple(other.gravity_thresholds), tuple(other.heading_thresholds)):
      raise ValueError("cannot merge orientation accumulators with different thresholds")

  def merge(self, other: "OrientationAccumulator") -> "OrientationAccumulator":
    self._check(other)
    return OrientationAccumulator(self.sums.merge(other.sums), self.gravity_thresholds,
                                  self.heading_thresholds)

  def update(self, other: "OrientationAccumulator") -> None:
    self._check(other)
    self.sums.update(other.sums)

  def finalize(self, categories: Iterable[str] | None = None) -> dict:
    cats = None if categories is None else set(categories)
    keys = metric_keys(self.gravity_thresholds, self.heading_thresholds)
    out = {k: self.sums.mean_of_means(k, cats) for k in keys}
    per = {}
    for k in keys:
      for c, v in self.sums.category_means(k).items():
        if cats is None or c in cats:
          per.setdefault(c, {})[k] = v
    out["per_category"] = per
    return out
