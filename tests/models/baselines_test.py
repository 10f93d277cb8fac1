"""The non-learned baselines' statistics and outputs (`models/baselines.py`)."""

import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.models import baselines

S = 2


def _batch():
  """Two frames, one instance each of category 1 (NOCS 0.2 and 0.4, sizes 1 and 3 m)."""
  nocs = np.stack([np.full((1, S, S, 3), 0.2), np.full((1, S, S, 3), 0.4)])
  rotation = geometry.axis_angle_to_matrix(np.asarray([0.0, 0.0, 1.0]), 0.3)
  return {"box_valid": np.ones((2, 1), bool), "image_valid": np.ones(2, bool),
          "category": np.asarray([[1], [1]]), "nocs": nocs,
          "nocs_valid": np.ones((2, 1, S, S), bool),
          "mask": np.stack([np.ones((1, S, S)), np.zeros((1, S, S))]),
          "mask_valid": np.ones((2, 1, S, S), bool),
          "size": np.asarray([[[1.0, 1.0, 1.0]], [[3.0, 3.0, 3.0]]]),
          "rotation_allo": np.broadcast_to(rotation, (2, 1, 3, 3)),
          "boxes": np.asarray([[[10.0, 10.0, 30.0, 30.0]], [[5.0, 5.0, 15.0, 25.0]]]),
          "intrinsics": np.asarray([[100.0, 100.0, 20.0, 20.0]] * 2)}, rotation


def test_fit_means_per_category_and_fallbacks_for_unseen_ones():
  batch, rotation = _batch()
  stats = baselines.BaselineStats.fit(iter([batch]), num_categories=3, grid=S)
  np.testing.assert_allclose(stats.nocs[1], 0.3)
  np.testing.assert_allclose(stats.mask[1], 0.5)
  np.testing.assert_allclose(stats.size[1], 2.0)
  np.testing.assert_allclose(stats.rotation_allo[1], rotation, atol=1e-12)
  # Unseen categories: NOCS / mask 0.5, the size of every instance, the identity.
  np.testing.assert_allclose(stats.nocs[0], 0.5)
  np.testing.assert_allclose(stats.size[2], 2.0)
  np.testing.assert_allclose(stats.rotation_allo[0], np.eye(3), atol=1e-12)


def test_sums_of_shards_add_up_to_the_sums_of_the_whole():
  batch, _ = _batch()
  halves = [{k: v[i:i + 1] for k, v in batch.items()} for i in range(2)]
  whole = baselines.BaselineStats.sums(iter([batch]), 3, S)
  parts = [baselines.BaselineStats.sums(iter([h]), 3, S) for h in halves]
  for key, value in whole.items():
    np.testing.assert_allclose(parts[0][key] + parts[1][key], value)


def test_outputs_of_both_gt_category_baselines():
  batch, _ = _batch()
  stats = baselines.BaselineStats.fit(iter([batch]), num_categories=3, grid=S)
  mean = baselines.baseline_outputs(stats, batch, "gt_category_mean", "diagonal", 0.4)
  filled = baselines.baseline_outputs(stats, batch, "gt_category_box_filling", "diagonal", 0.4)
  prob = lambda out: 1.0 / (1.0 + np.exp(-out["mask_logits"]))
  np.testing.assert_allclose(prob(mean), 0.5, atol=1e-6)
  np.testing.assert_allclose(prob(filled), 1.0, atol=1e-5)
  for out in (mean, filled):
    np.testing.assert_allclose(out["size"], 2.0)
    np.testing.assert_allclose(out["nocs"], 0.3)
    assert out["translation"].shape == (2, 1, 3) and np.all(out["translation"][..., 2] > 0)
    assert out["pose_valid"].all()
  # Above the threshold (0.5 > 0.4): the mean mask selects the cells, the same depth.
  np.testing.assert_allclose(mean["translation"], filled["translation"], rtol=1e-6)
  # The box centre is where the translation projects.
  t = mean["translation"][:, 0]
  u = 100.0 * t[:, 0] / t[:, 2] + 20.0
  np.testing.assert_allclose(u, [20.0, 10.0], atol=1e-6)


