"""Box metrics: AP (hand-derived, NOCS reference), IoUs (exact, legacy), errors."""

import math

import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.data.release import ObjectAnnotation
from nocsformer_jax.evaluation import box_metrics
from nocsformer_jax.evaluation.symmetry import SymmetryTable

I3 = np.eye(3)


def _rz(deg):
  return geometry.axis_angle_to_matrix([0, 0, 1], math.radians(deg))


# -- AP ----------------------------------------------------------------------------


def test_voc_ap_hand_derived():
  # Sorted by score: TP FP TP FP TP, 4 GT objects.
  # precision: 1/1, 1/2, 2/3, 2/4, 3/5; recall: .25, .25, .5, .5, .75.
  # Monotone (max to the right) precision at the recall steps:
  #   r=.25 -> 1, r=.5 -> max(2/3, 1/2, 3/5) = 2/3, r=.75 -> 3/5, r=1 -> 0.
  # AP = .25 * 1 + .25 * 2/3 + .25 * 3/5 = 0.5666...
  scores = [0.5, 0.9, 0.6, 0.8, 0.7]  # Given unsorted on purpose.
  tps = [True, True, False, False, True]
  assert box_metrics.voc_ap(scores, tps, 4) == pytest.approx(0.25 + 0.25 * 2 / 3 + 0.25 * 3 / 5)


def test_voc_ap_edge_cases():
  assert box_metrics.voc_ap([], [], 0) is None
  assert box_metrics.voc_ap([], [], 3) == 0.0
  assert box_metrics.voc_ap([1.0, 1.0], [True, True], 2) == 1.0
  assert box_metrics.voc_ap([0.9], [False], 1) == 0.0


def _nocs_reference_ap(pred_match, pred_scores, num_gt):
  """Transcription of compute_ap_from_matches_scores (hughw19/NOCS_CVPR2019 utils.py)."""
  idx = np.argsort(pred_scores)[::-1]
  pred_match = pred_match[idx]
  precisions = np.cumsum(pred_match > -1) / (np.arange(len(pred_match)) + 1)
  recalls = np.cumsum(pred_match > -1).astype(np.float32) / num_gt
  precisions = np.concatenate([[0], precisions, [0]])
  recalls = np.concatenate([[0], recalls, [1]])
  for i in range(len(precisions) - 2, -1, -1):
    precisions[i] = np.maximum(precisions[i], precisions[i + 1])
  indices = np.where(recalls[:-1] != recalls[1:])[0] + 1
  return np.sum((recalls[indices] - recalls[indices - 1]) * precisions[indices])


def test_voc_ap_matches_nocs_reference_without_ties():
  rng = np.random.default_rng(0)
  for _ in range(20):
    n = int(rng.integers(1, 30))
    scores = rng.permutation(n) / n + 0.01
    tps = rng.uniform(size=n) < 0.6
    num_gt = int(tps.sum() + rng.integers(0, 4)) or 1
    ref = _nocs_reference_ap(np.where(tps, 0, -1), scores, num_gt)
    assert box_metrics.voc_ap(scores, tps, num_gt) == pytest.approx(ref, abs=1e-6)


def test_voc_ap_ties_do_not_depend_on_order():
  scores = [0.9, 0.5, 0.5, 0.5, 0.2]
  tps = [True, True, False, False, True]
  a = box_metrics.voc_ap(scores, tps, 3)
  b = box_metrics.voc_ap(scores[::-1], tps[::-1], 3)
  assert a == b
  # Group at 0.5 evaluated once: (r, p) = (1/3, 1), (2/3, 2/4), (1, 3/5) -> 1/3 + 1/3 * 3/5 * 2.
  assert a == pytest.approx(1 / 3 + 2 / 3 * 3 / 5)


def test_greedy_match_by_score_then_iou():
  iou = np.array([[0.6, 0.8],    # low score: wants GT 1
                  [0.7, 0.9]])   # high score: takes GT 1 first
  match = box_metrics.greedy_match(iou, [0.1, 0.9], 0.5)
  assert match.tolist() == [0, 1]
  assert box_metrics.greedy_match(iou, [0.1, 0.9], 0.85).tolist() == [-1, 1]
  # Strictly above the threshold.
  assert box_metrics.greedy_match(np.array([[0.5]]), [1.0], 0.5).tolist() == [-1]


