"""The combined accumulator: oracle, order/host invariance, validation errors."""

import dataclasses
import json

import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.data.release import ObjectAnnotation, ReleaseError
from nocsformer_jax.evaluation import evaluator

TOP_KEYS = ("nocs_mae", "nocs_psnr", "mask_iou", "skipped", "ap3d@25", "ap3d@50",
            "ap3d_legacy@25", "ap3d_legacy@50", "iou3d_mean", "mATE", "mATE_3d", "mASE", "mAOE",
            "mATE_all_pairs", "mASE_all_pairs", "mAOE_all_pairs", "gravity_acc@1",
            "gravity_acc@5", "gravity_acc@90", "heading_acc@5", "heading_acc@10",
            "heading_acc@90", "per_category")


def _frames(scenes, num_frames=6, seed=0):
  rng = np.random.default_rng(seed)
  out = []
  for f in range(num_frames):
    gt = scenes.make_objects(rng, 3 + f % 3, first_id=1 + 10 * f)
    out.append((f"frame_{f}", gt, scenes.make_maps(rng, gt)))
  return out


def _noisy(rng, gt_objects, gt_maps, scenes):
  """An imperfect prediction: jittered boxes, noisy NOCS, eroded masks, a FP."""
  pred = []
  for o in gt_objects:
    rot = o.rotation @ geometry.axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, 0.3))
    pred.append(dataclasses.replace(o, rotation=rot, translation=o.translation +
                                    rng.normal(scale=0.15, size=3),
                                    size=o.size * rng.uniform(0.8, 1.2, 3),
                                    score=float(rng.choice([0.3, 0.6, 0.9]))))
  fp = scenes.make_objects(rng, 1, first_id=999)[0]
  pred.append(dataclasses.replace(fp, category=gt_objects[0].category, score=0.5))
  inst = gt_maps.instances.copy()
  inst[rng.uniform(size=inst.shape) < 0.2] = 0
  nocs = np.clip(gt_maps.nocs + rng.normal(scale=0.05, size=gt_maps.nocs.shape), 0, 1)
  return pred, evaluator.FrameMaps(nocs, None, inst)


def test_oracle(scenes):
  acc = evaluator.MetricsAccumulator()
  for name, gt, maps in _frames(scenes):
    acc.add_frame(gt, scenes.as_prediction(gt), maps,
                  evaluator.FrameMaps(maps.nocs.copy(), None, maps.instances.copy()),
                  frame_name=name)
  out = acc.finalize()
  assert all(k in out for k in TOP_KEYS)
  assert out["nocs_mae"] == 0.0
  assert out["nocs_psnr"] == pytest.approx(100.0)
  assert out["mask_iou"] == 1.0
  assert out["skipped"] == 0
  for key in ("ap3d@25", "ap3d@50", "ap3d_legacy@25", "ap3d_legacy@50", "iou3d_mean"):
    assert out[key] == pytest.approx(1.0), key
  for key in ("mATE", "mASE", "mAOE", "mATE_all_pairs", "mASE_all_pairs", "mAOE_all_pairs"):
    assert out[key] == pytest.approx(0.0, abs=1e-7), key
  for key in ("gravity_acc@1", "gravity_acc@5", "gravity_acc@90", "heading_acc@5",
              "heading_acc@10", "heading_acc@90"):
    assert out[key] == 100.0, key
  assert set(out["per_category"]) == {"car", "chair", "bottle", "table", "mug"}
  assert "heading_acc@5" not in out["per_category"]["bottle"]  # Z-symmetric.
  json.dumps(out)  # Serialisable as is.


