"""3D box metrics: pairing, AP on exact and legacy 3D IoU, mATE/mASE/mAOE
(per-pair means, and nuScenes' true-positive errors as nuscenes-devkit computes them).

Pairing (SPEC §5). A prediction that carries the `object_id` of a GT object
of its frame is paired with it (query mode: NOCSformer is prompted with GT
boxes). The remaining predictions are matched to the remaining GT objects of
the same category, per frame, greedily: predictions in decreasing score, each
takes the unmatched GT with the highest IoU strictly above the AP threshold
(detection mode; this is the matching of the original NOCS evaluation). AP
uses the matching at each threshold; the per-pair error metrics (`iou3d_mean`,
`mATE_all_pairs`, `mATE_3d`, `mASE_all_pairs`, `mAOE_all_pairs`) and the
orientation accuracies use the query pairs plus the detection matches at
tau = 0.25.

AP is VOC all-point AP per category (precision made monotone from the right,
summed over recall steps, the padding of the NOCS code: recall 0 -> 1,
precision 0 at both ends), then averaged over categories that have GT.
Predictions with equal scores are treated as one group (the PR curve is only
evaluated between distinct scores), so AP does not depend on the order in
which frames or hosts deliver tied predictions; without ties this is exactly
the VOC/NOCS value.

Legacy IoU (`ap3d_legacy@25/@50`). Published NOCS-Real275 tables use
`compute_3d_iou_new` of the original NOCS code (hughw19/NOCS_CVPR2019,
utils.py, commit f882eb88; also copied into SPD/SGPA/DualPoseNet-style
repositories). Its inner `asymmetric_3d_iou` builds the 8 box corners as a
`(3, 8)` array (`get_3d_bbox` returns `[3, N]`, `transform_coordinates_3d`
keeps `[3, N]`) and then takes `np.amax(bbox_3d, axis=0)` /
`np.amin(..., axis=0)`, i.e. the max/min over the *coordinates x, y, z of
each corner* instead of over the corners. The result is an 8-vector per box
(one `[min(x_k, y_k, z_k), max(x_k, y_k, z_k)]` interval per corner k);
"intersection" is the product over the 8 corners of the overlap of box A's
and box B's interval for that corner (0 if any overlap is negative) and
"union" is `prod(len_A) + prod(len_B) - intersection`. This is not a volume:
it is 1 for identical boxes but otherwise depends on where the boxes sit in
the camera frame (moving both boxes together changes it), is neither the
exact oriented IoU nor the IoU of the axis-aligned bounding boxes, and is
usually far more lenient than either at tau = 0.5 (issue
hughw19/NOCS_CVPR2019#47; CPPF and Wild6D re-scored with `axis=1`).
`legacy_iou_3d(..., axis_fixed=True)` is that later fix (axis-aligned IoU of
the corners' bounding boxes in the camera frame), for comparison only. A
true positive needs `iou > tau`, for both IoUs, as in the NOCS code's
`compute_3d_matches` (`if iou > iou_thres`). The NOCS code
also maximises the IoU of bottle/bowl/can (and handle-less mugs) over 20
rotations of the prediction about the up axis; here that applies to every
category marked Z-symmetric (`symmetry.SymmetryTable`), about the object +Z
(OmniNOCS up) axis, for both IoUs, `symmetric_iou_steps` of them (0 = off).
NOCS' `handle_visibility` does not exist in OmniNOCS.

Per-pair errors, each a mean over the pairs of a category, then over categories:
`mATE_all_pairs` = centre distance (metres): in 3D, or with `ground_plane=True`
(the nuScenes protocol; nuscenes-devkit's `center_distance` is the xy distance
in its gravity-aligned frames) on the ground plane: the component of the offset
along the GT box's up axis (+Z, gravity for upright objects; frames carry no
gravity vector) removed. `mATE_3d` is always the 3D distance.
`mASE_all_pairs` = 1 - IoU of the two sizes after aligning centres and
orientations = 1 - prod(min(s_a, s_b)) / (prod(s_a) + prod(s_b) - prod(min)).
`mAOE_all_pairs` = yaw error: the angle, about the GT object's gravity (+Z)
axis, between the GT +X axis and the predicted +X axis projected onto the GT's
horizontal plane (SPEC §2), in [0, pi]; folded to [0, pi/2] (period pi) for
categories marked 180-degree symmetric; Z-symmetric categories are left out.

`mATE`, `mASE`, `mAOE`: with `nuscenes_tp` (the `nuscenes_localization`
protocol, the numbers of the paper's Table 4) nuScenes' own true-positive errors,
as nuscenes-devkit computes them (`nuscenes/eval/detection/algo.py`: `accumulate`
at `dist_th_tp` = 2 m and `calc_tp`; `evaluate.py`; `detection_cvpr_2019.json`):
per category, every prediction is matched, in decreasing score (ties: the later
prediction first, the devkit's order), to the nearest still unmatched GT box of
its category and frame by ground-plane centre distance, a match if that is
below 2 m (object ids are not used). Over the matches in decreasing score, each
error's cumulative mean (`cummean`) is taken as a function of the score,
resampled at the scores where the recall curve crosses the 101 recall points
0, 0.01, ..., 1, and averaged over the recall points above `min_recall` = 0.1 up
to the highest recall reached; a category whose recall never passes 0.1 (no
match within 2 m included) gets error 1. The errors are those above with
nuScenes' class rules instead of the symmetry table: ATE on the ground plane,
yaw period pi for `barrier` only, no orientation error for `traffic cone`
(names compared with `categories.normalize_name`). Then the mean over the
evaluated categories that have GT (the devkit averages over its fixed 10-class
list, where an absent class would count as error 1). Not reproduced: the
devkit's filtering of boxes beyond each class's range from the ego vehicle or
without LiDAR/radar points (the release's boxes are scored as given), and the
velocity / attribute errors. Without `nuscenes_tp`, `mATE`, `mASE`, `mAOE` are
the per-pair means (SPEC §5), equal to the `*_all_pairs` keys.
"""