# -- IoUs ------------------------------------------------------------------------


def test_iou_of_offset_unit_cubes():
  for offset, expected in ((0.0, 1.0), (0.5, 0.5 / 1.5), (0.75, 0.25 / 1.75), (1.0, 0.0)):
    value = geometry.iou_3d(I3, [0, 0, 5], [1, 1, 1], I3, [offset, 0, 5], [1, 1, 1])
    assert value == pytest.approx(expected, abs=1e-12)
  # Diagonal offset (0.5, 0.5, 0.5): intersection 1/8, union 2 - 1/8.
  value = geometry.iou_3d(I3, [0, 0, 5], [1, 1, 1], I3, [0.5, 0.5, 5.5], [1, 1, 1])
  assert value == pytest.approx((1 / 8) / (2 - 1 / 8))


def _nocs_legacy_reference(rt_1, rt_2, scales_1, scales_2):
  """Transcription of asymmetric_3d_iou in compute_3d_iou_new (NOCS_CVPR2019 utils.py)."""
  def get_3d_bbox(s):
    b = np.array([[s[0] / 2, +s[1] / 2, s[2] / 2], [s[0] / 2, +s[1] / 2, -s[2] / 2],
                  [-s[0] / 2, +s[1] / 2, s[2] / 2], [-s[0] / 2, +s[1] / 2, -s[2] / 2],
                  [+s[0] / 2, -s[1] / 2, s[2] / 2], [+s[0] / 2, -s[1] / 2, -s[2] / 2],
                  [-s[0] / 2, -s[1] / 2, s[2] / 2], [-s[0] / 2, -s[1] / 2, -s[2] / 2]])
    return b.transpose()

  def transform(coords, rt):
    coords = np.vstack([coords, np.ones((1, coords.shape[1]), dtype=np.float32)])
    new = rt @ coords
    return new[:3, :] / new[3, :]

  b1 = transform(get_3d_bbox(scales_1), rt_1)
  b2 = transform(get_3d_bbox(scales_2), rt_2)
  max1, min1 = np.amax(b1, axis=0), np.amin(b1, axis=0)
  max2, min2 = np.amax(b2, axis=0), np.amin(b2, axis=0)
  omin, omax = np.maximum(min1, min2), np.minimum(max1, max2)
  inter = 0 if np.amin(omax - omin) < 0 else np.prod(omax - omin)
  return inter / (np.prod(max1 - min1) + np.prod(max2 - min2) - inter)


def _rt(r, t, scale=1.0):
  out = np.eye(4)
  out[:3, :3] = scale * np.asarray(r)
  out[:3, 3] = t
  return out


def test_legacy_iou_reproduces_nocs_code():
  rng = np.random.default_rng(3)
  rots = geometry.random_rotations(rng, 10)
  for k in range(10):
    size_a, size_b = rng.uniform(0.2, 1.0, 3), rng.uniform(0.2, 1.0, 3)
    t_a = rng.uniform(-0.3, 0.3, 3) + [0, 0, 1.5]
    t_b = t_a + rng.uniform(-0.2, 0.2, 3)
    r_b = rots[k]
    ours = box_metrics.legacy_iou_3d(I3, t_a, size_a, r_b, t_b, size_b)
    # NOCS stores sRT (scale = |size|) with unit-diagonal "scales"; same corners.
    s_a, s_b = np.linalg.norm(size_a), np.linalg.norm(size_b)
    ref = _nocs_legacy_reference(_rt(I3, t_a, s_a), _rt(r_b, t_b, s_b), size_a / s_a,
                                 size_b / s_b)
    assert ours == pytest.approx(ref, rel=1e-9, abs=1e-12)