def test_shuffle_and_two_hosts_change_nothing(scenes):
  rng = np.random.default_rng(1)
  frames = [(name, gt, maps) + _noisy(rng, gt, maps, scenes) for name, gt, maps in
            _frames(scenes, 8, seed=2)]

  def run(subset):
    acc = evaluator.MetricsAccumulator()
    for name, gt, maps, pred, pmaps in subset:
      acc.add_frame(gt, pred, maps, pmaps, frame_name=name)
    return acc

  ref = run(frames).finalize()
  order = np.random.default_rng(3).permutation(len(frames))
  shuffled = run([frames[i] for i in order]).finalize()
  host_a, host_b = run(frames[::2]), run(frames[1::2])
  merged = evaluator.merge(host_b, host_a).finalize()
  gathered = evaluator.merge_all(
      [evaluator.MetricsAccumulator.from_state_dict(evaluator.EvalConfig(),
                                                    json.loads(json.dumps(h.state_dict())))
       for h in (host_a, host_b)]).finalize()
  assert 0 < ref["ap3d@25"] < 1 and ref["nocs_mae"] > 0 and ref["mATE"] > 0

  def flat(d, prefix=""):
    for k, v in d.items():
      if isinstance(v, dict):
        yield from flat(v, prefix + k + "/")
      else:
        yield prefix + k, v

  expected = dict(flat(ref))
  for other in (shuffled, merged, gathered):
    got = dict(flat(other))
    assert got.keys() == expected.keys()
    for k, v in expected.items():
      if v is None or isinstance(v, int):
        assert got[k] == v, k
      else:
        assert got[k] == pytest.approx(v, rel=1e-12, abs=1e-12), k


def test_category_restriction(scenes):
  (name, gt, maps), = _frames(scenes, 1)
  pred = scenes.as_prediction(gt)
  pred[0] = dataclasses.replace(pred[0], translation=pred[0].translation + [0, 0, 0.5])
  config = evaluator.EvalConfig(categories=("Chair",))  # Canonicalised.
  acc = evaluator.evaluate_frame(gt, pred, config=config, frame_name=name)
  out = acc.finalize()
  assert set(out["per_category"]) == {"chair"}
  assert out["mATE"] == 0.0  # The moved car is not averaged.


def test_validation_errors_name_the_frame(scenes):
  (name, gt, maps), = _frames(scenes, 1)
  pred = scenes.as_prediction(gt)
  bad = list(pred)
  bad[1] = dataclasses.replace(bad[1], rotation=bad[1].rotation * 2)
  with pytest.raises(ReleaseError, match=r"frame 'frame_0'.*object 2.*invalid rotation"):
    evaluator.evaluate_frame(gt, bad, frame_name=name)
  bad = list(pred)
  bad[0] = dataclasses.replace(bad[0], category=" _ ")
  with pytest.raises(ReleaseError, match=r"frame 'frame_0'.*empty category"):
    evaluator.evaluate_frame(gt, bad, frame_name=name)
  bad = list(pred)
  bad[0] = dataclasses.replace(bad[0], category="chair")  # GT 1 is a car.
  with pytest.raises(ReleaseError, match=r"frame 'frame_0'.*category 'chair'.*'car'"):
    evaluator.evaluate_frame(gt, bad, frame_name=name)
  with pytest.raises(ReleaseError, match=r"frame 'frame_0'.*lacks a score"):
    evaluator.evaluate_frame(gt, gt, frame_name=name, require_score=True)
  small = evaluator.FrameMaps(maps.nocs[:-1], None, maps.instances[:-1])
  with pytest.raises(ReleaseError, match=r"frame 'frame_0'.*prediction maps are \(23, 32\)"):
    evaluator.evaluate_frame(gt, pred, maps, small, frame_name=name)
  dup = pred + [pred[0]]
  with pytest.raises(ReleaseError, match="duplicate object_id"):
    evaluator.evaluate_frame(gt, dup, frame_name=name)
  bad = list(pred)
  bad[0] = dataclasses.replace(bad[0], size=np.array([1.0, -1.0, 1.0]))
  with pytest.raises(ReleaseError, match=r"object 1: size .* non-negative"):
    evaluator.evaluate_frame(gt, bad, frame_name=name)
  flat_gt = [dataclasses.replace(gt[0], size=np.array([1.0, 0.0, 1.0]))] + gt[1:]
  with pytest.raises(ReleaseError, match=r"ground truth object 1: size .* positive"):
    evaluator.evaluate_frame(flat_gt, pred, frame_name=name)


