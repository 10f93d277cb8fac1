"""NOCS mAE / PSNR / mask IoU: oracle, hand-derived values, exclusions, averaging."""

import numpy as np
import pytest

from nocsformer_jax.data.release import UNKNOWN_ID
from nocsformer_jax.evaluation import nocs_metrics


def _square(h=10, w=10, r=(2, 6), c=(2, 6)):
  m = np.zeros((h, w), bool)
  m[r[0]:r[1], c[0]:c[1]] = True
  return m


def test_oracle_is_perfect():
  rng = np.random.default_rng(0)
  g = rng.uniform(0, 1, (10, 10, 3))
  mask = _square()
  res = nocs_metrics.instance_nocs_metrics(g, np.ones((10, 10), bool), mask, g.copy(), mask)
  assert res.mae == 0.0
  assert res.psnr == pytest.approx(100.0)  # 10 log10(1 / 1e-10).
  assert res.mask_iou == 1.0
  assert res.num_pixels == 16


def test_constant_offset_gives_mae_and_psnr():
  rng = np.random.default_rng(1)
  g = rng.uniform(0, 0.9, (10, 10, 3))
  mask = _square()
  res = nocs_metrics.instance_nocs_metrics(g, np.ones((10, 10), bool), mask, g + 0.1, mask)
  assert res.mae == pytest.approx(0.1, abs=1e-12)
  # MSE = 0.01 -> 10 log10(100) = 20 dB.
  assert res.psnr == pytest.approx(20.0, abs=1e-9)


def test_region_is_gt_and_pred_mask_and_valid_minus_unknown():
  g = np.zeros((10, 10, 3))
  p = np.zeros((10, 10, 3))
  gt_mask = _square()  # rows/cols 2..5: 16 px.
  pred_mask = _square(r=(2, 6), c=(4, 8))  # cols 4..7: overlap 8 px (cols 4, 5).
  valid = np.ones((10, 10), bool)
  valid[2, 4] = False  # One overlap pixel without valid GT NOCS.
  known = np.ones((10, 10), bool)
  known[3, 4] = False  # One overlap pixel unknown.
  p[pred_mask & ~gt_mask] = 0.7  # Errors outside GT mask must not count.
  p[2, 4] = 0.9  # Invalid GT NOCS: must not count.
  p[3, 4] = 0.9  # Unknown: must not count.
  p[4, 4] = 0.3  # Counted: |0.3| on 3 channels.
  res = nocs_metrics.instance_nocs_metrics(g, valid, gt_mask, p, pred_mask, known)
  assert res.num_pixels == 6  # 8 overlap - invalid - unknown.
  assert res.mae == pytest.approx(0.3 / 6)
  # Mask IoU without the unknown pixel: GT 15, pred 15, intersection 7 -> 7 / 23.
  assert res.mask_iou == pytest.approx(7 / 23)


def test_mask_iou_hand_value_and_no_gt_mask():
  gt_mask = _square(r=(0, 2), c=(0, 2))  # 4 px
  pred_mask = np.zeros((10, 10), bool)
  pred_mask[0, 0:4] = True  # 2 overlapping + 2 extra.
  res = nocs_metrics.instance_nocs_metrics(np.zeros((10, 10, 3)), np.ones((10, 10), bool),
                                           gt_mask, np.zeros((10, 10, 3)), pred_mask)
  assert res.mask_iou == pytest.approx(2 / 6)
  res = nocs_metrics.instance_nocs_metrics(np.zeros((10, 10, 3)), np.ones((10, 10), bool),
                                           gt_mask, np.zeros((10, 10, 3)), pred_mask,
                                           has_gt_mask=False)
  assert res.mask_iou is None and res.mae == 0.0


def test_empty_intersection_is_skipped_but_mask_iou_counts():
  acc = nocs_metrics.NocsAccumulator()
  instances = np.zeros((10, 10), np.uint16)
  instances[0:3, 0:3] = 5
  pred_instances = np.zeros((10, 10), np.uint16)
  pred_instances[6:9, 6:9] = 5
  nocs = np.zeros((10, 10, 3))
  acc.add_frame(nocs, np.ones((10, 10), bool), instances, nocs, pred_instances, [(5, 5, "mug")])
  out = acc.finalize()
  assert out["skipped"] == 1
  assert out["nocs_mae"] is None and out["nocs_psnr"] is None
  assert out["mask_iou"] == 0.0


