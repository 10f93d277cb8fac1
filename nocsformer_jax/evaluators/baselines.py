"""The non-learned baselines (`models/baselines.py`) scored beside the model, and the
end-of-eval table that puts them side by side.

`fit_sums` reads the training split once (cached in the workdir); each baseline's outputs
are built from those statistics for every batch and go through the model's scoring path
(`common.FrameScorer`); `eval_<step>.json` holds them under `baselines`, one entry per
name of `models.baselines.BASELINES`.
"""

import concurrent.futures
import io
import json
from typing import Any, Mapping, Sequence

from absl import logging
from etils import epath
import jax
from jax.experimental import multihost_utils
import ml_collections
import numpy as np

from nocsformer_jax import input_pipeline
from nocsformer_jax.data import categories
from nocsformer_jax.evaluators import common
from nocsformer_jax.models import baselines as baselines_lib

Sums = Mapping[str, np.ndarray]
# The fitted sums in the workdir, with the settings they were fitted with.
CACHE_FILE = "baseline_sums.npz"
# One statistics row per batch id: each category of the table, and one (`OTHER_ID`) that
# pools every category the table does not know.
NUM_IDS = categories.NUM_CATEGORIES + 1
# The end-of-eval table: (heading, metric key). The error columns are lower-is-better.
TABLE_COLUMNS = (("NOCS mAE", "nocs_mae"), ("mAE sym", "nocs_mae_sym"),
                 ("mask IoU", "mask_iou"), ("3D IoU", "iou3d_mean"), ("AP@25", "ap3d@25"),
                 ("AP@50", "ap3d@50"), ("mATE", "mATE"), ("mASE", "mASE"), ("mAOE", "mAOE"))
_LOWER_IS_BETTER = ("NOCS mAE", "mAE sym", "mATE", "mASE", "mAOE")


def _baseline_settings(config: ml_collections.ConfigDict) -> str:
  """What the cached sums depend on (a cache fitted otherwise is refitted)."""
  return json.dumps({"data": config.data.name, "split": config.data.train_split,
                     "frames": config.eval.baseline_frames, "grid": 2 * config.model.roi_size,
                     "image_size": config.input.image_size,
                     "max_instances": config.input.max_instances,
                     "normalization": config.data.nocs_normalization,
                     "batch_size": config.eval.batch_size, "ids": NUM_IDS}, sort_keys=True)


def fit_sums(config: ml_collections.ConfigDict, workdir: Any) -> dict[str, np.ndarray]:
  """The baselines' per-category sums on the training split (`BaselineStats.sums`), or the
  cached ones.

  Every process fits on its shard of the first `eval.baseline_frames` frames; the
  sums are added over processes, so all of them score with the same statistics. The
  cache (`CACHE_FILE`) records the settings it was fitted with and is refitted
  when they change.
  """
  cache = epath.Path(workdir) / CACHE_FILE
  settings = _baseline_settings(config)
  if cache.exists():
    with cache.open("rb") as f, np.load(f) as data:
      if "settings" in data.files and str(data["settings"]) == settings:
        return {k: data[k] for k in data.files if k != "settings"}
    logging.info("Refitting the baselines: %s was fitted with other settings", cache)
  # The training objects as training sees them (config.input.max_instances per frame);
  # the statistics need no frame's every box.
  it = input_pipeline.create_eval_iterator(config, split=config.data.train_split,
                                           max_instances=config.input.max_instances)
  steps = min(it.num_steps, max(1, config.eval.baseline_frames // it.batch_size))
  sums = baselines_lib.BaselineStats.sums((next(it) for _ in range(steps)),
                                          NUM_IDS, 2 * config.model.roi_size)
  if jax.process_count() > 1:
    sums = {k: np.asarray(multihost_utils.process_allgather(v)).sum(0) for k, v in sums.items()}
  if jax.process_index() == 0:
    buffer = io.BytesIO()
    np.savez(buffer, settings=np.asarray(settings), **sums)
    cache.write_bytes(buffer.getvalue())
  return sums


class BaselinesEvaluator:
  """Every baseline of `models.baselines.BASELINES`, scored as the model is.

  `sums`: the training split's per-category sums (`BaselineStats.sums`), or a future of
  them (fitted beside the model's first batches; waited for at the first batch).
  `normalization`: the model's NOCS normalisation (`config.data.nocs_normalization`).
  """

  def __init__(self, scoring: common.Scoring, sums: Sums | concurrent.futures.Future, *,
               normalization: str):
    self._scoring = scoring
    self._sums = sums
    self._stats: dict[bool, baselines_lib.BaselineStats] | None = None
    self._normalization = normalization
    self._scorers = {name: common.FrameScorer(scoring) for name in baselines_lib.BASELINES}

  def _statistics(self) -> dict[bool, baselines_lib.BaselineStats]:
    """`{given the GT category: its statistics}` (per category, or pooled over them)."""
    if self._stats is None:
      sums = self._sums.result() if isinstance(self._sums, concurrent.futures.Future) \
          else self._sums
      self._stats = {given: baselines_lib.BaselineStats.from_sums(sums, pool_categories=not given)
                     for given in (True, False)}
    return self._stats

  def update(self, batch: Mapping[str, np.ndarray], outputs: Mapping[str, np.ndarray],
             frames: Sequence[common.EvalFrame]) -> None:
    del outputs  # Not the model's: the statistics'.
    stats = self._statistics()
    for name, scorer in self._scorers.items():
      baseline_out = baselines_lib.baseline_outputs(
          stats[baselines_lib.BASELINES[name].given_gt_category], batch, name,
          self._normalization, self._scoring.mask_threshold)
      scorer.add(baseline_out, batch, frames)

  def result(self) -> dict[str, Any]:
    return {"baselines": {name: scorer.result() for name, scorer in self._scorers.items()}}


def _cell(value: Any, width: int) -> str:
  return f"{'-':>{width}s}" if value is None else f"{value:{width}.4f}"


def comparison_table(metrics: Mapping[str, Any]) -> str:
  """The model beside each baseline of `metrics["baselines"]` (if any), as fixed-width text.

  One row per predictor; the `GT category` column says whether it is given the objects'
  ground-truth category (the model is not: it is prompted with boxes only). A metric
  without data prints as `-`.
  """
  rows = [("model", "no", metrics)]
  for name, result in (metrics.get("baselines") or {}).items():
    given = baselines_lib.BASELINES[name].given_gt_category
    rows.append((name, "given" if given else "no", result))
  name_width = max(len("predictor"), *(len(name) for name, _, _ in rows)) + 2
  widths = [max(9, len(heading) + 2) for heading, _ in TABLE_COLUMNS]
  lines = [f"{'predictor':{name_width}s}{'GT category':>12s}"
           + "".join(f"{heading:>{w}s}" for (heading, _), w in zip(TABLE_COLUMNS, widths))]
  for name, given, result in rows:
    lines.append(f"{name:{name_width}s}{given:>12s}"
                 + "".join(_cell(result.get(key), w) for (_, key), w in zip(TABLE_COLUMNS, widths)))
  lines.append(f"lower is better: {', '.join(_LOWER_IS_BETTER)}")
  return "\n".join(lines)
