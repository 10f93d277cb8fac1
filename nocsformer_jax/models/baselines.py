"""The non-learned baselines: training statistics in place of the heads.

On the RoI grid: the mean GT NOCS map, the mean mask, the mean size and the chordal mean
allocentric rotation (`BaselineStats`, fitted from input-pipeline batches), per category
or pooled over every category. `baseline_outputs` turns them into model-shaped outputs
for a batch (`BASELINES`):

  gt_category_mean         the statistics of each object's GT category, the mean mask
  gt_category_box_filling  the same, with a mask that fills the whole box
  class_agnostic_mean      the statistics of every category pooled, the mean mask

The first two are *given the GT category*, which the model never sees (it is prompted
with boxes only); the third, like the model, is not. Each puts the box centre on the 2D
box centre and solves the depth with the model's closed form (`localization.solve_depth`),
so they are scored by the same code path as the model.
"""

import dataclasses
from typing import Iterator, Mapping

import jax.numpy as jnp
import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.models import localization



@dataclasses.dataclass(frozen=True)
class Baseline:
  """given_gt_category: reads the statistics of each object's GT category (else those
  pooled over every category); fills_box: its mask is the whole box (else the mean mask)."""
  given_gt_category: bool
  fills_box: bool


BASELINES = {
    "gt_category_mean": Baseline(given_gt_category=True, fills_box=False),
    "gt_category_box_filling": Baseline(given_gt_category=True, fills_box=True),
    "class_agnostic_mean": Baseline(given_gt_category=False, fills_box=False),
}


def _add_by_category(total: np.ndarray, categories: np.ndarray, values: np.ndarray) -> None:
  """`total[c] += sum of values[categories == c]` in place (`total (C, ...)`, `values (V, ...)`).

  What `np.add.at(total, categories, values)` does, a few times faster: `add.at` loops over
  the elements in Python-level scalar steps; this adds one slice per category.
  """
  for category in np.unique(categories):
    # In float64, as np.add.at adds into the float64 totals (the values are float32).
    total[category] += np.sum(values[categories == category], axis=0, dtype=np.float64)


@dataclasses.dataclass
class BaselineStats:
  """Training-split statistics on the RoI grid, per category (`C` rows) or pooled (1 row).

  nocs: `(C, S, S, 3)` mean GT NOCS (0.5 where never observed); mask:
  `(C, S, S)` mean GT mask; size: `(C, 3)` mean size; rotation_allo:
  `(C, 3, 3)` chordal mean allocentric rotation.
  """
  nocs: np.ndarray
  mask: np.ndarray
  size: np.ndarray
  rotation_allo: np.ndarray

  @staticmethod
  def sums(batches: Iterator[Mapping[str, np.ndarray]], num_categories: int,
           grid: int) -> dict[str, np.ndarray]:
    """The per-category sums and counts the statistics are made of (additive: the
    sums of several processes' shards add up to the sums of the whole)."""
    c = num_categories
    out = {"nocs_sum": np.zeros((c, grid, grid, 3)), "nocs_n": np.zeros((c, grid, grid)),
           "mask_sum": np.zeros((c, grid, grid)), "mask_n": np.zeros((c, grid, grid)),
           "size_sum": np.zeros((c, 3)), "rot_sum": np.zeros((c, 3, 3)), "n": np.zeros(c)}
    for batch in batches:
      valid = batch["box_valid"] & batch["image_valid"][:, None]
      cats = batch["category"][valid]
      nocs_valid, mask_valid = batch["nocs_valid"][valid], batch["mask_valid"][valid]
      for key, values in (("nocs_sum", batch["nocs"][valid] * nocs_valid[..., None]),
                          ("nocs_n", nocs_valid), ("mask_sum", batch["mask"][valid] * mask_valid),
                          ("mask_n", mask_valid), ("size_sum", batch["size"][valid]),
                          ("rot_sum", batch["rotation_allo"][valid]),
                          ("n", np.ones(len(cats)))):
        _add_by_category(out[key], cats, values)
    return out

  @classmethod
  def fit(cls, batches: Iterator[Mapping[str, np.ndarray]], num_categories: int,
          grid: int, *, pool_categories: bool = False) -> "BaselineStats":
    return cls.from_sums(cls.sums(batches, num_categories, grid),
                         pool_categories=pool_categories)

  @classmethod
  def from_sums(cls, sums: Mapping[str, np.ndarray], *,
                pool_categories: bool = False) -> "BaselineStats":
    """The means of `sums`: one row per category, or with `pool_categories` one row of every
    category's objects together (the class-agnostic statistics)."""
    if pool_categories:
      sums = {k: np.sum(v, axis=0, keepdims=True) for k, v in sums.items()}
    nocs_sum, nocs_n, mask_sum, mask_n = (sums[k] for k in ("nocs_sum", "nocs_n", "mask_sum",
                                                             "mask_n"))
    size_sum, rot_sum, n = sums["size_sum"], sums["rot_sum"], sums["n"]
    seen = n > 0
    global_size = size_sum[seen].sum(0) / max(n.sum(), 1) if seen.any() else np.ones(3)
    size = np.where(seen[:, None], size_sum / np.maximum(n, 1)[:, None], global_size)
    nocs = np.where(nocs_n[..., None] > 0, nocs_sum / np.maximum(nocs_n, 1)[..., None], 0.5)
    mask = np.where(mask_n > 0, mask_sum / np.maximum(mask_n, 1), 0.5)
    # Chordal L2 mean: project the summed matrices onto SO(3).
    u, _, vt = np.linalg.svd(np.where(seen[:, None, None], rot_sum, np.eye(3)))
    d = np.sign(np.linalg.det(u @ vt))
    rotation = u @ (np.eye(3) * np.stack([np.ones_like(d), np.ones_like(d), d], -1)[:, None]) @ vt
    return cls(nocs, mask, size, rotation)

  def state_dict(self) -> dict:
    return dataclasses.asdict(self)


