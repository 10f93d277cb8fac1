"""Frame-level evaluation: validation, pairing, and the combined accumulator.

This is the entry point both the standalone benchmark (`nocsformer_jax.benchmark`,
over release-format folders) and the training eval loop (in-memory numpy
predictions) call:

    acc = evaluator.MetricsAccumulator(config)
    for each frame:
      acc.add_frame(gt_objects, pred_objects, gt_maps, pred_maps, frame_name=...)
    metrics = acc.finalize()            # SPEC §5 keys + "per_category"

Across hosts, each host fills its own accumulator; `merge(a, b)` (or
`MetricsAccumulator.from_state_dict(config, state)` after a gather of
`state_dict()`) combines them exactly from sums and counts (AP keeps one
`(score, true_positive)` per prediction, nuScenes' true-positive errors one
`(score, errors)`, merged by concatenation).
"""

import dataclasses
import math
from typing import Iterable, Sequence

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data import categories as categories_lib
from nocsformer_jax.data.release import ObjectAnnotation, ReleaseError
from nocsformer_jax.evaluation import box_metrics
from nocsformer_jax.evaluation import nocs_metrics
from nocsformer_jax.evaluation import omni3d as omni3d_lib
from nocsformer_jax.evaluation import orientation_metrics
from nocsformer_jax.evaluation.sums import CategorySums
from nocsformer_jax.evaluation.symmetry import SymmetryTable


@dataclasses.dataclass(frozen=True)
class EvalConfig:
  """What to compute.

  symmetry: the symmetric-category table (default: the vocabulary's marks).
  categories: classes averaged over (a protocol's class list); None = every
    category that has data. Per-category values are reported for these only.
  ap_thresholds: AP key suffix -> IoU threshold (strictly above).
  symmetric_iou_steps: rotations about +Z tried for Z-symmetric categories
    when computing 3D IoU (NOCS-Real275 protocol); 0 or 1 disables.
  symmetric_nocs_steps: turns about +Z of a Z-symmetric category tried by
    `nocs_mae_sym` / `nocs_psnr_sym` (nocs_metrics); 0 or 1 scores them as labelled.
  yaw_only: score query-mode predictions with the GT rotation turned by the
    predicted yaw (IoU and errors see only the yaw component).
  evaluate_nocs: compute the NOCS/mask metrics when maps are given.
  mask_iou_excluded: classes without GT mask annotations (their instance maps hold
    other pixels, e.g. projected LiDAR): no `mask_iou` for them, NOCS metrics still.
  ate_ground_plane: `mATE_all_pairs` on the ground plane (the nuScenes protocol),
    else in 3D; `mATE_3d` is the 3D distance either way.
  nuscenes_tp: `mATE`, `mASE`, `mAOE` are nuScenes' true-positive errors as
    nuscenes-devkit computes them (2 m centre-distance matching, cumulative means
    over recall above 0.1; `box_metrics`), else the per-pair means (`*_all_pairs`).
  omni3d: also Omni3D's AP3D (`evaluation.omni3d`, the `omni3d` key); frames then need
    their subset, split and camera.
  """
  symmetry: SymmetryTable = dataclasses.field(default_factory=SymmetryTable.from_vocabulary)
  categories: tuple[str, ...] | None = None
  ap_thresholds: tuple[tuple[str, float], ...] = tuple(box_metrics.AP_THRESHOLDS.items())
  symmetric_iou_steps: int = box_metrics.SYMMETRIC_IOU_STEPS
  symmetric_nocs_steps: int = nocs_metrics.SYMMETRIC_NOCS_STEPS
  yaw_only: bool = False
  evaluate_nocs: bool = True
  mask_iou_excluded: tuple[str, ...] = ()
  ate_ground_plane: bool = False
  nuscenes_tp: bool = False
  omni3d: bool = False

  @property
  def thresholds(self) -> dict[str, float]:
    return dict(self.ap_thresholds)

  def category_set(self) -> set[str] | None:
    if self.categories is None:
      return None
    return _canonical_names(self.categories)

  def mask_iou_excluded_set(self) -> frozenset[str]:
    return frozenset(_canonical_names(self.mask_iou_excluded))


def _canonical_names(names) -> set[str]:
  return {categories_lib.category_name(c) for c in names}