def test_legacy_iou_differs_from_exact_in_the_documented_way():
  # Unit cube vs the same cube turned 45 degrees about the vertical axis.
  r45 = _rz(45)
  t = [0.0, 0.0, 3.0]
  exact = geometry.iou_3d(I3, t, [1, 1, 1], r45, t, [1, 1, 1])
  # Octagon of area 2 (sqrt 2 - 1) x height 1: IoU = 0.828 / (2 - 0.828) = 1 / sqrt 2.
  assert exact == pytest.approx(1 / math.sqrt(2))
  legacy = box_metrics.legacy_iou_3d(I3, t, [1, 1, 1], r45, t, [1, 1, 1])
  assert legacy == pytest.approx(_nocs_legacy_reference(_rt(I3, t), _rt(r45, t), [1, 1, 1],
                                                        [1, 1, 1]))
  assert abs(legacy - exact) > 0.1
  # The later axis=1 fix is the IoU of the corners' axis-aligned boxes:
  # unit cube vs a sqrt2 x sqrt2 x 1 box -> 1 / (1 + 2 - 1) = 0.5.
  assert box_metrics.legacy_iou_3d(I3, t, [1, 1, 1], r45, t, [1, 1, 1],
                                   axis_fixed=True) == pytest.approx(0.5)
  # Per-corner reduction over x, y, z: moving both boxes together changes the
  # legacy value, never the exact one.
  shift = np.array([2.0, -1.0, 4.0])
  assert geometry.iou_3d(I3, t + shift, [1, 1, 1], r45, t + shift, [1, 1, 1]) == (
      pytest.approx(exact))
  moved = box_metrics.legacy_iou_3d(I3, t + shift, [1, 1, 1], r45, t + shift, [1, 1, 1])
  assert abs(moved - legacy) > 0.01
  # Offset unit cubes (exact 1/3): the legacy value is not 1/3 either.
  offset = box_metrics.legacy_iou_3d(I3, [0, 0, 3], [1, 1, 1], I3, [0.5, 0, 3], [1, 1, 1])
  assert abs(offset - 1 / 3) > 0.1
  # Identical boxes are 1 in both.
  assert box_metrics.legacy_iou_3d(r45, t, [1, 2, 3], r45, t, [1, 2, 3]) == pytest.approx(1.0)


def test_symmetric_iou_for_z_symmetric_categories():
  size = [1.0, 2.0, 1.0]  # Non-square footprint: a yaw error lowers the IoU.
  t = [0, 0, 4]
  plain = geometry.iou_3d(_rz(36), t, size, I3, t, size)
  assert plain < 0.9
  # 20 steps of 18 degrees include -36 degrees.
  best = box_metrics.symmetric_iou(geometry.iou_3d, _rz(36), t, size, I3, t, size, 20)
  assert best == pytest.approx(1.0)


@pytest.mark.parametrize("steps", [20, 12, 7])
def test_symmetric_exact_iou_is_the_maximum_over_every_turn(steps):
  # Against the brute force over all `steps` turns: the half turns it skips change nothing.
  iou_fn = geometry.iou_3d
  rng = np.random.default_rng(steps)
  rotations = geometry.random_rotations(rng, 40)
  for i in range(20):
    t_gt, size_gt = rng.normal(0, 0.3, 3) + [0, 0, 5], rng.uniform(0.3, 2.0, 3)
    t_pred, size_pred = t_gt + rng.normal(0, 0.4, 3), size_gt * rng.uniform(0.6, 1.5, 3)
    args = (t_pred, size_pred, rotations[2 * i + 1], t_gt, size_gt)
    every = max(iou_fn(rotations[2 * i] @ _rz(360 * k / steps), *args) for k in range(steps))
    got = box_metrics.symmetric_iou(iou_fn, rotations[2 * i], *args, steps=steps,
                                    half_turn_invariant=True)
    assert got == pytest.approx(every, abs=1e-12)
    assert every > 0 or i  # The draws overlap (the first at least).
    # The legacy IoU is not: its turns are all computed.
    legacy = max(box_metrics.legacy_iou_3d(rotations[2 * i] @ _rz(360 * k / steps), *args)
                 for k in range(steps))
    assert box_metrics.symmetric_iou(box_metrics.legacy_iou_3d, rotations[2 * i], *args,
                                     steps=steps) == pytest.approx(legacy, abs=1e-12)


