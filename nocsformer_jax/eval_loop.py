"""The eval loop: a checkpoint's predictions on an eval split, fed to the evaluators.

`evaluate_checkpoint` restores the params of a checkpoint (no optimizer, no train state),
runs the model once per batch and hands each batch to the evaluators that
`config.eval.*` asks for (`nocsformer_jax.evaluators`): the model's benchmark metrics
(always), the non-learned baselines (`eval.baselines`), the oracle attribution
(`eval.attribution`), figures (`eval.num_visualizations`) and a release-format folder of
the predictions (`eval.write_predictions`). Their results make `eval_<step>.json`; the
end of the log holds the model beside each baseline (`evaluators.baselines.comparison_table`).

Multi-host: every process scores its own shard of the split; the evaluators merge their
sums and counts over processes exactly.

The baselines' statistics are fitted on the training split (`evaluators.baselines.fit_sums`,
cached in the workdir), on a single host in a thread beside the model's compile and first
batches. The model runs on the next batch while the host scores the current one
(`_one_ahead`); `eval_seconds` in `eval_<step>.json` counts the baselines' fit too.
"""

import concurrent.futures
import json
import pathlib
import time
from typing import Any, Callable, Iterator

from absl import logging
from clu import metric_writers
import jax
import ml_collections
import numpy as np

from nocsformer_jax import checkpointing
from nocsformer_jax import input_pipeline
from nocsformer_jax import machine
from nocsformer_jax import preemption
from nocsformer_jax import sharding
from nocsformer_jax import train_state
from nocsformer_jax import visualization
from nocsformer_jax.evaluation import evaluator
from nocsformer_jax.evaluation import protocols
from nocsformer_jax.evaluators import attribution
from nocsformer_jax.evaluators import baselines as baselines_eval
from nocsformer_jax.evaluators import common
from nocsformer_jax.evaluators import metrics as metrics_eval
from nocsformer_jax.evaluators import predictions as predictions_eval
from nocsformer_jax.evaluators import visualizations
from nocsformer_jax.models import registry

# How often a waiting eval loop asks whether it should stop: well within a scheduler's grace.
_STOP_POLL_SECS = 1.0
# Model outputs the evaluators read (everything else stays on device).
_OUTPUT_KEYS = ("mask_logits", "nocs", "size", "rotation", "translation", "pose_valid",
                "rotation_allo", "centroid_2d")  # The last two: the oracles recompose from them.


def eval_config(config: ml_collections.ConfigDict) -> evaluator.EvalConfig:
  """The evaluator settings: a named protocol (`"omni3d"`: also Omni3D's AP3D, the `omni3d`
  key of `eval_<step>.json`), or every category."""
  if config.eval.protocol:
    return protocols.get_protocol(config.eval.protocol).eval_config()
  return evaluator.EvalConfig()


def _one_ahead(items: Iterator[Any]) -> Iterator[Any]:
  """`items`, each yielded once the next one has been drawn: the model runs on batch i + 1
  (JAX dispatches asynchronously) while the host scores batch i, ~1 core of Python."""
  items = iter(items)
  try:
    current = next(items)
  except StopIteration:
    return
  for following in items:
    yield current
    current = following
  yield current


def make_evaluators(config: ml_collections.ConfigDict, *, split: str,
                    baseline_sums: Any = None, predictions_dir: pathlib.Path | None = None,
                    visualization_dir: pathlib.Path | None = None) -> list[common.Evaluator]:
  """The evaluators `config.eval` asks for, in the order their results are merged.

  `baseline_sums` (or a future of them; None: no baselines), `predictions_dir` (None: no
  release folder) and `visualization_dir` (None: no figures) come from the caller, who owns
  the workdir.
  """
  localization = config.model.localization
  scoring = common.Scoring(eval_config(config), localization.mask_threshold,
                           config.data.map_alignment, split, config.data.nocs_normalization)
  evaluators: list[common.Evaluator] = [metrics_eval.MetricsEvaluator(scoring)]
  if baseline_sums is not None:
    evaluators.append(baselines_eval.BaselinesEvaluator(
        scoring, baseline_sums, normalization=config.data.nocs_normalization))
  if config.eval.attribution:
    evaluators.append(attribution.AttributionEvaluator(
        scoring, normalization=config.data.nocs_normalization,
        min_points=localization.min_points))
  if visualization_dir is not None and config.eval.num_visualizations:
    evaluators.append(visualizations.VisualizationEvaluator(
        visualization_dir, config.eval.num_visualizations,
        mask_threshold=localization.mask_threshold,
        normalization=config.data.nocs_normalization))
  if predictions_dir is not None:
    if jax.process_count() > 1:  # Each process writes a release folder of its own frames.
      predictions_dir = predictions_dir / f"process_{jax.process_index()}"
    evaluators.append(predictions_eval.PredictionWriter(predictions_dir, split, scoring))
  return evaluators