import dataclasses
import math
from typing import Callable, Iterable, Sequence

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data import categories as categories_lib
from nocsformer_jax.evaluation.sums import CategorySums
from nocsformer_jax.evaluation.symmetry import SymmetryTable

AP_THRESHOLDS: dict[str, float] = {"25": 0.25, "50": 0.5}
MATCH_THRESHOLD = 0.25  # Detection-mode matches used by the error metrics.
ERROR_METRICS = ("iou3d_mean", "mATE_all_pairs", "mATE_3d", "mASE_all_pairs", "mAOE_all_pairs")
# The plain keys: nuScenes' true-positive errors with `nuscenes_tp`, else these per-pair means.
TP_METRICS = {"mATE": "mATE_all_pairs", "mASE": "mASE_all_pairs", "mAOE": "mAOE_all_pairs"}
# nuscenes-devkit's detection_cvpr_2019 configuration and DetectionMetricData.nelem.
NUSCENES_DIST_TH_TP = 2.0
NUSCENES_MIN_RECALL = 0.1
NUSCENES_RECALL_POINTS = 101
IOU_KINDS = ("ap3d", "ap3d_legacy")
SYMMETRIC_IOU_STEPS = 20


def ap_keys(thresholds: dict[str, float] = AP_THRESHOLDS) -> tuple[str, ...]:
  return tuple(f"{kind}@{name}" for kind in IOU_KINDS for name in thresholds)


# -- Box-pair quantities ---------------------------------------------------------