# -- Errors ------------------------------------------------------------------------


def test_size_iou_and_ase():
  assert box_metrics.size_iou([1, 1, 1], [2, 1, 1]) == pytest.approx(0.5)
  # min = (1, 1, 0.5): 0.5 / (2 + 0.5 - 0.5) = 0.25.
  assert box_metrics.size_iou([2, 1, 1], [1, 1, 0.5]) == pytest.approx(0.25)


def test_yaw_error():
  r = geometry.random_rotations(np.random.default_rng(5), 1)[0]
  assert box_metrics.yaw_error(r @ _rz(30), r) == pytest.approx(math.radians(30))
  assert box_metrics.yaw_error(r @ _rz(-150), r) == pytest.approx(math.radians(150))
  # Period pi (180-degree symmetric): 170 degrees is 10 degrees off.
  assert box_metrics.yaw_error(r @ _rz(170), r, period=math.pi) == pytest.approx(
      math.radians(10))
  # A tilt about the GT X axis does not change the heading of +X.
  tilt = geometry.axis_angle_to_matrix([1, 0, 0], 0.4)
  assert box_metrics.yaw_error(r @ tilt, r) == pytest.approx(0.0, abs=1e-12)
  # yaw_only_rotation keeps the GT gravity and the predicted yaw.
  pred = r @ _rz(25) @ geometry.axis_angle_to_matrix([0, 1, 0], 0.3)
  yo = box_metrics.yaw_only_rotation(pred, r)
  assert np.allclose(yo[:, 2], r[:, 2])
  assert box_metrics.yaw_error(yo, r) == pytest.approx(box_metrics.yaw_error(pred, r))
  # +X pointing straight up: no yaw. Scored as predicted (pi/2 off), never as the GT itself.
  up = r @ geometry.axis_angle_to_matrix([0, 1, 0], -math.pi / 2)
  assert box_metrics.yaw_error(up, r) == pytest.approx(math.pi / 2)
  np.testing.assert_array_equal(box_metrics.yaw_only_rotation(up, r), up)
  assert box_metrics.yaw_error(box_metrics.yaw_only_rotation(up, r), r) == pytest.approx(
      math.pi / 2)


def _obj(i, cat, t, size=(1, 1, 1), rot=I3, score=None):
  return ObjectAnnotation(i, cat, np.asarray(rot, float), np.asarray(t, float),
                          np.asarray(size, float), score)


def test_match_frame_query_and_detection_modes():
  sym = SymmetryTable.from_vocabulary()
  gt = [_obj(1, "car", [0, 0, 5]), _obj(2, "car", [3, 0, 5]), _obj(3, "chair", [6, 0, 5])]
  pred = [
      _obj(1, "car", [0.5, 0, 5], score=0.9),    # query pair with GT 1, IoU 1/3
      _obj(70, "car", [3.2, 0, 5], score=0.8),   # detection: GT 2, IoU 0.8/1.2
      _obj(71, "car", [3.0, 0, 5], score=0.1),   # detection duplicate: GT 2 taken -> FP
      _obj(72, "chair", [30, 0, 5], score=0.5),  # detection miss
  ]
  m = box_metrics.match_frame(gt, pred, sym)
  assert sorted(m.pairs) == [(0, 0), (1, 1)]
  assert m.num_gt == {"car": 2, "chair": 1}
  recs = {key: sorted(r) for key, r in m.ap_records.items()}
  assert recs["ap3d@25"] == [("car", 0.1, False), ("car", 0.8, True), ("car", 0.9, True),
                             ("chair", 0.5, False)]
  assert recs["ap3d@50"] == [("car", 0.1, False), ("car", 0.8, True), ("car", 0.9, False),
                             ("chair", 0.5, False)]
  acc = box_metrics.BoxAccumulator()
  acc.add_frame(gt, pred, m, sym)
  out = acc.finalize()
  # car @25: TP(.9) TP(.8) FP(.1), 2 GT -> AP 1; chair: 0 -> mean 0.5.
  assert out["ap3d@25"] == pytest.approx(0.5)
  assert out["per_category"]["car"]["mATE"] == pytest.approx((0.5 + 0.2) / 2)
  assert out["per_category"]["car"]["iou3d_mean"] == pytest.approx((1 / 3 + 0.8 / 1.2) / 2)
  assert out["mAOE"] == pytest.approx(0.0)
  assert "chair" not in out["per_category"] or "mATE" not in out["per_category"]["chair"]


