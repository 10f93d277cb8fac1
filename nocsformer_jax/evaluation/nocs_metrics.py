"""NOCS map and instance mask metrics (SPEC §5; paper §5.1).

Per instance, over `M = GT mask & predicted mask & GT NOCS valid`, minus
unknown pixels (instance id 65535):

  * `nocs_mae`  = mean over M and the 3 channels of |p - g|;
  * `nocs_psnr` = 10 log10(1 / MSE) over the same pixels and channels (peak
    1.0, MSE floored at 1e-10, so a perfect prediction scores 100 dB);
  * `mask_iou`  = |P & G| / |P | G| of the predicted and GT masks with unknown
    pixels excluded, only for objects that have a GT mask;
  * `nocs_mae_sym`, `nocs_psnr_sym`: the same errors, each minimised over the turns
    about +Z that map the object's category onto itself (`SymmetryTable.turns`:
    the half turn for "z180", `EvalConfig.symmetric_nocs_steps` steps for "z"),
    the GT turned (`geometry.turn_nocs`). A symmetric object's label is one of
    several equivalent ones; these score the prediction against the closest. For
    an asymmetric category they equal `nocs_mae` / `nocs_psnr`.

An instance with empty M is counted in `skipped` and left out of mae/psnr
(its mask IoU still counts: mask IoU is what penalises missing or
under-segmented predictions). Values are averaged over the instances of a
category, then over categories (`NocsAccumulator.finalize`).
"""

import dataclasses
from typing import Collection, Iterable

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data.release import UNKNOWN_ID
from nocsformer_jax.evaluation.sums import CategorySums
from nocsformer_jax.evaluation.symmetry import SymmetryTable

MSE_FLOOR = 1e-10
PSNR_PEAK = 1.0
# Turns of a "z" class the `_sym` errors try: 10 degree steps (at most 5 degrees off).
SYMMETRIC_NOCS_STEPS = 36
METRICS = ("nocs_mae", "nocs_psnr", "mask_iou", "nocs_mae_sym", "nocs_psnr_sym")


@dataclasses.dataclass(frozen=True)
class InstanceNocsResult:
  """Per-instance values; None where not defined."""
  num_pixels: int  # |M|
  mae: float | None
  mse: float | None
  psnr: float | None
  mask_iou: float | None
  mae_sym: float | None = None  # Minimum over the category's symmetry turns.
  psnr_sym: float | None = None


def psnr_from_mse(mse: float) -> float:
  """`10 log10(peak^2 / max(mse, 1e-10))`."""
  return float(10.0 * np.log10(PSNR_PEAK ** 2 / max(float(mse), MSE_FLOOR)))


def instance_nocs_metrics(gt_nocs: np.ndarray, gt_valid: np.ndarray, gt_mask: np.ndarray,
                          pred_nocs: np.ndarray | None, pred_mask: np.ndarray,
                          known: np.ndarray | None = None,
                          has_gt_mask: bool = True,
                          turns: np.ndarray | None = None) -> InstanceNocsResult:
  """Metrics of one instance.

  Args:
    gt_nocs: `(h, w, 3)` GT NOCS in [0, 1].
    gt_valid: `(h, w)` bool, GT NOCS valid.
    gt_mask: `(h, w)` bool, GT instance mask of this object.
    pred_nocs: `(h, w, 3)` predicted NOCS (None: only the mask IoU).
    pred_mask: `(h, w)` bool, predicted mask of this object.
    known: `(h, w)` bool, False on unknown pixels (default: all known).
    has_gt_mask: False when the frame/object has no GT mask annotation: no
      mask IoU (the NOCS metrics still use `gt_mask`, e.g. LiDAR points).
    turns: `(K, 3, 3)` symmetry turns of the category, the identity first (None:
      the identity alone); the `_sym` errors are the minima over them.

  Returns:
    `InstanceNocsResult`; `mae`/`mse`/`psnr` are None when M is empty.
  """
  gt_mask = np.asarray(gt_mask, bool)
  pred_mask = np.asarray(pred_mask, bool)
  if known is None:
    known = np.ones_like(gt_mask)
  known = np.asarray(known, bool)
  g, p = gt_mask & known, pred_mask & known
  iou = None
  if has_gt_mask and g.any():
    iou = float(np.count_nonzero(g & p)) / float(np.count_nonzero(g | p))
  mae = mse = psnr = None
  n = 0
  if pred_nocs is not None:
    m = g & p & np.asarray(gt_valid, bool)
    n = int(np.count_nonzero(m))
    if n:
      diff = np.asarray(pred_nocs, np.float64)[m] - np.asarray(gt_nocs, np.float64)[m]
      mae = float(np.abs(diff).mean())
      mse = float(np.square(diff).mean())
      psnr = psnr_from_mse(mse)
      mae_sym, mse_sym = mae, mse
      if turns is not None and len(turns) > 1:  # Turn 0 is the label: `diff` itself.
        gt_turned = geometry.turn_nocs(np.asarray(gt_nocs, np.float64)[m][None],
                                       np.asarray(turns[1:], np.float64)[:, None])
        other = np.asarray(pred_nocs, np.float64)[m][None] - gt_turned  # (K - 1, n, 3)
        mae_sym = min(mae, float(np.abs(other).mean(axis=(1, 2)).min()))
        mse_sym = min(mse, float(np.square(other).mean(axis=(1, 2)).min()))
      return InstanceNocsResult(n, mae, mse, psnr, iou, mae_sym, psnr_from_mse(mse_sym))
  return InstanceNocsResult(n, mae, mse, psnr, iou)