def _three_category_batch():
  """One frame, three objects of categories 0, 1, 2 with hand-picked statistics.

  NOCS 0.1 / 0.4 / 0.7 on every cell (all valid); masks: all 1, all 0, and 1 on the
  first row only; sizes 1, 2 and 6 m; rotations the identity, a quarter turn about Z
  and the identity.
  """
  nocs = np.stack([np.full((S, S, 3), v) for v in (0.1, 0.4, 0.7)])[None]
  mask = np.stack([np.ones((S, S)), np.zeros((S, S)), np.asarray([[1.0, 1.0], [0.0, 0.0]])])
  quarter = geometry.axis_angle_to_matrix(np.asarray([0.0, 0.0, 1.0]), np.pi / 2)
  return {"box_valid": np.ones((1, 3), bool), "image_valid": np.ones(1, bool),
          "category": np.asarray([[0, 1, 2]]), "nocs": nocs,
          "nocs_valid": np.ones((1, 3, S, S), bool), "mask": mask[None],
          "mask_valid": np.ones((1, 3, S, S), bool),
          "size": np.asarray([[[1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [6.0, 6.0, 6.0]]]),
          "rotation_allo": np.stack([np.eye(3), quarter, np.eye(3)])[None],
          "boxes": np.asarray([[[10.0, 10.0, 30.0, 30.0], [5.0, 5.0, 15.0, 25.0],
                                [20.0, 0.0, 40.0, 10.0]]]),
          "intrinsics": np.asarray([[100.0, 100.0, 20.0, 20.0]])}


def test_class_agnostic_statistics_pool_every_category():
  batch = _three_category_batch()
  pooled = baselines.BaselineStats.fit(iter([batch]), num_categories=4, grid=S,
                                       pool_categories=True)
  assert pooled.nocs.shape == (1, S, S, 3) and pooled.size.shape == (1, 3)
  np.testing.assert_allclose(pooled.nocs[0], (0.1 + 0.4 + 0.7) / 3)
  # Mask: row 0 is 1 in objects 0 and 2 (2/3), row 1 only in object 0 (1/3).
  np.testing.assert_allclose(pooled.mask[0], [[2 / 3, 2 / 3], [1 / 3, 1 / 3]])
  np.testing.assert_allclose(pooled.size[0], 3.0)  # (1 + 2 + 6) / 3.
  # Chordal mean of {I, Rz(90), I}: the rotation nearest their sum, Rz(atan2(1, 2)).
  want = geometry.axis_angle_to_matrix(np.asarray([0.0, 0.0, 1.0]), np.arctan2(1.0, 2.0))
  np.testing.assert_allclose(pooled.rotation_allo[0], want, atol=1e-12)


def test_the_class_agnostic_baseline_ignores_the_category():
  batch = _three_category_batch()
  pooled = baselines.BaselineStats.fit(iter([batch]), num_categories=4, grid=S,
                                       pool_categories=True)
  out = baselines.baseline_outputs(pooled, batch, "class_agnostic_mean", "diagonal", 0.4)
  relabelled = baselines.baseline_outputs(pooled, {**batch, "category": np.asarray([[3, 3, 0]])},
                                          "class_agnostic_mean", "diagonal", 0.4)
  for key, value in out.items():
    np.testing.assert_array_equal(value, relabelled[key], err_msg=key)
  np.testing.assert_allclose(out["nocs"], 0.4)  # Every object: the pooled mean.
  np.testing.assert_allclose(out["size"], 3.0)
  prob = 1.0 / (1.0 + np.exp(-out["mask_logits"]))
  np.testing.assert_allclose(prob[0, 1], [[2 / 3, 2 / 3], [1 / 3, 1 / 3]], atol=1e-6)
  # Per-category statistics are refused: the class-agnostic baseline reads one row.
  per_category = baselines.BaselineStats.fit(iter([batch]), num_categories=4, grid=S)
  with pytest.raises(ValueError, match="pooled over the categories"):
    baselines.baseline_outputs(per_category, batch, "class_agnostic_mean", "diagonal", 0.4)


def test_which_baselines_are_given_the_gt_category():
  given = {name: b.given_gt_category for name, b in baselines.BASELINES.items()}
  assert given == {"gt_category_mean": True, "gt_category_box_filling": True,
                   "class_agnostic_mean": False}