def legacy_iou_3d(rot_a, t_a, size_a, rot_b, t_b, size_b, *, axis_fixed: bool = False) -> float:
  """The original NOCS code's 3D "IoU" (see the module docstring).

  Args:
    rot_a, t_a, size_a, rot_b, t_b, size_b: boxes as in `geometry.iou_3d`.
    axis_fixed: reduce over the corners (axis 1) instead of over x, y, z
      (axis 0): the later fix, the camera-frame axis-aligned-box IoU.

  Returns:
    The value in [0, 1]; 0 where the NOCS code would divide 0 by 0.
  """
  # (3, 8) like NOCS' bbox_3d; the corner order does not matter (the same
  # permutation of both boxes leaves every product and min unchanged).
  corners_a = geometry.box_corners(rot_a, t_a, size_a).T
  corners_b = geometry.box_corners(rot_b, t_b, size_b).T
  axis = 1 if axis_fixed else 0
  max_a, min_a = corners_a.max(axis=axis), corners_a.min(axis=axis)
  max_b, min_b = corners_b.max(axis=axis), corners_b.min(axis=axis)
  overlap = np.minimum(max_a, max_b) - np.maximum(min_a, min_b)
  inter = 0.0 if overlap.min() < 0 else float(np.prod(overlap))
  union = float(np.prod(max_a - min_a) + np.prod(max_b - min_b) - inter)
  return inter / union if union > 0 else 0.0


def _rz(angle: float) -> np.ndarray:
  c, s = math.cos(angle), math.sin(angle)
  return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def symmetric_iou(iou_fn: Callable[..., float], rot_pred, t_pred, size_pred, rot_gt, t_gt,
                  size_gt, steps: int, half_turn_invariant: bool = False) -> float:
  """max over k < steps of IoU(pred turned by 2 pi k / steps about its +Z, gt).

  `half_turn_invariant`: `iou_fn` depends on the boxes as solids (the exact IoU), not
  on their corner order (the legacy one does). A box turned half a turn about its own
  axis is the same solid, so for an even `steps` the turns k and k + steps / 2 give the
  same IoU and only the first half is computed (the same maximum up to rounding; the
  exact IoU of the 20 turns was ~40 % of the synthetic eval's time).
  """
  rot_pred = np.asarray(rot_pred, np.float64)
  if steps <= 1:
    return iou_fn(rot_pred, t_pred, size_pred, rot_gt, t_gt, size_gt)
  distinct = steps // 2 if half_turn_invariant and steps % 2 == 0 else steps
  return max(iou_fn(rot_pred @ _rz(2 * math.pi * k / steps), t_pred, size_pred, rot_gt, t_gt,
                    size_gt) for k in range(distinct))


def centre_distance(t_pred, t_gt, rot_gt, ground_plane: bool = False) -> float:
  """Distance of the box centres (metres); `ground_plane`: without the component along
  the GT box's up axis (`rot_gt[:, 2]`), as nuScenes measures ATE."""
  offset = np.asarray(t_pred, np.float64) - np.asarray(t_gt, np.float64)
  if ground_plane:
    up = np.asarray(rot_gt, np.float64)[:, 2]
    offset = offset - (offset @ up) * up
  return float(np.linalg.norm(offset))


def size_iou(size_a, size_b) -> float:
  """IoU of two boxes of these sizes with common centre and orientation."""
  a, b = np.asarray(size_a, np.float64), np.asarray(size_b, np.float64)
  inter = float(np.prod(np.minimum(a, b)))
  union = float(np.prod(a) + np.prod(b)) - inter
  return inter / union if union > 0 else 0.0