def test_zero_size_prediction_scores_as_an_empty_box(scenes):
  (name, gt, maps), = _frames(scenes, 1)
  pred = scenes.as_prediction(gt)
  pred[0] = dataclasses.replace(pred[0], size=pred[0].size * np.array([1.0, 0.0, 1.0]))
  out = evaluator.evaluate_frame(gt, pred, frame_name=name).finalize()
  first = out["per_category"][gt[0].category]
  assert first["iou3d_mean"] == 0.0 and first["mASE"] == 1.0
  assert first["mATE"] == pytest.approx(0.0, abs=1e-12)  # The centre is still right.
  assert first["ap3d@25"] == 0.0  # (The legacy IoU reproduces NOCS' bug and is not checked.)


def test_missing_query_prediction_counts_as_miss(scenes):
  (name, gt, maps), = _frames(scenes, 1)
  pred = scenes.as_prediction(gt)[1:]  # GT object 1 (a car) not predicted.
  pmaps = evaluator.FrameMaps(maps.nocs, None, np.where(maps.instances == 1, 0,
                                                        maps.instances).astype(np.uint16))
  out = evaluator.evaluate_frame(gt, pred, maps, pmaps, frame_name=name).finalize()
  car = out["per_category"]["car"]
  assert car["ap3d@25"] == pytest.approx(0.0)  # Its only GT car was missed.
  assert car["mask_iou"] == 0.0 and car["skipped"] == 1
  assert out["per_category"]["chair"]["ap3d@25"] == 1.0


def test_yaw_only_protocol_ignores_tilt(scenes):
  (name, gt, maps), = _frames(scenes, 1)
  pred = scenes.as_prediction(gt)
  tilt = geometry.axis_angle_to_matrix([1, 0, 0], 0.5)
  pred = [dataclasses.replace(p, rotation=p.rotation @ tilt) for p in pred]
  full = evaluator.evaluate_frame(gt, pred).finalize()
  yaw = evaluator.evaluate_frame(gt, pred, config=evaluator.EvalConfig(yaw_only=True)).finalize()
  assert full["iou3d_mean"] < 0.99
  assert yaw["iou3d_mean"] == pytest.approx(1.0)
  assert yaw["gravity_acc@1"] == 100.0 and full["gravity_acc@5"] == 0.0


def test_classes_without_gt_masks_get_no_mask_iou(scenes):
  """omninocs75: cyclist/tram have no GT masks in the test split, so no mask IoU for them,
  while their NOCS metrics are still computed (paper appendix: IoU '-' for those rows)."""
  (name, gt, maps), = _frames(scenes, 1)
  gt = [dataclasses.replace(gt[0], category="cyclist")] + gt[1:]
  pred, pred_maps = _noisy(np.random.default_rng(3), gt, maps, scenes)
  plain = evaluator.evaluate_frame(gt, pred, maps, pred_maps, frame_name=name).finalize()
  config = evaluator.EvalConfig(mask_iou_excluded=("Cyclist",))  # Canonicalised.
  excluded = evaluator.evaluate_frame(gt, pred, maps, pred_maps, config=config,
                                      frame_name=name).finalize()
  assert plain["per_category"]["cyclist"]["mask_iou"] is not None
  assert excluded["per_category"]["cyclist"]["mask_iou"] is None  # As for any class without.
  assert excluded["per_category"]["cyclist"]["nocs_mae"] == plain["per_category"]["cyclist"][
      "nocs_mae"]
  others = [c for c in plain["per_category"] if c != "cyclist"]
  assert excluded["mask_iou"] == pytest.approx(
      np.mean([plain["per_category"][c]["mask_iou"] for c in others]))


