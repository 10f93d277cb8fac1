"""nuScenes' true-positive errors (mATE / mASE / mAOE) against nuscenes-devkit's own code.

nuscenes-devkit cannot be installed beside this library (it pins numpy < 2), so the parts
of it that compute the TP errors are transcribed below, from nutonomy/nuscenes-devkit at
commit d9de17a73bdc06ce97a02f77ae7edb9b0406e851 (the same files as its 1.2.0 wheel),
Copyright Motional, Apache License 2.0:
  python-sdk/nuscenes/eval/common/utils.py        center_distance, scale_iou, yaw_diff,
                                                  angle_diff, quaternion_yaw, cummean
  python-sdk/nuscenes/eval/detection/algo.py      accumulate (the velocity and attribute
                                                  errors left out), calc_tp
  python-sdk/nuscenes/eval/detection/data_classes.py  DetectionMetricData (nelem,
                                                  max_recall_ind, no_predictions)
  python-sdk/nuscenes/eval/detection/evaluate.py  the traffic-cone rule, the class mean
  python-sdk/nuscenes/eval/detection/configs/detection_cvpr_2019.json  dist_th_tp 2 m,
                                                  min_recall 0.1
Boxes are plain dicts (`translation`, `size`, `yaw` in a z-up world frame, `name`,
`score`) instead of DetectionBox / EvalBoxes, and `quaternion_yaw` takes the yaw's
rotation matrix instead of a pyquaternion Quaternion. Where the devkit itself is
importable, `test_the_transcription_is_the_devkit` checks it against the real code.
"""

import math

import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.data import categories
from nocsformer_jax.data.release import ObjectAnnotation
from nocsformer_jax.evaluation import box_metrics
from nocsformer_jax.evaluation import evaluator
from nocsformer_jax.evaluation import protocols
from nocsformer_jax.evaluation.symmetry import SymmetryTable

# -- The devkit, transcribed ------------------------------------------------------------

NELEM = 101  # DetectionMetricData.nelem
DIST_TH_TP = 2.0  # detection_cvpr_2019.json
MIN_RECALL = 0.1
TP_NAMES = ("trans_err", "scale_err", "orient_err")


def center_distance(gt_box, pred_box):
  return np.linalg.norm(np.array(pred_box["translation"][:2]) -
                        np.array(gt_box["translation"][:2]))


def scale_iou(sample_annotation, sample_result):
  sa_size = np.array(sample_annotation["size"])
  sr_size = np.array(sample_result["size"])
  assert all(sa_size > 0) and all(sr_size > 0)
  min_wlh = np.minimum(sa_size, sr_size)
  volume_annotation = np.prod(sa_size)
  volume_result = np.prod(sr_size)
  intersection = np.prod(min_wlh)
  union = volume_annotation + volume_result - intersection
  return intersection / union


def quaternion_yaw(rotation_matrix):
  v = np.dot(rotation_matrix, np.array([1, 0, 0]))
  return np.arctan2(v[1], v[0])


def angle_diff(x, y, period):
  diff = (x - y + period / 2) % period - period / 2
  if diff > np.pi:
    diff = diff - (2 * np.pi)
  return diff


def yaw_diff(gt_box, eval_box, period=2 * np.pi):
  yaw_gt = quaternion_yaw(_rz(gt_box["yaw"]))
  yaw_est = quaternion_yaw(_rz(eval_box["yaw"]))
  return abs(angle_diff(yaw_gt, yaw_est, period))


def cummean(x):
  if sum(np.isnan(x)) == len(x):
    return np.ones(len(x))
  sum_vals = np.nancumsum(x.astype(float))
  count_vals = np.cumsum(~np.isnan(x))
  return np.divide(sum_vals, count_vals, out=np.zeros_like(sum_vals), where=count_vals != 0)


def no_predictions():
  return {"confidence": np.zeros(NELEM), **{k: np.ones(NELEM) for k in TP_NAMES}}


def max_recall_ind(md):
  non_zero = np.nonzero(md["confidence"])[0]
  return 0 if len(non_zero) == 0 else non_zero[-1]


