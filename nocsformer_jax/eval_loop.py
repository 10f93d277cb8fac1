"""The eval loop: a checkpoint's predictions on an eval split, scored by the benchmark.

Predictions are scored exactly as `nocsformer_jax.benchmark` scores a
release-format folder: each box's RoI-grid NOCS and mask are pasted back onto
the frame's NOCS-map grid (`outputs.frame_predictions`; a pixel belongs to the
object with the highest mask probability above the model's mask threshold), and the frame goes
through `evaluation.evaluator.MetricsAccumulator` against the ground truth of
the same TFDS example. With `config.eval.write_predictions` the same maps and
objects are written as a release folder that `benchmark` re-scores to the
same numbers.

Multi-host: every process scores its own shard of the split; the
accumulators' sums and counts are gathered and merged exactly.

Baselines (`models/baselines.py`, reported under `baselines` in `eval_<step>.json`,
scored by the same code path): per-category statistics of the training split replace
the model's heads; `fit_baselines` fits them here (and caches them in the workdir), on a
single host in a thread beside the model's compile and first batches.

Time: the model runs on the next batch while the host scores the current one
(`_one_ahead`); `eval_seconds` in `eval_<step>.json` counts the baselines' fit too.
"""

import concurrent.futures
import contextlib
import dataclasses
import io
import json
import pathlib
import tempfile
import time
from typing import Any, Callable, Iterator, Mapping

from absl import logging
from clu import metric_writers
import jax
import ml_collections
import numpy as np
import tensorflow_datasets as tfds
from etils import epath

from nocsformer_jax import checkpointing
from nocsformer_jax import input_pipeline
from nocsformer_jax import machine
from nocsformer_jax import outputs as outputs_lib
from nocsformer_jax import sharding
from nocsformer_jax import visualization
from nocsformer_jax.data import categories
from nocsformer_jax.data import release
from nocsformer_jax.evaluation import attribution
from nocsformer_jax.evaluation import box_metrics
from nocsformer_jax.evaluation import evaluator
from nocsformer_jax.evaluation import protocols
from nocsformer_jax.models import baselines as baselines_lib

# Model outputs the evaluation reads (everything else stays on device).
_OUTPUT_KEYS = ("mask_logits", "nocs", "size", "rotation", "translation", "pose_valid",
                "rotation_allo", "centroid_2d")  # The last two: the oracles recompose from them.


def eval_config(config: ml_collections.ConfigDict) -> evaluator.EvalConfig:
  """The evaluator settings: a named paper protocol, or every category."""
  if config.eval.protocol:
    return protocols.get_protocol(config.eval.protocol).eval_config()
  return evaluator.EvalConfig()


# -- From model outputs to release-format predictions ---------------------------------


def _local_numpy(x: jax.Array) -> np.ndarray:
  """This process's rows of a batch-sharded global array, in order."""
  if x.is_fully_addressable:
    return np.asarray(x)
  rows = {}
  for shard in x.addressable_shards:
    rows.setdefault(shard.index[0].start or 0, np.asarray(shard.data))
  return np.concatenate([rows[k] for k in sorted(rows)], axis=0)


def gt_frame(example: Mapping[str, Any]) -> tuple[list, evaluator.FrameMaps]:
  """Ground-truth objects and maps of a raw TFDS example."""
  obj = example["objects"]
  objects = [release.ObjectAnnotation(
      object_id=int(obj["object_id"][k]), category=categories.CATEGORIES[int(obj["category"][k])],
      rotation=np.asarray(obj["rotation"][k], np.float64),
      translation=np.asarray(obj["translation"][k], np.float64),
      size=np.asarray(obj["size"][k], np.float64)) for k in range(len(obj["object_id"]))]
  nocs, valid = release.nocs_from_raw(example["nocs"])
  has_masks = bool(np.all(obj["has_mask"])) if len(obj["has_mask"]) else True
  return objects, evaluator.FrameMaps(nocs, valid, example["instances"][..., 0], has_masks)