def baseline_outputs(stats: BaselineStats, batch: Mapping[str, np.ndarray], kind: str,
                     normalization: str, mask_threshold: float) -> dict[str, np.ndarray]:
  """Model-shaped outputs of the baseline `kind` (a key of `BASELINES`).

  `stats`: per-category statistics for a baseline given the GT category, statistics pooled
  over categories (`from_sums(..., pool_categories=True)`) for the class-agnostic one;
  `normalization`, `mask_threshold`: the model's localization settings.
  """
  baseline = BASELINES[kind]
  if baseline.given_gt_category:
    cats = batch["category"]
  elif len(stats.size) == 1:
    cats = np.zeros_like(batch["category"])  # Every object reads the pooled row.
  else:
    raise ValueError(f"{kind} reads statistics pooled over the categories; got "
                     f"{len(stats.size)} rows (BaselineStats.from_sums(..., "
                     "pool_categories=True))")
  nocs = stats.nocs[cats]
  prob = np.ones(cats.shape + stats.mask.shape[1:]) if baseline.fills_box else stats.mask[cats]
  prob = np.clip(prob, 1e-6, 1 - 1e-6)
  size = stats.size[cats]
  boxes = np.asarray(batch["boxes"], np.float64)
  centre = np.stack([(boxes[..., 0] + boxes[..., 2]) / 2, (boxes[..., 1] + boxes[..., 3]) / 2], -1)
  k = np.broadcast_to(np.asarray(batch["intrinsics"], np.float64)[:, None], boxes.shape)
  ray = np.asarray(localization.centroid_ray(jnp.asarray(centre), jnp.asarray(k)))
  rotation = geometry.allocentric_to_egocentric(stats.rotation_allo[cats], ray)
  grid = nocs.shape[2]
  b, r = cats.shape
  loc = localization.solve_depth(
      jnp.asarray(nocs.reshape(b, r, -1, 3)), jnp.asarray((prob > mask_threshold).reshape(b, r, -1), float),
      jnp.asarray(geometry.roi_grid_centers(boxes, grid).reshape(b, r, -1, 2)), jnp.asarray(size),
      jnp.asarray(rotation), jnp.asarray(centre), jnp.asarray(k), jnp.asarray(boxes),
      normalization=normalization)
  return {"mask_logits": np.log(prob / (1 - prob)), "nocs": nocs, "size": size,
          "rotation": rotation, "translation": np.asarray(loc["translation"]),
          "pose_valid": np.asarray(loc["pose_valid"])}
