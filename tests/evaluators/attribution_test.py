"""Oracle attribution: each oracle replaces only its quantity; all of them give the GT box."""

import json

import numpy as np
import pytest

from nocsformer_jax import eval_loop
from nocsformer_jax import geometry
from nocsformer_jax import input_pipeline
from nocsformer_jax import train
from nocsformer_jax.data import categories
from nocsformer_jax.evaluators import attribution


@pytest.fixture
def gt_batch(tiny_config):
  batch = next(input_pipeline.create_eval_iterator(tiny_config, split="val"))
  return {k: np.asarray(v) for k, v in batch.items()}


def _predicted(batch):
  """Model-shaped outputs that differ from the GT in every quantity."""
  rng = np.random.default_rng(0)
  turn = geometry.axis_angle_to_matrix([0.0, 0.0, 1.0], 0.3)
  return {
      "nocs": np.clip(batch["nocs"] + rng.normal(0, 0.1, batch["nocs"].shape), 0, 1),
      "mask_logits": rng.normal(0, 2, batch["mask"].shape),
      "size": batch["size"] * 1.3,
      "rotation_allo": batch["rotation_allo"] @ turn,
      "centroid_2d": batch["centroid_2d"] + 3.0,
  }


def _recomposed(batch, oracle):
  return attribution.oracle_outputs(_predicted(batch), batch, oracle, normalization="diagonal",
                                    mask_threshold=0.5, min_points=1)


def _turned_gt(batch, pred):
  """The GT rotation and NOCS in the symmetry frame nearest `pred`'s rotation."""
  turns = attribution.symmetry_turns(pred["rotation_allo"], batch["rotation_allo"],
                                     batch["category"])
  return {"rotation_allo": batch["rotation_allo"] @ np.swapaxes(turns, -1, -2),
          "nocs": geometry.turn_nocs(batch["nocs"], turns[:, :, None, None])}


def test_every_oracle_replaces_only_its_quantity(gt_batch):
  valid = gt_batch["box_valid"] & gt_batch["image_valid"][:, None]
  pred = _predicted(gt_batch)
  turned = _turned_gt(gt_batch, pred)
  none_like = {}
  for oracle in attribution.QUANTITIES:
    out = _recomposed(gt_batch, oracle)
    for key, gt_key in (("size", "size"), ("rotation_allo", "rotation_allo"),
                        ("centroid_2d", "centroid_2d")):
      quantity = {"size": "size", "rotation_allo": "rotation", "centroid_2d": "centroid"}[key]
      want = {**gt_batch, **turned}[gt_key] if quantity == oracle else pred[key]
      np.testing.assert_allclose(out[key], want, err_msg=f"{oracle}: {key}")
    known = gt_batch["nocs_valid"]
    if oracle == "nocs":
      np.testing.assert_allclose(out["nocs"][known], turned["nocs"][known], atol=1e-6)
    np.testing.assert_allclose(out["nocs"][~known], pred["nocs"][~known])
    seen = gt_batch["mask_valid"]
    if oracle == "mask":
      assert np.all((out["mask_logits"][seen] > 0) == (gt_batch["mask"][seen] > 0.5))
      assert known.any() and seen.any()
    else:
      np.testing.assert_allclose(out["mask_logits"][seen], pred["mask_logits"][seen])
    np.testing.assert_allclose(out["mask_logits"][~seen], pred["mask_logits"][~seen])
    none_like[oracle] = out
  # The depth oracle keeps the predicted ray and takes the GT camera Z.
  depth = none_like["depth"]
  np.testing.assert_allclose(depth["translation"][..., 2][valid],
                             gt_batch["translation"][..., 2][valid], rtol=1e-6)
  # The rotation oracle's egocentric rotation is the GT allocentric one on the predicted ray.
  ray = np.concatenate([(pred["centroid_2d"] - gt_batch["intrinsics"][:, None, 2:])
                        / gt_batch["intrinsics"][:, None, :2],
                        np.ones(pred["centroid_2d"].shape[:-1] + (1,))], -1)
  want = geometry.allocentric_to_egocentric(gt_batch["rotation_allo"], ray)
  np.testing.assert_allclose(none_like["rotation"]["rotation"][valid], want[valid], atol=1e-6)
  with pytest.raises(ValueError, match="unknown oracle"):
    attribution.replaced("nocs_map")


def _rz(angle):
  return geometry.axis_angle_to_matrix([0.0, 0.0, 1.0], angle)


