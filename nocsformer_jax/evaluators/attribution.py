"""Oracle attribution: where the 3D error comes from.

The box of a NOCSformer prediction is composed from six predicted quantities:
the NOCS map, the mask (which cells the depth solve uses), the metric size,
the allocentric rotation, the centroid ray (the projected box centre) and
the depth along that ray (`models.localization.solve_depth`). Replacing one
of them at a time by its ground truth, re-composing the box exactly as the
model does, and scoring again says how much of each metric that quantity
costs; replacing all of them must give the ground-truth box (3D IoU 1,
mATE 0), the check that the composition itself is exact.

`oracle_outputs(outputs, batch, oracle, ...)` builds model-shaped outputs of
one oracle from the model's outputs and the batch's RoI-grid targets (the
same targets the losses read): NOCS and mask are replaced only on the cells
where the ground truth is known (`nocs_valid`, `mask_valid`), the rest stay
predicted. The ground truth is read at training time's RoI grid, so the NOCS
and mask metrics of the `nocs` / `mask` oracles are bounded by that grid's
resolution, not 0 / 1.

A symmetric object (a bottle: any heading; a z180 class: two) has several
equivalent labels, and a model trained with `loss.symmetry` predicts one of
them, not necessarily the annotated one. The `nocs` and `rotation` oracles
therefore take the ground truth in the equivalent frame nearest the predicted
rotation (`symmetry_turns`): the GT NOCS turned by `geometry.turn_nocs`, the
GT rotation by the same turn. Taking the annotated frame would pair, say, GT
NOCS with a rotation predicted for another frame, a box the model never
composed. `all` takes the annotated labels, so it stays the exact check.

Depth is where most of the 3D error of a composed box goes (a box at the
wrong distance misses in 3D IoU whatever its shape), and its sign says why: a
depth solved from NOCS that spread too little, or from too small a size,
comes out short. So every row also carries `depth_log_bias` (the median of
`log(depth / GT depth)` over the scored instances: < 0 = too near) and
`depth_log_mae` (the mean of its absolute value), accumulated by
`DepthErrors`; the size row then says how much of the bias the size makes.

`AttributionEvaluator` runs every oracle beside the model and gives `eval_<step>.json`
its `attribution` table (`config.eval.attribution`).
"""

from typing import Any, Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax import outputs as outputs_lib
from nocsformer_jax.data import categories
from nocsformer_jax.evaluators import common
from nocsformer_jax.models import localization

# One oracle per composed quantity, then every one at once. "none" is the model.
QUANTITIES = ("nocs", "mask", "size", "rotation", "centroid", "depth")
ORACLES = QUANTITIES + ("all",)
# The table's columns (evaluator keys).
DEPTH_COLUMNS = ("depth_log_bias", "depth_log_mae")
# nocs_mae_sym too: the NOCS oracle's GT is turned into the prediction's symmetry frame,
# which the plain mAE (against the annotated label) counts as an error.
COLUMNS = ("ap3d@25", "ap3d@50", "iou3d_mean", "mATE", "mASE", "mAOE", "nocs_mae",
           "nocs_mae_sym", "mask_iou") + DEPTH_COLUMNS
_LOWER_IS_BETTER = {"mATE", "mASE", "mAOE", "nocs_mae", "nocs_mae_sym", "depth_log_mae"}
# |logit| standing for a certain GT mask cell (sigmoid 1 - 2e-9).
_CERTAIN_LOGIT = 20.0


def replaced(oracle: str) -> frozenset[str]:
  """The quantities an oracle takes from the ground truth."""
  if oracle == "all":
    return frozenset(QUANTITIES)
  if oracle not in QUANTITIES:
    raise ValueError(f"unknown oracle {oracle!r}; expected one of {ORACLES}")
  return frozenset((oracle,))