def accumulate(gt_boxes, pred_boxes, class_name, dist_fcn, dist_th):
  """`gt_boxes`, `pred_boxes`: sample token -> list of boxes (insertion-ordered)."""
  npos = len([1 for boxes in gt_boxes.values() for b in boxes if b["name"] == class_name])
  if npos == 0:
    return no_predictions()
  pred_boxes_list = [(token, b) for token, boxes in pred_boxes.items() for b in boxes
                     if b["name"] == class_name]
  pred_confs = [b["score"] for _, b in pred_boxes_list]
  sortind = [i for (v, i) in sorted((v, i) for (i, v) in enumerate(pred_confs))][::-1]
  tp, fp, conf = [], [], []
  match_data = {"trans_err": [], "scale_err": [], "orient_err": [], "conf": []}
  taken = set()
  for ind in sortind:
    token, pred_box = pred_boxes_list[ind]
    min_dist = np.inf
    match_gt_idx = None
    for gt_idx, gt_box in enumerate(gt_boxes.get(token, [])):
      if gt_box["name"] == class_name and not (token, gt_idx) in taken:
        this_distance = dist_fcn(gt_box, pred_box)
        if this_distance < min_dist:
          min_dist = this_distance
          match_gt_idx = gt_idx
    is_match = min_dist < dist_th
    if is_match:
      taken.add((token, match_gt_idx))
      tp.append(1)
      fp.append(0)
      conf.append(pred_box["score"])
      gt_box_match = gt_boxes[token][match_gt_idx]
      match_data["trans_err"].append(center_distance(gt_box_match, pred_box))
      match_data["scale_err"].append(1 - scale_iou(gt_box_match, pred_box))
      period = np.pi if class_name == "barrier" else 2 * np.pi
      match_data["orient_err"].append(yaw_diff(gt_box_match, pred_box, period=period))
      match_data["conf"].append(pred_box["score"])
    else:
      tp.append(0)
      fp.append(1)
      conf.append(pred_box["score"])
  if len(match_data["trans_err"]) == 0:
    return no_predictions()
  tp = np.cumsum(tp).astype(float)
  fp = np.cumsum(fp).astype(float)
  conf = np.array(conf)
  rec = tp / float(npos)
  rec_interp = np.linspace(0, 1, NELEM)
  conf = np.interp(rec_interp, rec, conf, right=0)
  out = {"confidence": conf}
  for key in TP_NAMES:
    tmp = cummean(np.array(match_data[key]))
    out[key] = np.interp(conf[::-1], match_data["conf"][::-1], tmp[::-1])[::-1]
  return out


def calc_tp(md, min_recall, metric_name):
  first_ind = round(100 * min_recall) + 1
  last_ind = max_recall_ind(md)
  if last_ind < first_ind:
    return 1.0
  return float(np.mean(md[metric_name][first_ind: last_ind + 1]))


def devkit_tp_errors(gt_boxes, pred_boxes, class_names, accumulate_fn=accumulate,
                     calc_tp_fn=calc_tp, dist_fcn=center_distance):
  """evaluate.py's TP part: per class, then `np.nanmean` over `class_names`."""
  per_class = {}
  for class_name in class_names:
    md = accumulate_fn(gt_boxes, pred_boxes, class_name, dist_fcn, DIST_TH_TP)
    per_class[class_name] = {}
    for metric_name in TP_NAMES:
      if class_name in ["traffic_cone"] and metric_name in ["orient_err"]:
        tp = np.nan
      else:
        tp = calc_tp_fn(md, MIN_RECALL, metric_name)
      per_class[class_name][metric_name] = tp
  means = {m: float(np.nanmean([per_class[c][m] for c in class_names])) for m in TP_NAMES}
  return per_class, means


# -- Scenes -----------------------------------------------------------------------------


def _rz(yaw):
  c, s = math.cos(yaw), math.sin(yaw)
  return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _devkit_name(category):
  return categories.normalize_name(category).replace(" ", "_")