def test_symmetry_turns_hand_made():
  rng = np.random.default_rng(1)
  gt = geometry.axis_angle_to_matrix(rng.normal(size=3), 1.1)
  z, z180, none = (categories.category_index(n) for n in ("bottle", "tray", "chair"))
  assert [categories.CATEGORY_TABLE[i].symmetry
          for i in (z, z180, none)] == ["z", "z180", "none"]
  # The prediction is the GT label turned by 40 / 170 degrees about +Z.
  pred = np.stack([gt @ _rz(np.deg2rad(40)).T, gt @ _rz(np.deg2rad(170)).T,
                   gt @ _rz(np.deg2rad(40)).T])
  turns = attribution.symmetry_turns(pred, np.stack([gt] * 3), np.asarray([z, z180, none]))
  np.testing.assert_allclose(turns[0], _rz(np.deg2rad(40)), atol=1e-12)
  np.testing.assert_array_equal(turns[1], np.diag([-1.0, -1.0, 1.0]))  # The half turn.
  np.testing.assert_array_equal(turns[2], np.eye(3))  # No symmetry: the label, exactly.
  # A tilted prediction: no angle about +Z brings the GT closer than the chosen one.
  tilted = pred[0] @ geometry.axis_angle_to_matrix([1.0, 0.3, 0.0], 0.4)
  turn = attribution.symmetry_turns(tilted, gt, np.asarray(z))
  best = np.linalg.norm(gt @ turn.T - tilted)
  grid = [np.linalg.norm(gt @ _rz(a).T - tilted) for a in np.linspace(-np.pi, np.pi, 3601)]
  assert best <= min(grid) + 1e-9


def test_an_equivalent_frame_is_not_a_rotation_or_nocs_error(gt_batch):
  # Every object a bottle (any heading is the same shape), predicted exactly but in the
  # label frame turned by 50 degrees: the NOCS and rotation oracles change nothing.
  batch = dict(gt_batch, category=np.full_like(gt_batch["category"],
                                               categories.category_index("bottle")))
  turn = _rz(np.deg2rad(50))
  pred = {"nocs": geometry.turn_nocs(batch["nocs"], turn),
          "mask_logits": np.where(batch["nocs_valid"], 20.0, -20.0),
          "size": batch["size"], "rotation_allo": batch["rotation_allo"] @ turn.T,
          "centroid_2d": batch["centroid_2d"]}
  known = batch["nocs_valid"]
  for oracle in ("nocs", "rotation"):
    out = attribution.oracle_outputs(pred, batch, oracle, normalization="diagonal",
                                     mask_threshold=0.5, min_points=1)
    np.testing.assert_allclose(out["rotation_allo"], pred["rotation_allo"], atol=1e-9)
    np.testing.assert_allclose(out["nocs"][known], pred["nocs"][known], atol=1e-6)  # float32 NOCS.
  # `all` takes the annotated labels: the check that the composition is exact.
  out = attribution.oracle_outputs(pred, batch, "all", normalization="diagonal",
                                   mask_threshold=0.5, min_points=1)
  np.testing.assert_allclose(out["rotation_allo"], batch["rotation_allo"])