def symmetry_turns(rotation_pred: np.ndarray, rotation_gt: np.ndarray,
                   category: np.ndarray) -> np.ndarray:
  """`(..., 3, 3)` turns `T` about +Z putting each GT label nearest the prediction.

  The GT label `(R, n)` and `(R T^T, geometry.turn_nocs(n, T))` describe the same
  object when `T` is a symmetry of its category (`data.categories`): any angle for
  `"z"`, 0 or 180 degrees for `"z180"`, the identity (exactly) for `"none"`. Of
  those, `T` maximises `trace(T R_gt^T R_pred)`, i.e. minimises the Frobenius
  distance of `R_gt T^T` to `R_pred`: with `A = R_gt^T R_pred`,
  `theta = atan2(A01 - A10, A00 + A11)` for `"z"`, a half turn for `"z180"` when
  `A00 + A11 < 0`.

  Args:
    rotation_pred, rotation_gt: `(..., 3, 3)` (allocentric or egocentric alike:
      the relative rotation `A` is the same).
    category: `(...)` int batch ids (`data.categories.category_id`; `OTHER_ID`: "none").
  """
  a = np.einsum("...ji,...jk->...ik", np.asarray(rotation_gt, np.float64),
                np.asarray(rotation_pred, np.float64))
  kinds = np.asarray([c.symmetry for c in categories.CATEGORY_TABLE] + ["none"])
  kind = kinds[np.clip(np.asarray(category, np.int64), 0, categories.OTHER_ID)]
  theta = np.arctan2(a[..., 0, 1] - a[..., 1, 0], a[..., 0, 0] + a[..., 1, 1])
  c, s = np.cos(theta), np.sin(theta)
  half = a[..., 0, 0] + a[..., 1, 1] < 0
  c = np.where(kind == "z", c, np.where((kind == "z180") & half, -1.0, 1.0))
  s = np.where(kind == "z", s, 0.0)
  turns = np.zeros(a.shape)
  turns[..., 0, 0], turns[..., 0, 1], turns[..., 1, 0], turns[..., 1, 1] = c, -s, s, c
  turns[..., 2, 2] = 1.0
  return turns