def test_detection_matching_respects_category():
  # A car prediction exactly on a chair GT (IoU 1) is not a match: detection
  # mode pairs only GT of the prediction's category (SPEC §5).
  sym = SymmetryTable.from_vocabulary()
  gt = [_obj(1, "chair", [0, 0, 5])]
  pred = [_obj(70, "car", [0, 0, 5], score=0.9)]
  m = box_metrics.match_frame(gt, pred, sym)
  assert m.pairs == []
  for key, recs in m.ap_records.items():
    assert recs == [("car", 0.9, False)], key
  acc = box_metrics.BoxAccumulator()
  acc.add_frame(gt, pred, m, sym)
  out = acc.finalize()
  assert out["ap3d@25"] == 0.0  # chair: 1 GT, no chair prediction; car has no GT.
  assert out["mATE"] is None and out["iou3d_mean"] is None


def test_error_metrics_use_detection_matches_above_a_quarter():
  # Detection-mode unit cubes offset by 0.5 along X: IoU 0.5 / 1.5 = 1/3, in
  # (0.25, 0.5]: a match for the error metrics (tau = 0.25), a FP at AP@50.
  sym = SymmetryTable.from_vocabulary()
  gt = [_obj(1, "car", [0, 0, 5])]
  pred = [_obj(70, "car", [0.5, 0, 5], score=0.9)]
  m = box_metrics.match_frame(gt, pred, sym)
  assert m.pairs == [(0, 0)]
  assert m.pair_iou == [pytest.approx(1 / 3, abs=1e-12)]
  assert m.ap_records["ap3d@25"] == [("car", 0.9, True)]
  assert m.ap_records["ap3d@50"] == [("car", 0.9, False)]
  acc = box_metrics.BoxAccumulator()
  acc.add_frame(gt, pred, m, sym)
  out = acc.finalize()
  assert out["iou3d_mean"] == pytest.approx(1 / 3, abs=1e-12)
  assert out["mATE"] == pytest.approx(0.5, abs=1e-12)
  assert out["mASE"] == pytest.approx(0.0, abs=1e-12)


def test_mate_is_the_euclidean_centre_distance():
  # Query pair offset by (0.3, 0.4, 0): |offset|_2 = 0.5 (3-4-5), not |.|_1 = 0.7.
  sym = SymmetryTable.from_vocabulary()
  gt = [_obj(1, "car", [0, 0, 5])]
  pred = [_obj(1, "car", [0.3, 0.4, 5], score=1.0)]
  m = box_metrics.match_frame(gt, pred, sym)
  acc = box_metrics.BoxAccumulator()
  acc.add_frame(gt, pred, m, sym)
  assert acc.finalize()["mATE"] == pytest.approx(0.5, abs=1e-12)


def test_query_true_positive_needs_iou_strictly_above_tau():
  # Unit cube centred inside a 2 x 1 x 1 GT box: intersection 1, union 2,
  # IoU exactly 0.5 (computed exactly). SPEC §5: TP iff IoU > tau, so a TP at
  # AP@25 but not at AP@50.
  sym = SymmetryTable.from_vocabulary()
  gt = [_obj(1, "car", [0, 0, 5], size=(2, 1, 1))]
  pred = [_obj(1, "car", [0, 0, 5], size=(1, 1, 1), score=0.9)]
  m = box_metrics.match_frame(gt, pred, sym)
  assert m.pair_iou == [0.5]
  assert m.ap_records["ap3d@25"] == [("car", 0.9, True)]
  assert m.ap_records["ap3d@50"] == [("car", 0.9, False)]
  acc = box_metrics.BoxAccumulator()
  acc.add_frame(gt, pred, m, sym)
  out = acc.finalize()
  assert out["ap3d@25"] == 1.0 and out["ap3d@50"] == 0.0