@dataclasses.dataclass
class FrameMaps:
  """One frame's maps at NOCS resolution.

  nocs: `(h, w, 3)` float in [0, 1] (None: mask metrics only).
  valid: `(h, w)` bool NOCS-valid (GT; ignored for predictions).
  instances: `(h, w)` uint16 object ids (0 background, 65535 unknown; for
    predictions the ids of the predicted objects).
  has_masks: whether the GT masks are annotations (mask IoU is only computed
    for frames with GT masks).
  no_mask_ids: GT object ids whose instance pixels are not a mask annotation
    (`has_mask` false: point-like, e.g. projected LiDAR, or absent;
    `data.validation.object_mask_fill`): no mask IoU for them, the frame's other
    objects are scored; their NOCS metrics still use those pixels.
  """
  nocs: np.ndarray | None
  valid: np.ndarray | None
  instances: np.ndarray
  has_masks: bool = True
  no_mask_ids: frozenset[int] = frozenset()

  @property
  def shape(self) -> tuple[int, int]:
    return tuple(np.shape(self.instances)[:2])


def validate_objects(objects: Sequence[ObjectAnnotation], frame_name: str, *,
                     predictions: bool, require_score: bool = False) -> list[ObjectAnnotation]:
  """Checked copies with the stored category names (`categories.category_name`: the
  table's spelling, or any other name normalised).

  Raises:
    ReleaseError: naming the frame and object: an empty category, invalid
      rotation (`geometry.rotation_error`), non-finite translation, size not
      finite and positive (non-negative for predictions: a zero extent scores as a
      zero-volume box), duplicate object_id, missing / non-finite score.
  """
  what = "prediction" if predictions else "ground truth"
  seen = set()
  out = []
  for obj in objects:
    where = f"frame {frame_name!r}: {what} object {obj.object_id}"
    if obj.object_id in seen:
      raise ReleaseError(f"{where}: duplicate object_id")
    seen.add(obj.object_id)
    if not categories_lib.category_name(obj.category):
      raise ReleaseError(f"{where}: empty category {obj.category!r}")
    err = geometry.rotation_error(obj.rotation)
    if err is not None:
      raise ReleaseError(f"{where}: invalid rotation: {err}")
    t = np.asarray(obj.translation, np.float64)
    s = np.asarray(obj.size, np.float64)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
      raise ReleaseError(f"{where}: translation {t.tolist()} is not 3 finite numbers")
    # A zero extent is a (poor) prediction, scored as a zero-volume box (3D IoU 0, SPEC
    # `iou_3d`); in the ground truth it is an annotation error.
    positive = np.all(s >= 0) if predictions else np.all(s > 0)
    if s.shape != (3,) or not np.all(np.isfinite(s)) or not positive:
      raise ReleaseError(f"{where}: size {s.tolist()} is not 3 finite "
                         f"{'non-negative' if predictions else 'positive'} numbers")
    score = obj.score
    if predictions:
      if score is None and require_score:
        raise ReleaseError(f"{where}: lacks a score")
      if score is not None and not math.isfinite(score):
        raise ReleaseError(f"{where}: score {score!r} is not finite")
    out.append(dataclasses.replace(
        obj, category=categories_lib.category_name(obj.category),
        rotation=np.asarray(obj.rotation, np.float64), translation=t, size=s,
        score=(1.0 if score is None else float(score)) if predictions else score))
  return out


def _check_query_categories(gt, pred, frame_name):
  gt_cat = {g.object_id: g.category for g in gt}
  for p in pred:
    if p.object_id in gt_cat and gt_cat[p.object_id] != p.category:
      raise ReleaseError(
          f"frame {frame_name!r}: prediction object {p.object_id} has category {p.category!r} "
          f"but the GT object with that id is {gt_cat[p.object_id]!r}")


def _check_maps(gt_maps: FrameMaps, pred_maps: FrameMaps, frame_name: str) -> None:
  for name, maps in (("ground truth", gt_maps), ("prediction", pred_maps)):
    shape = maps.shape
    if maps.nocs is not None and tuple(np.shape(maps.nocs)) != shape + (3,):
      raise ReleaseError(f"frame {frame_name!r}: {name} NOCS map has shape "
                         f"{tuple(np.shape(maps.nocs))}, instances map {shape}")
  if gt_maps.shape != pred_maps.shape:
    raise ReleaseError(f"frame {frame_name!r}: prediction maps are {pred_maps.shape} "
                       f"but ground-truth maps are {gt_maps.shape} (h, w)")