def test_all_ground_truth_gives_the_ground_truth_box(gt_batch):
  valid = gt_batch["box_valid"] & gt_batch["image_valid"][:, None]
  out = _recomposed(gt_batch, "all")
  np.testing.assert_allclose(out["rotation"][valid], gt_batch["rotation"][valid], atol=1e-5)
  np.testing.assert_allclose(out["translation"][valid], gt_batch["translation"][valid],
                             rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(out["size"][valid], gt_batch["size"][valid])
  assert out["pose_valid"][valid].all() and not out["pose_valid"][~valid].any()


def test_table_and_largest_gain_hand_made():
  rows = attribution.table(
      {"iou3d_mean": 0.1, "mATE": 1.0, "ap3d@25": 0.05},
      {"size": {"iou3d_mean": 0.3, "mATE": 0.9}, "depth": {"iou3d_mean": 0.2, "mATE": 0.2},
       "all": {"iou3d_mean": 1.0, "mATE": 0.0}})
  assert list(rows) == ["none", "size", "depth", "all"]
  assert rows["none"]["mATE"] == 1.0 and rows["size"]["mask_iou"] is None
  name, gain = attribution.largest_gain(rows)  # "all" is not a single quantity.
  assert name == "size" and gain == pytest.approx(0.2)
  name, gain = attribution.largest_gain(rows, "mATE")  # Lower is better.
  assert name == "depth" and gain == pytest.approx(0.8)
  text = attribution.format_table(rows)
  assert "largest gain in iou3d_mean: the size oracle (+0.2000" in text
  # Every column name stands apart, the long ones too, and the cells line up under them.
  head, first = text.splitlines()[:2]
  assert head.split() == ["oracle", *attribution.COLUMNS]
  assert len(head) == len(first)


def test_depth_errors_hand_made():
  ones = np.ones((2, 3), bool)
  outputs = {"translation": np.zeros((2, 3, 3)), "pose_valid": ones.copy()}
  batch = {"translation": np.zeros((2, 3, 3)), "box_valid": ones.copy(),
           "image_valid": np.asarray([True, False])}
  outputs["translation"][0, :, 2] = [2.0, 4.0, 8.0]  # Half, equal and twice the GT depth.
  batch["translation"][..., 2] = 4.0
  errors = attribution.DepthErrors()
  errors.add(outputs, batch)  # Image 1 is padding.
  got = errors.finalize()
  assert got["depth_log_bias"] == pytest.approx(0.0)
  assert got["depth_log_mae"] == pytest.approx(2 * np.log(2.0) / 3)
  # Unsolved poses, padded boxes and non-positive depths are not scored.
  outputs["pose_valid"][0, 0] = False
  batch["box_valid"][0, 2] = False
  outputs["translation"][0, 1, 2] = -1.0
  assert attribution.DepthErrors().finalize() == {"depth_log_bias": None,
                                                  "depth_log_mae": None}
  empty = attribution.DepthErrors()
  empty.add(outputs, batch)
  assert empty.log_ratios == []
  # Accumulators of several processes merge into the one of all their instances.
  merged = attribution.DepthErrors.merged([errors.state_dict(), {"log_ratios": [np.log(0.5)]}])
  assert merged.finalize()["depth_log_bias"] == pytest.approx(np.log(0.5) / 2)


def test_a_too_large_size_puts_the_box_as_much_too_far(gt_batch):
  # Every quantity from the GT but the size, 1.3x too large: the same projection from an
  # object 1.3x the size is the box moved 1.3x as far along its ray (the solve is linear
  # in the object points).
  valid = gt_batch["box_valid"] & gt_batch["image_valid"][:, None]
  # The solve reads the cells with known NOCS only (a cell of unknown NOCS would bend it).
  known_nocs = np.where(gt_batch["nocs_valid"], 20.0, -20.0)
  only_size_wrong = {"nocs": gt_batch["nocs"], "mask_logits": known_nocs,
                     "size": gt_batch["size"] * 1.3, "rotation_allo": gt_batch["rotation_allo"],
                     "centroid_2d": gt_batch["centroid_2d"]}
  errors = {}
  for oracle in ("nocs", "size"):
    out = attribution.oracle_outputs(only_size_wrong, gt_batch, oracle, normalization="diagonal",
                                     mask_threshold=0.5, min_points=1)
    assert out["pose_valid"][valid].all()
    errors[oracle] = attribution.DepthErrors()
    errors[oracle].add(out, gt_batch)
    assert len(errors[oracle].log_ratios) == valid.sum()
  # Against the same solve with the GT size (whose own error is the RoI grid's sampling of
  # the GT NOCS, a few % at the tiny data's boxes): log(1.3) further, per instance.
  np.testing.assert_allclose(
      np.subtract(errors["nocs"].log_ratios, errors["size"].log_ratios), np.log(1.3), atol=1e-5)
  assert errors["nocs"].finalize()["depth_log_bias"] > errors["size"].finalize()["depth_log_bias"]


@pytest.mark.slow
def test_the_eval_loop_reports_attribution(tiny_config, tmp_path):
  tiny_config.total_steps = 1
  tiny_config.eval.baselines = False
  tiny_config.eval.attribution = True
  tiny_config.model.localization.min_points = 1
  workdir = tmp_path / "run"
  train.train(tiny_config, str(workdir))
  metrics = eval_loop.evaluate_checkpoint(tiny_config, str(workdir), step=1)
  rows = json.loads((workdir / "eval_1.json").read_text())["attribution"]
  assert list(rows) == ["none", *attribution.ORACLES]
  for key in attribution.COLUMNS:
    if key not in attribution.DEPTH_COLUMNS:
      assert rows["none"][key] == metrics[key]
  for oracle in ("depth", "all"):  # The GT depth, exactly (all: to the solve's precision).
    assert rows[oracle]["depth_log_bias"] == pytest.approx(0.0, abs=1e-4)
    assert rows[oracle]["depth_log_mae"] == pytest.approx(0.0, abs=1e-4)
  assert rows["none"]["depth_log_mae"] > 0
  # Every quantity from the ground truth: the ground-truth boxes, exactly.
  assert rows["all"]["iou3d_mean"] == pytest.approx(1.0, abs=1e-4)
  assert rows["all"]["mATE"] == pytest.approx(0.0, abs=1e-4)
  assert rows["all"]["ap3d@50"] == pytest.approx(1.0)
  assert rows["all"]["mASE"] == pytest.approx(0.0, abs=1e-5)