def oracle_outputs(outputs: Mapping[str, np.ndarray], batch: Mapping[str, np.ndarray],
                   oracle: str, *, normalization: str, mask_threshold: float,
                   min_points: int) -> dict[str, np.ndarray]:
  """Model-shaped outputs with the `oracle`'s quantities replaced by the ground truth.

  Args:
    outputs: NumPy model outputs of a batch: `nocs (B, R, S, S, 3)`, `mask_logits
      (B, R, S, S)`, `size (B, R, 3)`, `rotation_allo (B, R, 3, 3)`, `centroid_2d (B, R, 2)`.
    batch: the input-pipeline batch (RoI-grid targets `nocs`, `nocs_valid`, `mask`,
      `mask_valid`, `size`, `rotation_allo`, `centroid_2d`, `translation`, `category`,
      and `boxes`, `intrinsics` of the model input).
    oracle: one of `ORACLES`.
    normalization, mask_threshold, min_points: the model's localization settings
      (`config.data.nocs_normalization`, `config.model.localization`).

  Returns:
    A copy of `outputs` with `nocs`, `mask_logits`, `size`, `rotation_allo`,
    `centroid_2d`, `rotation`, `translation`, `depth`, `pose_valid` re-composed.
  """
  take = replaced(oracle)
  out = {k: np.asarray(v) for k, v in outputs.items()}
  f64 = np.float64
  nocs = np.asarray(out["nocs"], f64)
  logits = np.asarray(out["mask_logits"], f64)
  gt_nocs = np.asarray(batch["nocs"], f64)
  gt_rotation_allo = np.asarray(batch["rotation_allo"], f64)
  if oracle != "all" and take & {"nocs", "rotation"}:  # The GT in the frame nearest the
    # prediction (`all` keeps the annotated labels; the other oracles read neither).
    turns = symmetry_turns(out["rotation_allo"], gt_rotation_allo, batch["category"])
    gt_nocs = geometry.turn_nocs(gt_nocs, turns[:, :, None, None])
    gt_rotation_allo = gt_rotation_allo @ np.swapaxes(turns, -1, -2)
  if "nocs" in take:
    known = np.asarray(batch["nocs_valid"], bool)[..., None]
    nocs = np.where(known, gt_nocs, nocs)
  if "mask" in take:
    gt_logits = np.where(np.asarray(batch["mask"]) > 0.5, _CERTAIN_LOGIT, -_CERTAIN_LOGIT)
    logits = np.where(np.asarray(batch["mask_valid"], bool), gt_logits, logits)
  size = np.asarray(batch["size"] if "size" in take else out["size"], f64)
  rotation_allo = gt_rotation_allo if "rotation" in take else np.asarray(
      out["rotation_allo"], f64)
  centroid_2d = np.asarray(batch["centroid_2d"] if "centroid" in take else out["centroid_2d"],
                           f64)
  boxes = np.asarray(batch["boxes"], f64)
  b, r, s = nocs.shape[:3]
  k = np.broadcast_to(np.asarray(batch["intrinsics"], f64)[:, None], (b, r, 4))
  ray = np.asarray(localization.centroid_ray(jnp.asarray(centroid_2d), jnp.asarray(k)), f64)
  rotation = np.asarray(geometry.allocentric_to_egocentric(rotation_allo, ray), f64)
  # The model's own composition (models.nocsformer: binarised mask, cell centres).
  weights = (outputs_lib.mask_probability(logits) > mask_threshold).astype(f64)
  loc = localization.solve_depth(
      jnp.asarray(nocs.reshape(b, r, s * s, 3)), jnp.asarray(weights.reshape(b, r, s * s)),
      jnp.asarray(geometry.roi_grid_centers(boxes, s).reshape(b, r, s * s, 2)),
      jnp.asarray(size), jnp.asarray(rotation), jnp.asarray(centroid_2d), jnp.asarray(k),
      jnp.asarray(boxes), normalization=normalization, min_points=min_points)
  depth = np.asarray(loc["depth"], f64)
  pose_valid = np.asarray(loc["pose_valid"], bool)
  if "depth" in take:
    # Camera Z of the GT box centre; the ray has z = 1, so translation = depth * ray.
    depth = np.asarray(batch["translation"], f64)[..., 2]
    pose_valid = np.ones_like(pose_valid)
  box_valid = np.asarray(batch["box_valid"], bool)
  out.update(nocs=nocs, mask_logits=logits, size=size, rotation_allo=rotation_allo,
             centroid_2d=centroid_2d, rotation=rotation, translation=depth[..., None] * ray,
             depth=depth, pose_valid=pose_valid & box_valid)
  return out


class DepthErrors:
  """`log(depth / GT depth)` of one predictor's instances over an evaluation.

  An instance counts when its box and image are valid, its pose was solved
  (`pose_valid`) and both depths are positive. The depth is the camera Z of the
  predicted translation (the model's, a baseline's or an oracle's alike), paired
  with the GT translation of the same RoI (the eval boxes are the GT boxes).
  """

  def __init__(self, log_ratios: Sequence[float] = ()):
    self.log_ratios = [float(x) for x in log_ratios]

  def add(self, outputs: Mapping[str, np.ndarray], batch: Mapping[str, np.ndarray]) -> None:
    """Adds a batch: `outputs` with `translation (B, R, 3)`, `pose_valid (B, R)`."""
    depth = np.asarray(outputs["translation"], np.float64)[..., 2]
    gt_depth = np.asarray(batch["translation"], np.float64)[..., 2]
    scored = (np.asarray(batch["box_valid"], bool)
              & np.asarray(batch["image_valid"], bool)[:, None]
              & np.asarray(outputs["pose_valid"], bool) & (depth > 0) & (gt_depth > 0))
    self.log_ratios.extend(np.log(depth[scored] / gt_depth[scored]).tolist())

  def state_dict(self) -> dict:
    return {"log_ratios": list(self.log_ratios)}

  @classmethod
  def merged(cls, states: Sequence[Mapping[str, Any]]) -> "DepthErrors":
    """One accumulator of every process's `state_dict()` (process order)."""
    return cls([x for state in states for x in state["log_ratios"]])

  def finalize(self) -> dict[str, float | None]:
    """`{"depth_log_bias": median, "depth_log_mae": mean |.|}`; None without instances."""
    if not self.log_ratios:
      return dict.fromkeys(DEPTH_COLUMNS)
    values = np.asarray(self.log_ratios, np.float64)
    return {"depth_log_bias": float(np.median(values)),
            "depth_log_mae": float(np.mean(np.abs(values)))}