def test_detection_mode_nocs_uses_the_matched_prediction_ids(scenes):
  # Oracle boxes and maps, but every predicted id is GT id + 100 (detection
  # mode: paired by category and IoU). The NOCS / mask of a GT object must be
  # read from the predicted map under its matched prediction's id: mask IoU 1,
  # NOCS error 0, as for the query-mode oracle (SPEC §5).
  (name, gt, maps), = _frames(scenes, 1)
  pred = [dataclasses.replace(o, object_id=o.object_id + 100) for o in
          scenes.as_prediction(gt)]
  inst = maps.instances.copy()
  for o in gt:
    inst[maps.instances == o.object_id] = o.object_id + 100
  pmaps = evaluator.FrameMaps(maps.nocs.copy(), None, inst)
  acc = evaluator.MetricsAccumulator()
  matches = acc.add_frame(gt, pred, maps, pmaps, frame_name=name)
  assert sorted(matches.pairs) == [(i, i) for i in range(len(gt))]
  out = acc.finalize()
  assert out["mask_iou"] == 1.0
  assert out["nocs_mae"] == 0.0
  assert out["skipped"] == 0
  assert out["ap3d@50"] == pytest.approx(1.0)


def test_yaw_only_protocol_scores_the_predicted_yaw():
  # Prediction = GT turned 30 deg about its +Z, then tilted 0.3 rad about X.
  # The tilt does not move +X (first column of Rz(30) Rx(.3) = (cos 30, sin 30, 0)),
  # so the predicted yaw is exactly 30 deg; yaw_only keeps it and drops the tilt:
  # mAOE 30 deg, heading error 30 deg, gravity error 0.
  r = geometry.random_rotations(np.random.default_rng(7), 1)[0]
  gt = [ObjectAnnotation(1, "car", r, np.array([0.0, 0.0, 8.0]), np.array([2.0, 1.0, 1.0]))]
  rot = (r @ geometry.axis_angle_to_matrix([0, 0, 1], np.radians(30)) @
         geometry.axis_angle_to_matrix([1, 0, 0], 0.3))
  pred = [dataclasses.replace(gt[0], rotation=rot, score=1.0)]
  out = evaluator.evaluate_frame(gt, pred,
                                 config=evaluator.EvalConfig(yaw_only=True)).finalize()
  assert out["mAOE"] == pytest.approx(np.radians(30), abs=1e-9)
  assert out["gravity_acc@1"] == 100.0
  assert out["heading_acc@10"] == 0.0 and out["heading_acc@90"] == 100.0
  assert out["iou3d_mean"] < 0.99  # The 30 deg yaw error still costs IoU.


def test_objects_without_a_gt_mask_get_no_mask_iou_the_others_are_scored(scenes):
  # Per object (`FrameMaps.no_mask_ids`, the examples' has_mask false): the object with
  # point-like GT pixels is left out of the mask IoU, its NOCS still scored; the frame's
  # other objects keep their mask IoU.
  (name, gt, maps), = _frames(scenes, 1)
  gt = [dataclasses.replace(o, category="chair") for o in gt]  # One category: one mean.
  points = gt[0].object_id
  pred_inst = maps.instances.copy()
  pred_inst[maps.instances == points] = 0
  rows, cols = np.nonzero(maps.instances == points)
  pred_inst[rows[::2], cols[::2]] = points  # Its prediction covers half of its GT pixels.
  pmaps = evaluator.FrameMaps(maps.nocs.copy(), None, pred_inst)
  pred = scenes.as_prediction(gt)
  plain = evaluator.evaluate_frame(gt, pred, maps, pmaps, frame_name=name).finalize()
  assert plain["mask_iou"] < 1.0
  masked = dataclasses.replace(maps, no_mask_ids=frozenset({points}))
  out = evaluator.evaluate_frame(gt, pred, masked, pmaps, frame_name=name).finalize()
  row = out["per_category"]["chair"]
  assert out["mask_iou"] == 1.0 and row["num_mask_instances"] == len(gt) - 1
  assert row["num_nocs_instances"] == len(gt) and out["nocs_mae"] == 0.0