def yaw_error(rot_pred, rot_gt, period: float = 2 * math.pi) -> float:
  """|yaw difference| (radians) about the GT gravity axis, in [0, period / 2].

  The predicted +X axis is expressed in the GT object frame and its heading
  in the GT's XY plane is `atan2(y, x)`. When the predicted +X is (nearly)
  parallel to the GT gravity axis the yaw is undefined; the error is then a
  quarter of the period (pi/2, or pi/4 for 180-degree-symmetric classes; never 0).
  """
  x_in_gt = np.asarray(rot_gt, np.float64).T @ np.asarray(rot_pred, np.float64)[:, 0]
  if math.hypot(x_in_gt[0], x_in_gt[1]) < 1e-9:
    return math.pi / 2 if period > math.pi else period / 4
  yaw = abs(math.atan2(x_in_gt[1], x_in_gt[0]))  # [0, pi]
  yaw = math.fmod(yaw, period)
  return min(yaw, period - yaw)


def yaw_only_rotation(rot_pred, rot_gt) -> np.ndarray:
  """GT rotation turned about its +Z by the predicted yaw (signed).

  For protocols that score only the yaw component of the predicted
  orientation (the paper's nuScenes table: "mIoU and orientation error only
  use the predicted yaw"). When the predicted +X is (nearly) parallel to the
  GT gravity axis the yaw is undefined (`yaw_error`): the prediction is
  returned unchanged, so it is scored as predicted (never as the GT).
  """
  rot_gt = np.asarray(rot_gt, np.float64)
  rot_pred = np.asarray(rot_pred, np.float64)
  x_in_gt = rot_gt.T @ rot_pred[:, 0]
  if math.hypot(x_in_gt[0], x_in_gt[1]) < 1e-9:  # atan2(~0, ~0) would be an arbitrary 0.
    return rot_pred
  return rot_gt @ _rz(math.atan2(x_in_gt[1], x_in_gt[0]))


# -- Matching and AP ---------------------------------------------------------------


def greedy_match(iou: np.ndarray, scores: Sequence[float], threshold: float) -> np.ndarray:
  """Greedy one-to-one matching (NOCS / VOC style).

  Args:
    iou: `(P, G)` IoU of predictions vs GT (same category).
    scores: `(P,)` prediction scores.
    threshold: a match needs IoU strictly above it.

  Returns:
    `(P,)` int: matched GT index or -1. Predictions in decreasing score (ties
    in input order), each taking the unmatched GT of highest IoU.
  """
  iou = np.asarray(iou, np.float64)
  num_pred, num_gt = iou.shape
  match = -np.ones(num_pred, np.int64)
  taken = np.zeros(num_gt, bool)
  for i in np.argsort(-np.asarray(scores, np.float64), kind="stable"):
    candidates = np.nonzero(~taken & (iou[i] > threshold))[0]
    if candidates.size:
      j = candidates[np.argmax(iou[i, candidates])]
      match[i], taken[j] = j, True
  return match


def voc_ap(scores: Sequence[float], tps: Sequence[bool], num_gt: int) -> float | None:
  """VOC all-point AP (tied scores grouped); None when there is no GT."""
  if num_gt <= 0:
    return None
  scores = np.asarray(scores, np.float64).reshape(-1)
  tps = np.asarray(tps, bool).reshape(-1)
  if scores.size == 0:
    return 0.0
  order = np.argsort(-scores, kind="stable")
  scores, tps = scores[order], tps[order]
  ctp = np.cumsum(tps)
  cfp = np.cumsum(~tps)
  group_end = np.r_[scores[1:] != scores[:-1], True]
  ctp, cfp = ctp[group_end], cfp[group_end]
  recall = np.r_[0.0, ctp / num_gt, 1.0]
  precision = np.r_[0.0, ctp / (ctp + cfp), 0.0]
  precision = np.maximum.accumulate(precision[::-1])[::-1]
  steps = np.nonzero(recall[1:] != recall[:-1])[0] + 1
  return float(np.sum((recall[steps] - recall[steps - 1]) * precision[steps]))