def evaluate(config: ml_collections.ConfigDict, predict_fn: Callable[[dict], dict], mesh, *,
             split: str, evaluators: list[common.Evaluator],
             stop: Callable[[], bool] = lambda: False) -> dict[str, Any]:
  """Runs `predict_fn` (global batch -> model outputs) once per batch of `split` and feeds
  every evaluator; returns their merged results (`make_evaluators` says which).

  Raises:
    preemption.Preempted: `stop()` (a preemption notice) turned True before a batch.
  """
  eval_iter = input_pipeline.create_eval_iterator(config, split=split)
  raw = input_pipeline.raw_eval_examples(config, split)

  def dispatched() -> Iterator[tuple[dict, dict]]:
    for _ in range(eval_iter.num_steps):
      if stop():
        raise preemption.Preempted("preempted during an eval, its eval_<step>.json not "
                                   "written; rerun the same command to evaluate that step")
      batch = next(eval_iter)
      yield batch, predict_fn(sharding.make_global_batch(batch, mesh))  # Not waited for.

  for batch, device_outputs in _one_ahead(dispatched()):
    outputs = {k: sharding.local_rows(v) for k, v in device_outputs.items() if k in _OUTPUT_KEYS}
    frames = []
    for i in np.nonzero(batch["image_valid"])[0]:
      frame = common.eval_frame(next(raw), int(i))
      if batch["frame_id"][i].decode() != frame.frame_id:
        raise RuntimeError(f"eval stream out of order: batch frame {batch['frame_id'][i]!r}, "
                           f"ground truth {frame.frame_id!r}")
      frames.append(frame)
    for e in evaluators:
      e.update(batch, outputs, frames)
  if eval_iter.stats["truncated_objects"]:
    logging.warning("eval %s: %d ground-truth boxes beyond config.eval.max_instances=%d were "
                    "not predicted (scored as misses); 0 predicts every box",
                    split, eval_iter.stats["truncated_objects"], config.eval.max_instances)
  results: dict[str, Any] = {}
  for e in evaluators:  # Every process, in the same order: the results gather over them.
    results.update(e.result())
  return results


def make_predict_fn(model, param_shardings) -> Callable[[Any, dict], dict]:
  """Jitted `(params, global batch) -> outputs` (batch-sharded outputs)."""

  def predict(params, batch):
    return model.apply({"params": params}, batch["image"], batch["boxes"], batch["box_valid"],
                       batch["intrinsics"], train=False)

  return jax.jit(predict, in_shardings=(param_shardings, None))


def restore_model(config: ml_collections.ConfigDict, workdir: Any, step: int | None,
                  mesh) -> tuple[Any, Any, Any, int]:
  """`(model, params, param_shardings, step)` of checkpoint `step` (None: the latest).

  The step is checked before the model is built (a wrong workdir fails at once); only
  the params are restored (`checkpointing.restore_params`).
  """
  step = checkpointing.saved_step(workdir, step)
  model = registry.build_model(config)
  abstract, shardings = train_state.abstract_params(config, model, mesh)
  params, step = checkpointing.restore_params(workdir, abstract, step)
  return model, params, shardings, step