def _scene(rng, classes, num_frames=12, low_recall_class=True):
  """World-frame boxes per frame: [(gt boxes, predicted boxes)] with GT ids on the
  predictions of a GT (query mode) and fresh ids on false positives."""
  frames = []
  for f in range(num_frames):
    gts, preds = [], []
    for category in classes:
      for _ in range(int(rng.integers(0, 4))):
        gt = {"id": len(gts) + 1, "name": category,
              "translation": np.r_[rng.uniform(-30, 30, 2), rng.uniform(0, 2)],
              "size": rng.uniform(0.3, 5, 3), "yaw": rng.uniform(-math.pi, math.pi)}
        gts.append(gt)
        if category == "construction vehicle" or rng.uniform() < 0.15:
          continue  # Missed.
        far = category == "bus" or rng.uniform() < 0.15
        offset = rng.normal(0, 0.6, 3) + (np.r_[rng.uniform(2.5, 5) * rng.choice([-1, 1]), 0, 0]
                                          if far else 0)
        preds.append({"id": gt["id"], "name": category, "translation": gt["translation"] + offset,
                      "size": gt["size"] * rng.uniform(0.6, 1.5, 3),
                      "yaw": gt["yaw"] + rng.normal(0, 0.8)})
      for _ in range(int(rng.integers(0, 2))):  # False positives.
        preds.append({"id": 1000 + len(preds), "name": category,
                      "translation": np.r_[rng.uniform(-30, 30, 2), rng.uniform(0, 2)],
                      "size": rng.uniform(0.3, 5, 3), "yaw": rng.uniform(-math.pi, math.pi)})
    if f == 0 and low_recall_class:  # Recall stays below min_recall: 1 match for 25 GT.
      for k in range(25):
        gts.append({"id": len(gts) + 1, "name": "trailer",
                    "translation": np.array([100.0 + 10 * k, 0.0, 0.0]),
                    "size": np.array([10.0, 2.5, 3.0]), "yaw": 0.0})
      preds.append({"id": len(gts), "name": "trailer", "translation": np.array([340.5, 0.3, 0.0]),
                    "size": np.array([9.0, 2.5, 3.0]), "yaw": 0.2})
    for p in preds:  # Some tied scores.
      p["score"] = float(rng.uniform(0.05, 1.0))
      if rng.uniform() < 0.2:
        p["score"] = round(p["score"], 1)
    frames.append((gts, preds))
  return frames


def _to_annotations(boxes, to_camera):
  return [ObjectAnnotation(b["id"], b["name"], to_camera @ _rz(b["yaw"]),
                           to_camera @ b["translation"], np.asarray(b["size"], float),
                           b.get("score")) for b in boxes]


def _devkit_boxes(frames):
  gt_boxes, pred_boxes = {}, {}
  for f, (gts, preds) in enumerate(frames):
    token = f"sample_{f}"
    gt_boxes[token] = [dict(b, name=_devkit_name(b["name"])) for b in gts]
    pred_boxes[token] = [dict(b, name=_devkit_name(b["name"])) for b in preds]
  return gt_boxes, pred_boxes


def _accumulate(frames, to_camera, symmetry=SymmetryTable({})):
  acc = box_metrics.BoxAccumulator()
  for gts, preds in frames:
    gt, pred = _to_annotations(gts, to_camera), _to_annotations(preds, to_camera)
    matches = box_metrics.match_frame(gt, pred, symmetry, symmetric_iou_steps=0)
    acc.add_frame(gt, pred, matches, symmetry, ate_ground_plane=True, nuscenes_tp=True)
  return acc


_KEYS = {"mATE": "trans_err", "mASE": "scale_err", "mAOE": "orient_err"}
CLASSES = ("car", "pedestrian", "barrier", "traffic cone", "bicycle", "bus",
           "construction vehicle")


def _max_difference(ours, per_class, means, with_gt):
  diffs = []
  for key, devkit_key in _KEYS.items():
    diffs.append(abs(ours[key] - means[devkit_key]))
    for category in with_gt:
      row, value = ours["per_category"][category], per_class[_devkit_name(category)][devkit_key]
      if math.isnan(value):
        assert key not in row, (category, key)
      else:
        diffs.append(abs(row[key] - value))
  return max(diffs)