@dataclasses.dataclass
class FrameMatches:
  """The pairing of one frame (indices into the GT / prediction lists).

  pairs: `(gt_index, pred_index)` used by error / accuracy / NOCS metrics
    (query pairs + detection matches at `MATCH_THRESHOLD`).
  pair_iou: exact (symmetry-maximised) IoU of each pair.
  ap_records: AP key -> `[(category, score, true_positive)]`, one per prediction.
  num_gt: category -> number of GT objects.
  """
  pairs: list[tuple[int, int]]
  pair_iou: list[float]
  ap_records: dict[str, list[tuple[str, float, bool]]]
  num_gt: dict[str, int]


def match_frame(gt_objects: Sequence, pred_objects: Sequence, symmetry: SymmetryTable,
                thresholds: dict[str, float] = AP_THRESHOLDS,
                symmetric_iou_steps: int = SYMMETRIC_IOU_STEPS) -> FrameMatches:
  """Pairs one frame's predictions with its GT objects (module docstring).

  Args:
    gt_objects: `ObjectAnnotation`s (canonical categories, unique ids).
    pred_objects: `ObjectAnnotation`s with `score` (None counts as 1.0). A
      prediction whose `object_id` is a GT id must have that GT's category.
    symmetry: which categories are Z-symmetric (IoU maximised about +Z).
    thresholds: AP thresholds by key suffix.
    symmetric_iou_steps: rotations tried for Z-symmetric categories.
  """
  iou_fns = {"ap3d": geometry.iou_3d, "ap3d_legacy": legacy_iou_3d}

  def iou(kind, p, g):
    fn = iou_fns[kind]
    args = (p.rotation, p.translation, p.size, g.rotation, g.translation, g.size)
    if symmetric_iou_steps > 1 and symmetry.is_z_symmetric(g.category):
      return symmetric_iou(fn, *args, steps=symmetric_iou_steps,
                           half_turn_invariant=fn is geometry.iou_3d)
    return fn(*args)

  scores = [1.0 if p.score is None else float(p.score) for p in pred_objects]
  num_gt: dict[str, int] = {}
  for g in gt_objects:
    num_gt[g.category] = num_gt.get(g.category, 0) + 1
  gt_by_id = {g.object_id: i for i, g in enumerate(gt_objects)}
  records = {key: [] for key in ap_keys(thresholds)}
  pairs, pair_iou = [], []
  paired_gt = set()
  detection: dict[str, list[int]] = {}
  for pi, p in enumerate(pred_objects):
    gi = gt_by_id.get(p.object_id)
    if gi is None:
      detection.setdefault(p.category, []).append(pi)
      continue
    g = gt_objects[gi]
    paired_gt.add(gi)
    pairs.append((gi, pi))
    for kind in IOU_KINDS:
      value = iou(kind, p, g)
      if kind == "ap3d":
        pair_iou.append(value)
      for name, tau in thresholds.items():
        records[f"{kind}@{name}"].append((g.category, scores[pi], value > tau))
  for category, pred_idx in sorted(detection.items()):
    gt_idx = [i for i, g in enumerate(gt_objects)
              if g.category == category and i not in paired_gt]
    det_scores = [scores[i] for i in pred_idx]
    for kind in IOU_KINDS:
      matrix = np.zeros((len(pred_idx), len(gt_idx)))
      for a, pi in enumerate(pred_idx):
        for b, gi in enumerate(gt_idx):
          matrix[a, b] = iou(kind, pred_objects[pi], gt_objects[gi])
      taus = dict(thresholds)
      if kind == "ap3d":
        taus["_match"] = MATCH_THRESHOLD
      for name, tau in taus.items():
        match = greedy_match(matrix, det_scores, tau)
        if name == "_match":
          for a, b in enumerate(match):
            if b >= 0:
              pairs.append((gt_idx[b], pred_idx[a]))
              pair_iou.append(float(matrix[a, b]))
          continue
        for a, b in enumerate(match):
          records[f"{kind}@{name}"].append((category, det_scores[a], bool(b >= 0)))
  return FrameMatches(pairs, pair_iou, records, num_gt)


# -- nuScenes true-positive errors ------------------------------------------------