def test_size_iou_compares_extents_axis_by_axis():
  # Sizes are extents along object X, Y, Z (SPEC §2), compared per axis after
  # aligning orientations: [1, 2, 3] vs [3, 2, 1] -> min = (1, 2, 1), inter 2,
  # union 6 + 6 - 2 = 10, IoU 0.2, mASE 0.8 (not a perfect 0 after sorting).
  assert box_metrics.size_iou([1, 2, 3], [3, 2, 1]) == pytest.approx(0.2, abs=1e-12)
  sym = SymmetryTable.from_vocabulary()
  gt = [_obj(1, "car", [0, 0, 5], size=(3, 2, 1))]
  pred = [_obj(1, "car", [0, 0, 5], size=(1, 2, 3), score=1.0)]
  acc = box_metrics.BoxAccumulator()
  acc.add_frame(gt, pred, box_metrics.match_frame(gt, pred, sym), sym)
  assert acc.finalize()["mASE"] == pytest.approx(0.8, abs=1e-12)


def test_match_frame_maximises_iou_about_the_object_z_of_z_symmetric_classes():
  # GT turned 90 deg about camera X (object +Z along camera +Y); the prediction
  # is the GT turned 36 deg about its own +Z. The turn -36 deg (k = 18 of 20)
  # about the object Z gives the GT box back: IoU 1 for a Z-symmetric bottle,
  # for both IoUs. Turns about the camera Z would not undo it. A car (not
  # symmetric) with the same boxes keeps the lower plain IoU.
  sym = SymmetryTable.from_vocabulary()
  assert sym.is_z_symmetric("bottle") and not sym.is_z_symmetric("car")
  rx90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # Exact Rx(90 deg).
  size = (1, 2, 3)  # Non-square footprint: the yaw error matters for the plain IoU.
  for cat in ("bottle", "car"):
    gt = [_obj(1, cat, [0, 0, 5], size=size, rot=rx90)]
    pred = [_obj(1, cat, [0, 0, 5], size=size, rot=rx90 @ _rz(36), score=1.0)]
    m = box_metrics.match_frame(gt, pred, sym)
    if cat == "bottle":
      assert m.pair_iou == [pytest.approx(1.0, abs=1e-9)]
      # The legacy IoU is maximised too (1 for identical boxes).
      assert m.ap_records["ap3d_legacy@50"] == [("bottle", 1.0, True)]
    else:
      assert m.pair_iou[0] < 0.9


def test_maoe_folds_180_symmetric_and_leaves_out_z_symmetric_classes():
  # Query pairs (far apart), each prediction the GT turned about its +Z:
  #   car (none) by 30 deg -> 30 deg;  table (z180) by 170 deg -> period pi:
  #   10 deg;  bottle (z) by 90 deg -> no mAOE.
  # mAOE = mean over categories with a value = (30 + 10) / 2 = 20 deg.
  sym = SymmetryTable.from_vocabulary()
  assert sym.is_z180_symmetric("table") and sym.is_z_symmetric("bottle")
  gt = [_obj(1, "car", [-5, 0, 10]), _obj(2, "table", [0, 0, 10]),
        _obj(3, "bottle", [5, 0, 10])]
  pred = [_obj(1, "car", [-5, 0, 10], rot=_rz(30), score=1.0),
          _obj(2, "table", [0, 0, 10], rot=_rz(170), score=1.0),
          _obj(3, "bottle", [5, 0, 10], rot=_rz(90), score=1.0)]
  acc = box_metrics.BoxAccumulator()
  acc.add_frame(gt, pred, box_metrics.match_frame(gt, pred, sym), sym)
  out = acc.finalize()
  per = out["per_category"]
  assert per["car"]["mAOE"] == pytest.approx(math.radians(30), abs=1e-12)
  assert per["table"]["mAOE"] == pytest.approx(math.radians(10), abs=1e-12)
  assert "mAOE" not in per["bottle"]
  assert out["mAOE"] == pytest.approx(math.radians(20), abs=1e-12)