def test_tp_errors_equal_the_devkit_on_random_boxes():
  worst = 0.0
  for seed in range(4):
    rng = np.random.default_rng(seed)
    to_camera = geometry.random_rotations(rng, 1)[0]  # The camera is not gravity aligned.
    frames = _scene(rng, CLASSES)
    frames[1][1].append({"id": 999, "name": "motorcycle", "score": 0.5,  # A class without GT.
                         "translation": np.zeros(3), "size": np.ones(3), "yaw": 0.0})
    ours = _accumulate(frames, to_camera).finalize(nuscenes_tp=True)
    with_gt = sorted({b["name"] for gts, _ in frames for b in gts})
    assert "motorcycle" not in with_gt and "trailer" in with_gt
    per_class, means = devkit_tp_errors(*_devkit_boxes(frames),
                                        [_devkit_name(c) for c in with_gt])
    worst = max(worst, _max_difference(ours, per_class, means, with_gt))
    # The edge cases are what they should be.
    for name in ("bus", "construction_vehicle", "trailer"):  # No match within 2 m / low recall.
      assert per_class[name] == {"trans_err": 1.0, "scale_err": 1.0, "orient_err": 1.0}
    assert math.isnan(per_class["traffic_cone"]["orient_err"])
    assert "mAOE" not in ours["per_category"]["traffic cone"]
    assert "mATE" not in ours["per_category"].get("motorcycle", {})
    assert 0 < per_class["car"]["trans_err"] < 2
    assert 0 < ours["mATE_all_pairs"] and ours["mATE_all_pairs"] != ours["mATE"]
  print(f"max |ours - nuscenes-devkit| over 4 scenes: {worst:.3g}")
  assert worst < 1e-9, worst


def test_barrier_yaw_has_period_pi_and_traffic_cone_no_orientation():
  gt = [{"id": 1, "name": n, "translation": np.array([5.0 * i, 0, 0]), "size": np.ones(3),
         "yaw": 0.3} for i, n in enumerate(("barrier", "car", "traffic cone"))]
  pred = [dict(g, score=0.9, yaw=0.3 + math.pi - 0.1) for g in gt]  # Turned by pi - 0.1.
  for i, (g, p) in enumerate(zip(gt, pred)):
    g["id"] = p["id"] = i + 1
  out = _accumulate([(gt, pred)], np.eye(3)).finalize(nuscenes_tp=True)
  per = out["per_category"]
  assert per["barrier"]["mAOE"] == pytest.approx(0.1, abs=1e-12)
  assert per["car"]["mAOE"] == pytest.approx(math.pi - 0.1, abs=1e-12)
  assert "mAOE" not in per["traffic cone"] and per["traffic cone"]["mATE"] == 0.0
  assert out["mAOE"] == pytest.approx(math.pi / 2, abs=1e-12)  # Over barrier and car.
  per_class, means = devkit_tp_errors(*_devkit_boxes([(gt, pred)]),
                                      ["barrier", "car", "traffic_cone"])
  assert means["orient_err"] == pytest.approx(out["mAOE"], abs=1e-12)
  # The names go through categories.normalize_name.
  assert box_metrics.nuscenes_yaw_period("Barrier") == math.pi
  assert not box_metrics.nuscenes_has_orientation("traffic_cone")


def test_a_class_with_no_match_within_2m_scores_1():
  gt = [{"id": 1, "name": "car", "translation": np.zeros(3), "size": np.ones(3), "yaw": 0.0}]
  pred = [dict(gt[0], score=0.8, translation=np.array([1.5, 1.5, 0.0]))]  # 2.12 m away.
  out = _accumulate([(gt, pred)], np.eye(3)).finalize(nuscenes_tp=True)
  assert out["mATE"] == out["mASE"] == out["mAOE"] == 1.0
  assert out["mATE_all_pairs"] == pytest.approx(math.hypot(1.5, 1.5))


def test_merge_and_state_dict_keep_the_records():
  rng = np.random.default_rng(11)
  to_camera = geometry.random_rotations(rng, 1)[0]
  frames = _scene(rng, CLASSES, num_frames=8)
  whole = _accumulate(frames, to_camera)
  merged = _accumulate(frames[:3], to_camera).merge(_accumulate(frames[3:], to_camera))
  assert merged.tp_records == whole.tp_records
  assert merged.category_tp_errors() == whole.category_tp_errors()