def nuscenes_yaw_period(category: str) -> float:
  """nuscenes-devkit's yaw period: pi for `barrier`, 2 pi otherwise."""
  return math.pi if categories_lib.normalize_name(category) == "barrier" else 2 * math.pi


def nuscenes_has_orientation(category: str) -> bool:
  """False for `traffic cone`, whose orientation error nuscenes-devkit does not compute."""
  return categories_lib.normalize_name(category) != "traffic cone"


def nuscenes_match_frame(gt_objects: Sequence, pred_objects: Sequence,
                         dist_th: float = NUSCENES_DIST_TH_TP
                         ) -> list[tuple[str, float, tuple[float, float, float] | None]]:
  """nuscenes-devkit's `accumulate` matching on one frame (module docstring).

  Args:
    gt_objects: `ObjectAnnotation`s.
    pred_objects: `ObjectAnnotation`s (`score` None counts as 1.0).
    dist_th: a match needs a ground-plane centre distance strictly below it.

  Returns:
    Per prediction, in input order: `(category, score, errors)`, `errors` the
    `(ATE, 1 - scale IoU, yaw error)` of its match, or None when unmatched.
  """
  scores = [1.0 if p.score is None else float(p.score) for p in pred_objects]
  out: list = [None] * len(pred_objects)
  by_category: dict[str, list[int]] = {}
  for i, p in enumerate(pred_objects):
    by_category.setdefault(p.category, []).append(i)
  for category, pred_idx in by_category.items():
    gt_idx = [j for j, g in enumerate(gt_objects) if g.category == category]
    taken = set()
    # The devkit's `sorted((score, index))[::-1]`: decreasing score, then decreasing index.
    for i in sorted(pred_idx, key=lambda i: (scores[i], i), reverse=True):
      p = pred_objects[i]
      best, best_dist = None, math.inf
      for j in gt_idx:
        if j not in taken:
          g = gt_objects[j]
          dist = centre_distance(p.translation, g.translation, g.rotation, ground_plane=True)
          if dist < best_dist:
            best, best_dist = j, dist
      errors = None
      if best_dist < dist_th:
        taken.add(best)
        g = gt_objects[best]
        errors = (best_dist, 1.0 - size_iou(p.size, g.size),
                  yaw_error(p.rotation, g.rotation, nuscenes_yaw_period(category)))
      out[i] = (category, scores[i], errors)
  return out


def _cummean(x: np.ndarray) -> np.ndarray:
  """nuscenes-devkit's `cummean` (`nuscenes/eval/common/utils.py`): NaN-aware; all NaN -> 1."""
  if np.isnan(x).all():
    return np.ones(len(x))
  sums = np.nancumsum(x.astype(float))
  counts = np.cumsum(~np.isnan(x))
  return np.divide(sums, counts, out=np.zeros_like(sums), where=counts != 0)