# nuscenes-devkit (nuscenes/eval/common/utils.py) does not install beside this library (it
# pins numpy < 2), so its three true-positive errors are spelled out from its definitions,
# in its gravity-aligned frame (z up, yaw about z; nuscenes_tp_test.py has the whole
# accumulate / calc_tp):
#   center_distance = ||t_pred[:2] - t_gt[:2]||;
#   yaw_diff = |angle_diff(yaw_gt, yaw_pred, 2 pi)|, the wrapped difference in [0, pi];
#   scale_iou = prod(min(wlh)) / (prod(wlh_gt) + prod(wlh_pred) - prod(min(wlh))).
def _devkit_center_distance(t_gt, t_pred):
  return float(np.hypot(*(np.asarray(t_pred[:2]) - np.asarray(t_gt[:2]))))


def _devkit_yaw_diff(yaw_gt, yaw_pred):
  diff = (yaw_gt - yaw_pred + math.pi) % (2 * math.pi) - math.pi
  return abs(diff)


def _devkit_scale_iou(size_gt, size_pred):
  inter = np.prod(np.minimum(size_gt, size_pred))
  return float(inter / (np.prod(size_gt) + np.prod(size_pred) - inter))


def _yaw_rotation(yaw):
  c, s = math.cos(yaw), math.sin(yaw)
  return np.asarray([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_nuscenes_errors_match_the_devkit_definitions_in_any_camera_frame():
  rng = np.random.default_rng(7)
  # The camera frame is not gravity aligned: world (z up) -> camera by a random rotation.
  to_camera = geometry.random_rotations(rng, 1)[0]
  for _ in range(50):
    t_gt, t_pred = rng.normal(0, 5, 3), rng.normal(0, 5, 3)
    yaw_gt, yaw_pred = rng.uniform(-math.pi, math.pi, 2)
    size_gt, size_pred = rng.uniform(0.3, 5, 3), rng.uniform(0.3, 5, 3)
    rot_gt = to_camera @ _yaw_rotation(yaw_gt)
    rot_pred = to_camera @ _yaw_rotation(yaw_pred)
    ate = box_metrics.centre_distance(to_camera @ t_pred, to_camera @ t_gt, rot_gt,
                                      ground_plane=True)
    assert ate == pytest.approx(_devkit_center_distance(t_gt, t_pred), abs=1e-9)
    assert box_metrics.centre_distance(to_camera @ t_pred, to_camera @ t_gt, rot_gt) == \
        pytest.approx(float(np.linalg.norm(t_pred - t_gt)), abs=1e-9)
    assert box_metrics.yaw_error(rot_pred, rot_gt) == pytest.approx(
        _devkit_yaw_diff(yaw_gt, yaw_pred), abs=1e-9)
    assert box_metrics.size_iou(size_pred, size_gt) == pytest.approx(
        _devkit_scale_iou(size_gt, size_pred), abs=1e-12)


def test_the_nuscenes_protocol_scores_mate_on_the_ground_plane():
  from nocsformer_jax.evaluation import evaluator, protocols  # pylint: disable=g-import-not-at-top
  gt = [_obj(1, "car", (0.0, 0.0, 10.0), size=(4, 2, 1.5))]
  # 0.3 m off along the GT up axis (+Z, gravity), 0.4 m on the ground: 0.5 m in 3D.
  pred = [_obj(1, "car", (0.4, 0.0, 10.3), size=(4, 2, 1.5), score=1.0)]
  out = {}
  for name, config in (("generic", evaluator.EvalConfig()),
                       ("nuscenes", protocols.get_protocol("nuscenes_localization")
                        .eval_config())):
    acc = evaluator.MetricsAccumulator(config)
    acc.add_frame(gt, pred)
    out[name] = acc.finalize()
  assert out["generic"]["mATE"] == pytest.approx(0.5) == out["generic"]["mATE_3d"]
  assert out["generic"]["mATE_all_pairs"] == out["generic"]["mATE"]
  assert out["nuscenes"]["mATE_all_pairs"] == pytest.approx(0.4)
  assert out["nuscenes"]["mATE"] == pytest.approx(0.4)  # nuScenes' TP error of one match.
  assert out["nuscenes"]["mATE_3d"] == pytest.approx(0.5)