# -- Baselines ---------------------------------------------------------------------


def _baseline_settings(config: ml_collections.ConfigDict) -> str:
  """What the cached statistics depend on (a cache fitted otherwise is refitted)."""
  return json.dumps({"data": config.data.name, "split": config.data.train_split,
                     "frames": config.eval.baseline_frames, "grid": 2 * config.model.roi_size,
                     "image_size": config.input.image_size,
                     "max_instances": config.input.max_instances,
                     "normalization": config.data.nocs_normalization,
                     "batch_size": config.eval.batch_size}, sort_keys=True)


def fit_baselines(config: ml_collections.ConfigDict, workdir: Any) -> baselines_lib.BaselineStats:
  """Fits (or loads the cached) baseline statistics on the training split.

  Every process fits on its shard of the first `eval.baseline_frames` frames; the
  sums are added over processes, so all of them score with the same statistics. The
  cache (`baseline_stats.npz`) records the settings it was fitted with and is refitted
  when they change.
  """
  cache = epath.Path(workdir) / "baseline_stats.npz"
  settings = _baseline_settings(config)
  if cache.exists():
    with cache.open("rb") as f, np.load(f) as data:
      if "settings" in data.files and str(data["settings"]) == settings:
        return baselines_lib.BaselineStats(**{k: data[k] for k in data.files if k != "settings"})
    logging.info("Refitting the baselines: %s was fitted with other settings", cache)
  # The training objects as training sees them (config.input.max_instances per frame);
  # the statistics need no frame's every box.
  it = input_pipeline.create_eval_iterator(config, split=config.data.train_split,
                                           max_instances=config.input.max_instances)
  steps = min(it.num_steps, max(1, config.eval.baseline_frames // it.batch_size))
  sums = baselines_lib.BaselineStats.sums((next(it) for _ in range(steps)), categories.NUM_CATEGORIES,
                            2 * config.model.roi_size)
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
    sums = {k: np.asarray(multihost_utils.process_allgather(v)).sum(0) for k, v in sums.items()}
  stats = baselines_lib.BaselineStats.from_sums(sums)
  if jax.process_index() == 0:
    buffer = io.BytesIO()
    np.savez(buffer, settings=np.asarray(settings), **stats.state_dict())
    cache.write_bytes(buffer.getvalue())
  return stats


# -- Evaluation ------------------------------------------------------------------------


def _gather_states(state: dict) -> list[dict]:
  """Every process's JSON-able accumulator state (process order)."""
  if jax.process_count() == 1:
    return [state]
  from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
  data = np.frombuffer(json.dumps(state).encode(), np.uint8)
  lengths = multihost_utils.process_allgather(np.asarray([len(data)]))
  padded = np.zeros(int(np.max(lengths)), np.uint8)
  padded[:len(data)] = data
  gathered = multihost_utils.process_allgather(padded)
  return [json.loads(bytes(row[:int(n)]).decode())
          for row, n in zip(gathered, np.ravel(lengths))]


def raw_eval_examples(config: ml_collections.ConfigDict, split: str) -> Iterator[dict]:
  """This process's raw (original-resolution) examples of `split`, in eval order."""
  builder = input_pipeline.dataset_builder(config)
  split_name, _, _ = input_pipeline.process_split(builder, split, jax.process_index(),
                                                  jax.process_count())
  ds = builder.as_dataset(split=split_name, shuffle_files=False,
                          read_config=input_pipeline.eval_read_config(config.seed))
  return iter(tfds.as_numpy(ds))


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


def evaluate(config: ml_collections.ConfigDict, predict_fn: Callable[[dict], dict], mesh, *,
             split: str,
             baselines: baselines_lib.BaselineStats | concurrent.futures.Future | None = None,
             predictions_dir: pathlib.Path | None = None,
             visualization_dir: pathlib.Path | None = None) -> dict[str, Any]:
  """Scores `predict_fn` (global batch -> model outputs) on `split`.

  Returns the benchmark metrics (SPEC §5 keys + `per_category`), plus
  `baselines` (same keys) when `baselines` is given (a future of them: waited for once
  the first batches are dispatched).
  """
  settings = eval_config(config)
  oracles = attribution.ORACLES if config.eval.attribution else ()
  names = (("model",) + (baselines_lib.BASELINES if baselines is not None else ())
           + tuple(f"oracle_{o}" for o in oracles))
  accs = {name: evaluator.MetricsAccumulator(settings) for name in names}
  # The attribution's depth columns, of the model and each oracle.
  depth_errors = {name: attribution.DepthErrors() for name in names
                  if oracles and name not in baselines_lib.BASELINES}
  eval_iter = input_pipeline.create_eval_iterator(config, split=split)
  raw = raw_eval_examples(config, split)
  written: dict[str, list[release.Frame]] = {}  # Per subset.
  if predictions_dir is not None and jax.process_count() > 1:
    # Each process writes a release folder of its own frames.
    predictions_dir = predictions_dir / f"process_{jax.process_index()}"
  visualized = 0

  def dispatched() -> Iterator[tuple[dict, dict]]:
    for _ in range(eval_iter.num_steps):
      batch = next(eval_iter)
      yield batch, predict_fn(sharding.make_global_batch(batch, mesh))  # Not waited for.

  for batch, device_outputs in _one_ahead(dispatched()):
    if isinstance(baselines, concurrent.futures.Future):  # Fitted meanwhile (the caller).
      baselines = baselines.result()
    outputs = {k: _local_numpy(v) for k, v in device_outputs.items() if k in _OUTPUT_KEYS}
    per_kind = {"model": outputs}
    for kind in (baselines_lib.BASELINES if baselines is not None else ()):
      per_kind[kind] = baselines_lib.baseline_outputs(
          baselines, batch, kind, config.data.nocs_normalization,
          config.model.localization.mask_threshold)
    for oracle in oracles:
      per_kind[f"oracle_{oracle}"] = attribution.oracle_outputs(
          outputs, batch, oracle, normalization=config.data.nocs_normalization,
          mask_threshold=config.model.localization.mask_threshold,
          min_points=config.model.localization.min_points)
    for kind, errors in depth_errors.items():
      errors.add(per_kind[kind], batch)
    for i in np.nonzero(batch["image_valid"])[0]:
      example = next(raw)
      frame_id = example["frame_id"].decode()
      if batch["frame_id"][i].decode() != frame_id:
        raise RuntimeError(f"eval stream out of order: batch frame {batch['frame_id'][i]!r}, "
                           f"ground truth {frame_id!r}")
      gt_objects, gt_maps = gt_frame(example)
      for kind, out in per_kind.items():
        objects, nocs, instances = outputs_lib.frame_predictions(
            out, batch, example, i, mask_threshold=config.model.localization.mask_threshold,
            map_alignment=config.data.map_alignment)
        pred_maps = evaluator.FrameMaps(nocs, instances > 0, instances)
        accs[kind].add_frame(gt_objects, objects, gt_maps, pred_maps, frame_name=frame_id)
        if kind == "model" and predictions_dir is not None:
          frame = _write_prediction(predictions_dir, example, frame_id, objects, nocs, instances)
          written.setdefault(example["subset"].decode(), []).append(frame)
      if visualization_dir is not None and visualized < config.eval.num_visualizations:
        _write_visualization(visualization_dir / f"{visualized:03d}.png", outputs, batch,
                             example, i, gt_objects, config.model.localization.mask_threshold)
        visualized += 1
  if predictions_dir is not None:
    for subset, frames in written.items():
      release.write_metadata(predictions_dir, subset, split, frames)
  if eval_iter.stats["truncated_objects"]:
    logging.warning("eval %s: %d ground-truth boxes beyond config.eval.max_instances=%d were "
                    "not predicted (scored as misses); 0 predicts every box",
                    split, eval_iter.stats["truncated_objects"], config.eval.max_instances)
  results = {}
  for kind, acc in accs.items():
    merged = evaluator.merge_all(evaluator.MetricsAccumulator.from_state_dict(settings, s)
                                 for s in _gather_states(acc.state_dict()))
    results[kind] = merged.finalize()
  metrics = results["model"]
  if baselines is not None:
    metrics["baselines"] = {k: results[k] for k in baselines_lib.BASELINES}
  if oracles:
    depth = {kind: attribution.DepthErrors.merged(_gather_states(errors.state_dict())).finalize()
             for kind, errors in depth_errors.items()}
    metrics["attribution"] = attribution.table(
        {**metrics, **depth["model"]},
        {o: {**results[f"oracle_{o}"], **depth[f"oracle_{o}"]} for o in oracles})
  return metrics


def _write_prediction(root: pathlib.Path, example, frame_id: str, objects, nocs,
                      instances) -> release.Frame:
  frame = release.Frame(image_name=example["image_name"].decode(), omninocs_name=frame_id,
                        nocs_image_downscale=float(example["nocs_image_downscale"]),
                        intrinsics=np.asarray(example["intrinsics"], np.float64),
                        objects=objects, image_size=tuple(example["image"].shape[:2]))
  release.write_frame_maps(root, frame, release.raw_from_nocs(nocs, instances > 0), instances)
  return frame


def _write_visualization(path: pathlib.Path, outputs, batch, example, index, gt_objects,
                         mask_threshold: float):
  """Input | prediction | ground truth (`visualization.comparison_figure`): each predicted
  object labelled with its category and its 3D IoU with the ground-truth box it was
  queried with."""
  image = example["image"]
  intrinsics = np.asarray(example["intrinsics"], np.float64)
  objects, nocs, instances = outputs_lib.frame_predictions(
      outputs, batch, example, index, mask_threshold=mask_threshold, map_downscale=1.0)
  gt_nocs, gt_valid = release.nocs_from_raw(example["nocs"])
  scale = image.shape[0] // gt_nocs.shape[0]
  gt_nocs = visualization.upscale(gt_nocs, scale)[:image.shape[0], :image.shape[1]]
  gt_valid = visualization.upscale(gt_valid, scale)[:image.shape[0], :image.shape[1]]
  gt_by_id = {o.object_id: o for o in gt_objects}
  labels = {}
  for o in objects:
    gt = gt_by_id.get(o.object_id)
    iou = (box_metrics.exact_iou_3d(o.rotation, o.translation, o.size, gt.rotation,
                                    gt.translation, gt.size) if gt is not None else None)
    labels[o.object_id] = o.category if iou is None else f"{o.category} {iou:.2f}"
  figure = visualization.comparison_figure(
      image, intrinsics, ([dataclasses.asdict(o) for o in objects], nocs, instances > 0),
      ([dataclasses.asdict(o) for o in gt_objects], gt_nocs, gt_valid), labels)
  visualization.write_png(path, figure)


@contextlib.contextmanager
def _local_dir(target: Any):
  """A local folder for the writers that need one (OpenCV's PNGs): `target` itself when
  it is local, else a temporary folder copied to `target` (e.g. `gs://...`) at the end."""
  if target is None or "://" not in str(target):
    yield None if target is None else pathlib.Path(str(target))
    return
  with tempfile.TemporaryDirectory() as tmp:
    yield pathlib.Path(tmp)
    for path in sorted(pathlib.Path(tmp).rglob("*")):
      if path.is_file():
        dest = epath.Path(target) / path.relative_to(tmp).as_posix()
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes(path.read_bytes())


def make_predict_fn(model, state_shardings, mesh) -> Callable[[Any, dict], dict]:
  """Jitted `(params, global batch) -> outputs` (batch-sharded outputs)."""

  def predict(params, batch):
    return model.apply({"params": params}, batch["image"], batch["boxes"], batch["box_valid"],
                       batch["intrinsics"], train=False)

  return jax.jit(predict, in_shardings=(state_shardings.params, None))


def evaluate_checkpoint(config: ml_collections.ConfigDict, workdir: str,
                        step: int | None = None) -> dict[str, Any]:
  """Evaluates checkpoint `step` (default latest) of `workdir`; writes `eval_<step>.json`."""
  workdir = checkpointing.workdir_path(workdir)
  config = input_pipeline.with_data_conventions(config)
  mesh = sharding.make_mesh(config.mesh)
  model, state, state_shardings, _ = checkpointing.restore_state(config, workdir, step, mesh)
  step = int(jax.device_get(state.step))
  predict = make_predict_fn(model, state_shardings, mesh)
  split = config.eval.split
  start = time.time()
  predictions = workdir / f"predictions_{step}" if config.eval.write_predictions else None
  visualizations = workdir / f"eval_{step}_vis" if jax.process_index() == 0 else None
  with (_local_dir(predictions) as predictions_dir, _local_dir(visualizations) as vis_dir,
        concurrent.futures.ThreadPoolExecutor(1) as background):
    baselines = None
    if config.eval.baselines and jax.process_count() == 1:
      # The fit (tf.data and NumPy on the host) runs beside the model's compile and first
      # batches. Not with several processes: its all-gather and the model's collectives
      # could then be issued in a different order on each and deadlock.
      baselines = background.submit(fit_baselines, config, workdir)
    elif config.eval.baselines:
      baselines = fit_baselines(config, workdir)
    metrics = evaluate(
        config, lambda batch: predict(state.params, batch), mesh, split=split,
        baselines=baselines, predictions_dir=predictions_dir, visualization_dir=vis_dir)
    # Next to the scalars in TensorBoard (read back while the folder is still local).
    figures = {f"eval/vis_{p.stem}": visualization.read_png(p)[None]
               for p in sorted(vis_dir.glob("*.png"))} if vis_dir is not None else {}
  # The CPU goes with the figures: their last digits are reproducible only on it.
  metrics = {"step": step, "split": split, "eval_seconds": time.time() - start, **metrics,
             "machine": machine.machine_info()}
  if jax.process_index() == 0:
    # Atomic: the continuous eval takes an existing file as a finished step.
    checkpointing.write_text_atomic(workdir / f"eval_{step}.json", json.dumps(metrics, indent=2))
    writer = metric_writers.create_default_writer(str(workdir / "eval"), asynchronous=False)
    writer.write_scalars(step, {f"eval/{k}": v for k, v in metrics.items()
                                if isinstance(v, (int, float)) and v is not None})
    for oracle, row in metrics.get("attribution", {}).items():
      writer.write_scalars(step, {f"eval_attribution/{oracle}/{k}": v for k, v in row.items()
                                  if isinstance(v, (int, float))})
    if figures:
      writer.write_images(step, figures)
    writer.flush()
  logging.info("Eval at step %d: %s", step, {k: v for k, v in metrics.items()
                                             if not isinstance(v, dict)})
  if "attribution" in metrics:
    logging.info("Attribution at step %d (each row: that quantity from the ground truth):\n%s",
                 step, attribution.format_table(metrics["attribution"]))
  return metrics


def continuous_eval(config: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
  """Evaluates every new checkpoint as it appears; stops after `config.total_steps`.

  A pending step that training has meanwhile deleted (`keep_checkpoints`) is
  skipped with a warning."""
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
      last = evaluate_checkpoint(config, workdir, step)
      deadline = time.time() + config.eval.timeout_secs
    done = [s for s in ckpt.all_steps() if s >= config.total_steps]
    if done and (workdir / f"eval_{max(done)}.json").exists():
      return last
    if time.time() > deadline:
      raise TimeoutError(f"no new checkpoint in {workdir / 'checkpoints'} for "
                         f"{config.eval.timeout_secs}s (config.eval.timeout_secs)")
    time.sleep(config.eval.poll_secs)