def test_the_nuscenes_protocol_reports_the_devkit_errors():
  """Through the evaluator with vocabulary classes, query mode, yaw-only scoring."""
  config = protocols.get_protocol("nuscenes_localization").eval_config()
  assert config.nuscenes_tp
  rng = np.random.default_rng(5)
  to_camera = geometry.random_rotations(rng, 1)[0]
  classes = ("car", "truck", "pedestrian", "bicycle")
  frames = _scene(rng, classes, num_frames=10, low_recall_class=False)
  acc = evaluator.MetricsAccumulator(config)
  for gts, preds in frames:
    acc.add_frame(_to_annotations(gts, to_camera), _to_annotations(preds, to_camera))
  ours = acc.finalize()
  with_gt = sorted({b["name"] for gts, _ in frames for b in gts})
  per_class, means = devkit_tp_errors(*_devkit_boxes(frames), with_gt)
  diff = _max_difference(ours, per_class, means, with_gt)
  print(f"max |ours - nuscenes-devkit| through the protocol: {diff:.3g}")
  assert diff < 1e-9, diff
  gathered = evaluator.MetricsAccumulator.from_state_dict(config, acc.state_dict()).finalize()
  assert gathered == ours
  for key in protocols.LOCALIZATION_KEYS:
    assert ours[key] is not None, key


def test_the_transcription_is_the_devkit():
  """The transcription above against nuscenes-devkit's own accumulate / calc_tp."""
  algo = pytest.importorskip("nuscenes.eval.detection.algo")
  data_classes = pytest.importorskip("nuscenes.eval.detection.data_classes")
  common = pytest.importorskip("nuscenes.eval.common.data_classes")
  utils = pytest.importorskip("nuscenes.eval.common.utils")

  def to_eval_boxes(boxes):
    out = common.EvalBoxes()
    for token, bs in boxes.items():
      out.add_boxes(token, [data_classes.DetectionBox(
          sample_token=token, translation=tuple(float(x) for x in b["translation"]),
          size=tuple(float(x) for x in b["size"]),
          rotation=(math.cos(b["yaw"] / 2), 0.0, 0.0, math.sin(b["yaw"] / 2)),
          detection_name=b["name"], detection_score=float(b.get("score", -1.0)))
          for b in bs])
    return out

  worst = 0.0
  for seed in range(3):
    rng = np.random.default_rng(seed)
    frames = _scene(rng, CLASSES)
    gt_boxes, pred_boxes = _devkit_boxes(frames)
    names = sorted({b["name"] for bs in gt_boxes.values() for b in bs})
    ref_per, ref_means = devkit_tp_errors(gt_boxes, pred_boxes, names)
    real_per, real_means = devkit_tp_errors(
        to_eval_boxes(gt_boxes), to_eval_boxes(pred_boxes), names,
        accumulate_fn=algo.accumulate, calc_tp_fn=algo.calc_tp, dist_fcn=utils.center_distance)
    for name in names:
      for key in TP_NAMES:
        a, b = ref_per[name][key], real_per[name][key]
        assert (math.isnan(a) and math.isnan(b)) or abs(a - b) < 1e-12, (name, key, a, b)
    for key in TP_NAMES:
      assert abs(ref_means[key] - real_means[key]) < 1e-12
    ours = _accumulate(frames, geometry.random_rotations(rng, 1)[0]).finalize(nuscenes_tp=True)
    worst = max(worst, _max_difference(ours, real_per, real_means, sorted(
        {b["name"] for gts, _ in frames for b in gts})))
  print(f"max |ours - nuscenes-devkit (the package)|: {worst:.3g}")
  assert worst < 1e-9, worst


def test_an_oracle_scores_0():
  rng = np.random.default_rng(3)
  to_camera = geometry.random_rotations(rng, 1)[0]
  frames = [(gts, [dict(g, score=float(rng.uniform())) for g in gts])
            for gts, _ in _scene(rng, ("car", "truck", "pedestrian"), num_frames=5,
                                 low_recall_class=False)]
  acc = evaluator.MetricsAccumulator(protocols.get_protocol("nuscenes_localization").eval_config())
  for gts, preds in frames:
    acc.add_frame(_to_annotations(gts, to_camera), _to_annotations(preds, to_camera))
  out = acc.finalize()
  for key in ("mATE", "mASE", "mAOE", "mATE_all_pairs", "mASE_all_pairs", "mAOE_all_pairs"):
    assert out[key] == pytest.approx(0.0, abs=1e-9), key