def table(model: Mapping[str, Any], oracles: Mapping[str, Mapping[str, Any]]) -> dict:
  """`{"none": model columns, <oracle>: columns}`: the `COLUMNS` of each result."""
  rows = {"none": model, **oracles}
  return {name: {c: result.get(c) for c in COLUMNS} for name, result in rows.items()}


def largest_gain(rows: Mapping[str, Mapping[str, Any]], metric: str = "iou3d_mean"
                 ) -> tuple[str, float] | None:
  """The single-quantity oracle that improves `metric` most over the model, and by how much."""
  base = rows["none"].get(metric)
  if base is None:
    return None
  sign = -1.0 if metric in _LOWER_IS_BETTER else 1.0
  gains = {name: sign * (row[metric] - base) for name, row in rows.items()
           if name in QUANTITIES and row.get(metric) is not None}
  if not gains:
    return None
  name = max(gains, key=gains.get)
  return name, gains[name]


def format_table(rows: Mapping[str, Mapping[str, Any]],
                 metrics: Sequence[str] = COLUMNS) -> str:
  """The attribution table as fixed-width text, and the line naming the largest gain."""
  widths = [max(11, len(m) + 1) for m in metrics]
  head = f"{'oracle':9s}" + "".join(f"{m:>{w}s}" for m, w in zip(metrics, widths))
  lines = [head]
  for name, row in rows.items():
    cells = "".join(f"{'-':>{w}s}" if row.get(m) is None else f"{row[m]:{w}.4f}"
                    for m, w in zip(metrics, widths))
    lines.append(f"{name:9s}{cells}")
  for metric in ("iou3d_mean", "ap3d@25"):
    best = largest_gain(rows, metric)
    if best is not None:
      lines.append(f"largest gain in {metric}: the {best[0]} oracle (+{best[1]:.4f} over the "
                   "model)")
  return "\n".join(lines)


class AttributionEvaluator:
  """The model and each oracle of `ORACLES`, scored alike; `result()` is their `table`.

  `normalization`, `min_points`: the model's localization settings
  (`config.data.nocs_normalization`, `config.model.localization.min_points`).
  """

  def __init__(self, scoring: common.Scoring, *, normalization: str, min_points: int):
    self._scoring = scoring
    self._normalization = normalization
    self._min_points = min_points
    names = ("none",) + ORACLES
    self._scorers = {name: common.FrameScorer(scoring) for name in names}
    self._depth_errors = {name: DepthErrors() for name in names}

  def update(self, batch: Mapping[str, np.ndarray], outputs: Mapping[str, np.ndarray],
             frames: Sequence[common.EvalFrame]) -> None:
    for name, scorer in self._scorers.items():
      out = outputs if name == "none" else oracle_outputs(
          outputs, batch, name, normalization=self._normalization,
          mask_threshold=self._scoring.mask_threshold, min_points=self._min_points)
      self._depth_errors[name].add(out, batch)
      scorer.add(out, batch, frames)

  def result(self) -> dict[str, Any]:
    rows = {}
    for name, scorer in self._scorers.items():
      depth = DepthErrors.merged(common.gather_states(self._depth_errors[name].state_dict()))
      rows[name] = {**scorer.result(), **depth.finalize()}
    return {"attribution": table(rows["none"], {o: rows[o] for o in ORACLES})}