def evaluate_checkpoint(config: ml_collections.ConfigDict, workdir: str,
                        step: int | None = None,
                        stop: Callable[[], bool] = lambda: False) -> dict[str, Any]:
  """Evaluates checkpoint `step` (default latest) of `workdir`; writes `eval_<step>.json`.

  `stop` (a preemption notice) is asked before each batch (`evaluate`).
  """
  workdir = checkpointing.workdir_path(workdir)
  config = input_pipeline.with_data_conventions(config)
  mesh = sharding.make_mesh(config.mesh)
  model, params, param_shardings, step = restore_model(config, workdir, step, mesh)
  predict = make_predict_fn(model, param_shardings)
  split = config.eval.split
  start = time.time()
  predictions = workdir / f"predictions_{step}" if config.eval.write_predictions else None
  visualizations_dir = workdir / f"eval_{step}_vis" if jax.process_index() == 0 else None
  with (common.local_folder(predictions) as predictions_dir,
        common.local_folder(visualizations_dir) as vis_dir,
        concurrent.futures.ThreadPoolExecutor(1) as background):
    baseline_sums = None
    if config.eval.baselines and jax.process_count() == 1:
      # The fit (tf.data and NumPy on the host) runs beside the model's compile and first
      # batches. Not with several processes: its all-gather and the model's collectives
      # could then be issued in a different order on each and deadlock.
      baseline_sums = background.submit(baselines_eval.fit_sums, config, workdir)
    elif config.eval.baselines:
      baseline_sums = baselines_eval.fit_sums(config, workdir)
    evaluators = make_evaluators(config, split=split, baseline_sums=baseline_sums,
                                 predictions_dir=predictions_dir, visualization_dir=vis_dir)
    metrics = evaluate(config, lambda batch: predict(params, batch), mesh, split=split,
                       evaluators=evaluators, stop=stop)
    # Next to the scalars in TensorBoard (read back while the folder is still local).
    figures = {f"eval/vis_{p.stem}": visualization.read_png(p)[None]
               for p in sorted(vis_dir.glob("*.png"))} if vis_dir is not None else {}
  # The CPU goes with the figures: their last digits are reproducible only on it.
  metrics = {"step": step, "split": split, "eval_seconds": time.time() - start, **metrics,
             "machine": machine.machine_info()}
  result_file = workdir / f"eval_{step}.json"
  if jax.process_index() == 0:
    # Atomic: the continuous eval takes an existing file as a finished step.
    checkpointing.write_text_atomic(result_file, json.dumps(metrics, indent=2))
    writer = metric_writers.create_default_writer(str(workdir / "eval"), asynchronous=False)
    writer.write_scalars(step, {f"eval/{k}": v for k, v in metrics.items()
                                if isinstance(v, (int, float)) and v is not None})
    if "omni3d" in metrics:  # eval_omni3d/AP3D, eval_omni3d/AP3D@15, ...
      writer.write_scalars(step, {f"eval_omni3d/{k}": v for k, v in metrics["omni3d"].items()
                                  if isinstance(v, (int, float))})
    for group in ("baselines", "attribution"):  # eval_baselines/<name>/<metric>, ...
      for name, row in metrics.get(group, {}).items():
        writer.write_scalars(step, {f"eval_{group}/{name}/{k}": v for k, v in row.items()
                                    if isinstance(v, (int, float))})
    if figures:
      writer.write_images(step, figures)
    writer.flush()
  logging.info("Eval at step %d, %s split, %d frames (%.0f s), written to %s:\n%s", step,
               split, metrics["num_frames"], metrics["eval_seconds"], result_file,
               baselines_eval.comparison_table(metrics))
  if "attribution" in metrics:
    logging.info("Attribution at step %d (each row: that quantity from the ground truth):\n%s",
                 step, attribution.format_table(metrics["attribution"]))
  return metrics


def continuous_eval(config: ml_collections.ConfigDict, workdir: str,
                    stop: Callable[[], bool] = lambda: False) -> dict[str, Any]:
  """Evaluates every new checkpoint as it appears; stops after `config.total_steps`.

  A pending step that training has meanwhile deleted (`keep_checkpoints`) is
  skipped with a warning. `stop()` (a preemption notice), asked before each batch and while
  waiting, stops it with `preemption.Preempted`: the steps it finished have their
  `eval_<step>.json`, so the same command goes on with the first step that has none.
  """
  workdir = checkpointing.workdir_path(workdir)
  ckpt = checkpointing.Checkpointer(workdir, save_every=0, keep=None, read_only=True)
  last: dict[str, Any] = {}
  deadline = time.time() + config.eval.timeout_secs
  while True:
    pending = [s for s in ckpt.all_steps() if not (workdir / f"eval_{s}.json").exists()]
    for step in pending:
      if step not in ckpt.all_steps():  # Deleted by training while earlier ones ran.
        logging.warning("Checkpoint %d was deleted before it could be evaluated (raise "
                        "keep_checkpoints to evaluate every one)", step)
        continue
      last = evaluate_checkpoint(config, workdir, step, stop=stop)
      deadline = time.time() + config.eval.timeout_secs
    done = [s for s in ckpt.all_steps() if s >= config.total_steps]
    if done and (workdir / f"eval_{max(done)}.json").exists():
      return last
    if time.time() > deadline:
      raise TimeoutError(f"no new checkpoint in {workdir / 'checkpoints'} for "
                         f"{config.eval.timeout_secs}s (config.eval.timeout_secs)")
    waited_until = time.time() + config.eval.poll_secs
    while time.time() < waited_until:
      if stop():
        raise preemption.Preempted("preempted while waiting for a checkpoint; rerun the same "
                                   "command to go on evaluating")
      time.sleep(min(_STOP_POLL_SECS, config.eval.poll_secs))