@dataclasses.dataclass
class MetricsAccumulator:
  """All metric families of a run; mergeable (`merge`) and serialisable."""
  config: EvalConfig = dataclasses.field(default_factory=EvalConfig)
  nocs: nocs_metrics.NocsAccumulator = dataclasses.field(
      default_factory=nocs_metrics.NocsAccumulator)
  boxes: box_metrics.BoxAccumulator = dataclasses.field(
      default_factory=box_metrics.BoxAccumulator)
  orientation: orientation_metrics.OrientationAccumulator = dataclasses.field(
      default_factory=orientation_metrics.OrientationAccumulator)
  num_frames: int = 0
  omni3d: omni3d_lib.Omni3DAccumulator = dataclasses.field(
      default_factory=omni3d_lib.Omni3DAccumulator)

  def add_frame(self, gt_objects: Sequence[ObjectAnnotation],
                pred_objects: Sequence[ObjectAnnotation],
                gt_maps: FrameMaps | None = None, pred_maps: FrameMaps | None = None, *,
                frame_name: str = "", require_score: bool = False, subset: str = "",
                split: str = "test", camera: omni3d_lib.Camera | None = None
                ) -> box_metrics.FrameMatches:
    """Scores one frame (objects and, optionally, its maps).

    Args:
      gt_objects: the frame's GT objects.
      pred_objects: the predictions (`score` None counts as 1.0 unless
        `require_score`). Query mode: the same `object_id` as its GT object.
      gt_maps, pred_maps: the frame's maps (both or neither); predicted
        instance ids are prediction object ids.
      frame_name: names the frame in errors (omninocs_name).
      require_score: raise on predictions without a score.
      subset, split, camera: the frame's release subset and split and its camera (the
        full-resolution intrinsics and image size); needed with `config.omni3d` only.

    Returns:
      The frame's pairing (`box_metrics.FrameMatches`).

    Raises:
      ReleaseError: invalid objects or mismatched maps, naming the frame.
    """
    config = self.config
    gt = validate_objects(gt_objects, frame_name, predictions=False)
    pred = validate_objects(pred_objects, frame_name, predictions=True,
                            require_score=require_score)
    _check_query_categories(gt, pred, frame_name)
    if config.omni3d:
      if camera is None:
        raise ReleaseError(f"frame {frame_name!r}: the Omni3D metrics need the frame's camera")
      self.omni3d.add_frame(subset, split, gt, pred, camera)  # The boxes as predicted.
    if config.yaw_only:
      gt_by_id = {g.object_id: g for g in gt}
      pred = [dataclasses.replace(p, rotation=box_metrics.yaw_only_rotation(
          p.rotation, gt_by_id[p.object_id].rotation)) if p.object_id in gt_by_id else p
              for p in pred]
    matches = box_metrics.match_frame(gt, pred, config.symmetry, config.thresholds,
                                      config.symmetric_iou_steps)
    self.boxes.add_frame(gt, pred, matches, config.symmetry, config.ate_ground_plane,
                         config.nuscenes_tp)
    self.orientation.add_frame(gt, pred, matches.pairs, config.symmetry)
    if (gt_maps is None) != (pred_maps is None):
      raise ReleaseError(f"frame {frame_name!r}: maps given for only one of ground truth and "
                         "prediction")
    if config.evaluate_nocs and gt_maps is not None:
      _check_maps(gt_maps, pred_maps, frame_name)
      if gt_maps.nocs is None or gt_maps.valid is None:
        raise ReleaseError(f"frame {frame_name!r}: ground-truth maps lack NOCS / valid")
      paired = {gi: pred[pi].object_id for gi, pi in matches.pairs}
      self.nocs.add_frame(
          gt_maps.nocs, gt_maps.valid, gt_maps.instances, pred_maps.nocs, pred_maps.instances,
          [(g.object_id, paired.get(gi), g.category) for gi, g in enumerate(gt)],
          has_gt_mask=gt_maps.has_masks, no_mask_categories=config.mask_iou_excluded_set(),
          no_mask_ids=gt_maps.no_mask_ids,
          symmetry=config.symmetry, symmetric_steps=config.symmetric_nocs_steps)
    self.num_frames += 1
    return matches

  def merge(self, other: "MetricsAccumulator") -> "MetricsAccumulator":
    """A new accumulator holding both (configs must be equal)."""
    if other.config != self.config:
      raise ValueError("cannot merge accumulators built with different EvalConfigs")
    return MetricsAccumulator(self.config, self.nocs.merge(other.nocs),
                              self.boxes.merge(other.boxes),
                              self.orientation.merge(other.orientation),
                              self.num_frames + other.num_frames,
                              self.omni3d.merge(other.omni3d))

  def update(self, other: "MetricsAccumulator") -> None:
    """In-place merge."""
    if other.config != self.config:
      raise ValueError("cannot merge accumulators built with different EvalConfigs")
    self.nocs.update(other.nocs)
    self.boxes.update(other.boxes)
    self.orientation.update(other.orientation)
    self.num_frames += other.num_frames
    self.omni3d.update(other.omni3d)

  def state_dict(self) -> dict:
    """Plain-Python state (for a host gather); see `from_state_dict`."""
    return {
        "num_frames": self.num_frames,
        "nocs": self.nocs.sums.state_dict(),
        "boxes": self.boxes.sums.state_dict(),
        "orientation": self.orientation.sums.state_dict(),
        "ap_records": {k: {c: [[float(s), bool(t)] for s, t in r] for c, r in v.items()}
                       for k, v in self.boxes.ap_records.items()},
        "tp_records": {c: [[float(s), None if e is None else list(e)] for s, e in r]
                       for c, r in self.boxes.tp_records.items()},
        "omni3d": self.omni3d.state_dict(),
    }

  @classmethod
  def from_state_dict(cls, config: EvalConfig, state: dict) -> "MetricsAccumulator":
    acc = cls(config)
    acc.num_frames = int(state["num_frames"])
    acc.nocs.sums = CategorySums.from_state_dict(state["nocs"])
    acc.boxes.sums = CategorySums.from_state_dict(state["boxes"])
    acc.orientation.sums = CategorySums.from_state_dict(state["orientation"])
    acc.boxes.ap_records = {k: {c: [(float(s), bool(t)) for s, t in r] for c, r in v.items()}
                            for k, v in state["ap_records"].items()}
    acc.boxes.tp_records = {c: [(float(s), None if e is None else tuple(float(x) for x in e))
                                for s, e in r]
                            for c, r in state.get("tp_records", {}).items()}
    if "omni3d" in state:
      acc.omni3d = omni3d_lib.Omni3DAccumulator.from_state_dict(state["omni3d"])
    return acc

  def finalize(self) -> dict:
    """`metrics.json` content: SPEC §5 keys at top level plus `per_category`.

    Metrics without data are None. Counts: `num_frames`, `num_gt`,
    `num_pred`, `num_pairs` (all over the evaluated categories). With
    `config.omni3d`, `omni3d`: Omni3D's AP3D (`Omni3DAccumulator.finalize`).
    """
    cats = self.config.category_set()
    parts = (self.nocs.finalize(cats),
             self.boxes.finalize(cats, self.config.thresholds, self.config.nuscenes_tp),
             self.orientation.finalize(cats))
    out, per = {}, {}
    for part in parts:
      for key, value in part.items():
        if key == "per_category":
          for c, row in value.items():
            per.setdefault(c, {}).update(row)
        else:
          out[key] = value
    rows = [per[c] for c in per]
    out["num_frames"] = self.num_frames
    out["num_gt"] = int(sum(r.get("num_gt", 0) for r in rows))
    out["num_pred"] = int(sum(r.get("num_pred", 0) for r in rows))
    out["num_pairs"] = int(sum(r.get("num_pairs", 0) for r in rows))
    out["per_category"] = {c: per[c] for c in sorted(per)}
    if self.config.omni3d:
      out["omni3d"] = self.omni3d.finalize()
    return out


def evaluate_frame(gt_objects: Sequence[ObjectAnnotation],
                   pred_objects: Sequence[ObjectAnnotation],
                   gt_maps: FrameMaps | None = None, pred_maps: FrameMaps | None = None,
                   config: EvalConfig | None = None, *, frame_name: str = "",
                   require_score: bool = False) -> MetricsAccumulator:
  """A one-frame accumulator (merge it into a running one with `merge`/`update`)."""
  acc = MetricsAccumulator(config if config is not None else EvalConfig())
  acc.add_frame(gt_objects, pred_objects, gt_maps, pred_maps, frame_name=frame_name,
                require_score=require_score)
  return acc


def merge(a: MetricsAccumulator, b: MetricsAccumulator) -> MetricsAccumulator:
  """`a.merge(b)`: exact combination of two (host / shard) accumulators."""
  return a.merge(b)


def merge_all(accumulators: Iterable[MetricsAccumulator]) -> MetricsAccumulator:
  accumulators = list(accumulators)
  if not accumulators:
    raise ValueError("merge_all needs at least one accumulator")
  out = MetricsAccumulator(accumulators[0].config)
  for acc in accumulators:
    out.update(acc)
  return out