@dataclasses.dataclass
class NocsAccumulator:
  """Per-category sums of instance mae/psnr/mask IoU and the skipped counts."""
  sums: CategorySums = dataclasses.field(default_factory=CategorySums)

  def add(self, category: str, result: InstanceNocsResult, evaluate_nocs: bool = True) -> None:
    if evaluate_nocs:
      if result.mae is None:
        self.sums.add("skipped", category, 0.0, 1)
      else:
        self.sums.add("nocs_mae", category, result.mae)
        self.sums.add("nocs_psnr", category, result.psnr)
        # A result without the symmetric minima was computed without turns: the label's.
        self.sums.add("nocs_mae_sym", category,
                      result.mae if result.mae_sym is None else result.mae_sym)
        self.sums.add("nocs_psnr_sym", category,
                      result.psnr if result.psnr_sym is None else result.psnr_sym)
    if result.mask_iou is not None:
      self.sums.add("mask_iou", category, result.mask_iou)

  def add_frame(self, gt_nocs: np.ndarray, gt_valid: np.ndarray, gt_instances: np.ndarray,
                pred_nocs: np.ndarray | None, pred_instances: np.ndarray,
                pairs: Iterable[tuple[int, int | None, str]], has_gt_mask: bool = True,
                no_mask_categories: frozenset[str] = frozenset(),
                symmetry: SymmetryTable | None = None,
                symmetric_steps: int = SYMMETRIC_NOCS_STEPS,
                no_mask_ids: Collection[int] = frozenset()) -> None:
    """All instances of one frame.

    Args:
      gt_nocs, gt_valid, gt_instances: GT maps `(h, w, 3)`, `(h, w)`, `(h, w)` uint16.
      pred_nocs, pred_instances: predicted maps of the same size (pred_nocs
        None: mask IoU only).
      pairs: `(gt_object_id, pred_object_id or None, category)` per GT object.
      has_gt_mask: whether this frame's GT masks are annotations (mask IoU).
      no_mask_categories: categories whose GT masks are never annotations (no mask IoU
        in any frame, e.g. `protocols.CLASSES_WITHOUT_TEST_MASKS`).
      symmetry: the symmetric-category table of the `_sym` errors (default: the
        vocabulary's marks); `symmetric_steps` turns of a "z" class.
      no_mask_ids: GT object ids without a GT mask annotation in this frame (no mask
        IoU for them; e.g. `has_mask` false).
    """
    symmetry = symmetry or SymmetryTable.from_vocabulary()
    gt_instances = np.asarray(gt_instances)
    pred_instances = np.asarray(pred_instances)
    known = gt_instances != UNKNOWN_ID
    for gt_id, pred_id, category in pairs:
      pred_mask = (pred_instances == pred_id) if pred_id is not None else np.zeros_like(known)
      result = instance_nocs_metrics(gt_nocs, gt_valid, gt_instances == gt_id, pred_nocs,
                                     pred_mask, known,
                                     (has_gt_mask and category not in no_mask_categories
                                      and gt_id not in no_mask_ids),
                                     symmetry.turns(category, symmetric_steps))
      self.add(category, result, evaluate_nocs=pred_nocs is not None)

  def merge(self, other: "NocsAccumulator") -> "NocsAccumulator":
    return NocsAccumulator(self.sums.merge(other.sums))

  def update(self, other: "NocsAccumulator") -> None:
    self.sums.update(other.sums)

  def finalize(self, categories: Iterable[str] | None = None) -> dict:
    """`{"nocs_mae", "nocs_psnr", "mask_iou", "skipped", "per_category"}`."""
    cats = None if categories is None else set(categories)
    out = {m: self.sums.mean_of_means(m, cats) for m in METRICS}
    skipped = self.sums.counts.get("skipped", {})
    out["skipped"] = int(sum(n for k, n in skipped.items() if cats is None or k in cats))
    per = {}
    for category in sorted(self.sums.categories()):
      if cats is not None and category not in cats:
        continue
      row = {m: self.sums.category_means(m).get(category) for m in METRICS}
      row["skipped"] = self.sums.count("skipped", category)
      row["num_nocs_instances"] = self.sums.count("nocs_mae", category)
      row["num_mask_instances"] = self.sums.count("mask_iou", category)
      per[category] = row
    out["per_category"] = per
    return out