def nuscenes_tp_errors(scores: Sequence[float], errors: Sequence, num_gt: int,
                       min_recall: float = NUSCENES_MIN_RECALL) -> np.ndarray | None:
  """One class's true-positive errors as nuscenes-devkit's `accumulate` + `calc_tp`.

  Args:
    scores: `(P,)` every prediction's score, in accumulation order (the devkit's
      list order: it breaks score ties by taking the later prediction first).
    errors: `(P, K)` the errors of each prediction's match; a row of NaN (or
      None) for an unmatched prediction (`(0, K)` when P = 0).
    num_gt: the class's GT boxes.
    min_recall: recall points at or below it are left out.

  Returns:
    `(K,)` errors; all 1 when the recall never passes `min_recall` (no match
    included); None without GT.
  """
  if num_gt <= 0:
    return None
  scores = np.asarray(scores, np.float64).reshape(-1)
  num = scores.size
  errors = np.asarray(errors, np.float64)
  if errors.ndim != 2:
    errors = errors.reshape(num, -1) if num else errors.reshape(0, 1)
  matched = ~np.isnan(errors).all(axis=1)
  if not matched.any():
    return np.ones(errors.shape[1])  # DetectionMetricData.no_predictions() -> calc_tp 1.
  order = np.lexsort((np.arange(num), scores))[::-1]
  scores, matched, errors = scores[order], matched[order], errors[order]
  recall = np.cumsum(matched).astype(float) / float(num_gt)
  recall_points = np.linspace(0, 1, NUSCENES_RECALL_POINTS)
  conf = np.interp(recall_points, recall, scores, right=0)
  match_conf = scores[matched]
  first = round(100 * min_recall) + 1  # calc_tp: the error at min_recall excluded.
  nonzero = np.nonzero(conf)[0]  # DetectionMetricData.max_recall_ind.
  last = nonzero[-1] if len(nonzero) else 0
  if last < first:
    return np.ones(errors.shape[1])
  out = np.empty(errors.shape[1])
  for k in range(errors.shape[1]):
    curve = np.interp(conf[::-1], match_conf[::-1], _cummean(errors[matched, k])[::-1])[::-1]
    out[k] = float(np.mean(curve[first:last + 1]))
  return out


# -- Accumulator ------------------------------------------------------------------