def test_mean_of_per_category_means_and_merge():
  def one(category, mae):
    acc = nocs_metrics.NocsAccumulator()
    acc.add(category, nocs_metrics.InstanceNocsResult(1, mae, mae ** 2,
                                                      nocs_metrics.psnr_from_mse(mae ** 2), 1.0))
    return acc
  parts = [one("car", 0.1), one("car", 0.3), one("mug", 0.5)]
  acc = parts[0].merge(parts[1]).merge(parts[2])
  out = acc.finalize()
  # Per category: car 0.2, mug 0.5 -> 0.35 (the instance mean would be 0.3).
  assert out["nocs_mae"] == pytest.approx(0.35)
  assert out["per_category"]["car"]["nocs_mae"] == pytest.approx(0.2)
  psnr_car = (20 * np.log10(1 / 0.1) + 20 * np.log10(1 / 0.3)) / 2
  assert out["per_category"]["car"]["nocs_psnr"] == pytest.approx(psnr_car)
  assert acc.finalize(categories=["mug"])["nocs_mae"] == pytest.approx(0.5)


def test_unknown_pixels_are_ignored_in_frame():
  instances = np.zeros((6, 6), np.uint16)
  instances[1:4, 1:4] = 2
  instances[1, 1] = UNKNOWN_ID
  pred = instances.copy()
  pred[instances == UNKNOWN_ID] = 0  # Prediction disagrees only on the unknown pixel.
  nocs = np.full((6, 6, 3), 0.5)
  acc = nocs_metrics.NocsAccumulator()
  acc.add_frame(nocs, np.ones((6, 6), bool), instances, nocs, pred, [(2, 2, "car")])
  assert acc.finalize()["mask_iou"] == 1.0


@pytest.mark.parametrize("category,turn,want_sym_zero", [
    ("bottle", 9, True),    # "z": a quarter turn (of 36 steps) is a symmetry.
    ("bottle", 4, True),    # 40 degrees.
    ("table", 18, True),    # "z180": the half turn.
    ("table", 9, False),    # ... but not a quarter turn.
    ("chair", 18, False),   # Asymmetric: no turn.
])
def test_symmetric_nocs_errors_take_the_closest_equivalent_label(category, turn, want_sym_zero):
  from nocsformer_jax import geometry  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(0)
  h = w = 8
  instances = np.zeros((h, w), np.uint16)
  instances[2:7, 1:7] = 3
  gt = rng.uniform(0.2, 0.8, size=(h, w, 3))
  pred = geometry.turn_nocs(gt, geometry.z_turns(36)[turn])
  acc = nocs_metrics.NocsAccumulator()
  acc.add_frame(gt, np.ones((h, w), bool), instances, pred, instances, [(3, 3, category)])
  row = acc.finalize()["per_category"][category]
  assert row["nocs_mae"] > 0.02  # The label itself is far from the prediction.
  if want_sym_zero:
    assert row["nocs_mae_sym"] < 1e-9
    assert row["nocs_psnr_sym"] > 90
  elif category == "chair":
    assert row["nocs_mae_sym"] == row["nocs_mae"]
    assert row["nocs_psnr_sym"] == row["nocs_psnr"]
  else:  # The half-turned label is as far off as the label.
    assert 0.02 < row["nocs_mae_sym"] <= row["nocs_mae"]


def test_symmetric_errors_never_exceed_the_plain_ones():
  rng = np.random.default_rng(1)
  gt, pred = rng.uniform(size=(2, 6, 6, 3))
  instances = np.ones((6, 6), np.uint16)
  for category in ("bottle", "table", "chair"):
    acc = nocs_metrics.NocsAccumulator()
    acc.add_frame(gt, np.ones((6, 6), bool), instances, pred, instances, [(1, 1, category)])
    row = acc.finalize()["per_category"][category]
    assert row["nocs_mae_sym"] <= row["nocs_mae"]
    assert row["nocs_psnr_sym"] >= row["nocs_psnr"]