@dataclasses.dataclass
class BoxAccumulator:
  """Mergeable box-metric state.

  sums: per-category sums/counts of the per-pair error metrics and `num_gt`.
  ap_records: AP key -> category -> list of `(score, true_positive)`.
  tp_records: category -> list of `(score, errors)` per prediction, `errors`
    its nuScenes match's `(ATE, 1 - scale IoU, yaw error)` or None (filled
    with `nuscenes_tp` only).
  The lists are merged by concatenation (self first) and are the only state
  that grows with the data; the nuScenes errors depend on their order only
  through predictions of equal score.
  """
  sums: CategorySums = dataclasses.field(default_factory=CategorySums)
  ap_records: dict[str, dict[str, list[tuple[float, bool]]]] = dataclasses.field(
      default_factory=dict)
  tp_records: dict[str, list[tuple[float, tuple[float, float, float] | None]]] = (
      dataclasses.field(default_factory=dict))

  def add_frame(self, gt_objects: Sequence, pred_objects: Sequence, matches: FrameMatches,
                symmetry: SymmetryTable, ate_ground_plane: bool = False,
                nuscenes_tp: bool = False) -> None:
    for category, n in matches.num_gt.items():
      self.sums.add("num_gt", category, 0.0, n)
    for key, recs in matches.ap_records.items():
      per_cat = self.ap_records.setdefault(key, {})
      for category, score, tp in recs:
        per_cat.setdefault(category, []).append((float(score), bool(tp)))
    for (gi, pi), value in zip(matches.pairs, matches.pair_iou):
      g, p = gt_objects[gi], pred_objects[pi]
      c = g.category
      self.sums.add("iou3d_mean", c, value)
      self.sums.add("mATE_all_pairs", c, centre_distance(
          p.translation, g.translation, g.rotation, ground_plane=ate_ground_plane))
      self.sums.add("mATE_3d", c, centre_distance(p.translation, g.translation, g.rotation))
      self.sums.add("mASE_all_pairs", c, 1.0 - size_iou(p.size, g.size))
      if not symmetry.is_z_symmetric(c):
        period = math.pi if symmetry.is_z180_symmetric(c) else 2 * math.pi
        self.sums.add("mAOE_all_pairs", c, yaw_error(p.rotation, g.rotation, period))
    if nuscenes_tp:
      for category, score, errors in nuscenes_match_frame(gt_objects, pred_objects):
        self.tp_records.setdefault(category, []).append(
            (score, None if errors is None else tuple(float(e) for e in errors)))

  def _extend(self, other: "BoxAccumulator") -> None:
    for key, cats in other.ap_records.items():
      dest = self.ap_records.setdefault(key, {})
      for category, recs in cats.items():
        dest.setdefault(category, []).extend(recs)
    for category, recs in other.tp_records.items():
      self.tp_records.setdefault(category, []).extend(recs)

  def merge(self, other: "BoxAccumulator") -> "BoxAccumulator":
    out = BoxAccumulator(self.sums.merge(other.sums), {}, {})
    out._extend(self)  # pylint: disable=protected-access
    out._extend(other)  # pylint: disable=protected-access
    return out

  def update(self, other: "BoxAccumulator") -> None:
    self.sums.update(other.sums)
    self._extend(other)

  def category_tp_errors(self) -> dict[str, dict[str, float]]:
    """Per category with GT: nuScenes' `mATE`, `mASE`, `mAOE` (not for `traffic cone`)."""
    out = {}
    for category, n in self.sums.counts.get("num_gt", {}).items():
      recs = self.tp_records.get(category, [])
      errors = np.full((len(recs), 3), np.nan)
      for i, (_, e) in enumerate(recs):
        if e is not None:
          errors[i] = e
      values = nuscenes_tp_errors([s for s, _ in recs], errors, int(n))
      if values is None:
        continue
      row = {"mATE": float(values[0]), "mASE": float(values[1])}
      if nuscenes_has_orientation(category):
        row["mAOE"] = float(values[2])
      out[category] = row
    return out

  def category_ap(self, key: str) -> dict[str, float]:
    """Per-category AP of `key` for categories with GT."""
    out = {}
    num_gt = self.sums.counts.get("num_gt", {})
    recs = self.ap_records.get(key, {})
    for category, n in num_gt.items():
      r = recs.get(category, [])
      ap = voc_ap([s for s, _ in r], [t for _, t in r], n)
      if ap is not None:
        out[category] = ap
    return out

  def finalize(self, categories: Iterable[str] | None = None,
               thresholds: dict[str, float] = AP_THRESHOLDS, nuscenes_tp: bool = False) -> dict:
    """AP and error metrics (means of per-category values) + `per_category`.

    `mATE`, `mASE`, `mAOE`: nuScenes' true-positive errors with `nuscenes_tp`, else the
    per-pair means (module docstring).
    """
    cats = None if categories is None else set(categories)

    def keep(c):
      return cats is None or c in cats

    out, per = {}, {}
    for key in ap_keys(thresholds):
      aps = {c: v for c, v in self.category_ap(key).items() if keep(c)}
      out[key] = math.fsum(aps.values()) / len(aps) if aps else None
      for c, v in aps.items():
        per.setdefault(c, {})[key] = v
    for key in ERROR_METRICS:
      out[key] = self.sums.mean_of_means(key, cats)
      for c, v in self.sums.category_means(key).items():
        if keep(c):
          per.setdefault(c, {})[key] = v
    if nuscenes_tp:
      tp = {c: row for c, row in self.category_tp_errors().items() if keep(c)}
      for key in TP_METRICS:
        values = [row[key] for row in tp.values() if key in row]
        out[key] = math.fsum(values) / len(values) if values else None
      for c, row in tp.items():
        per.setdefault(c, {}).update(row)
    else:
      for key, source in TP_METRICS.items():
        out[key] = out[source]
        for row in per.values():
          if source in row:
            row[key] = row[source]
    num_gt = self.sums.counts.get("num_gt", {})
    num_pred = {}
    for c, recs in self.ap_records.get(ap_keys(thresholds)[0], {}).items():
      num_pred[c] = len(recs)
    for c in set(num_gt) | set(num_pred):
      if keep(c):
        row = per.setdefault(c, {})
        row["num_gt"] = num_gt.get(c, 0)
        row["num_pred"] = num_pred.get(c, 0)
        row["num_pairs"] = self.sums.count("iou3d_mean", c)
    out["per_category"] = per
    return out
