"""Training: `train(config, workdir)`, the train loop and the sharded train step;
`train_and_evaluate` (the main job) trains, then evaluates the final checkpoint; `run`
checks the config and dispatches on the command line's `--mode`.

Composes the input pipeline, the model, the losses, the optimizer, the mesh,
the checkpoints and the eval loop.

* The state is created already sharded (`train_state.create_train_state`).
* The step is `jax.jit` with explicit in/out shardings and the state donated.
  Dropout keys are `fold_in(state.rng, step)`, so a resumed run draws the
  same keys as an uninterrupted one.
* A step whose loss or gradient norm is non-finite leaves the state as it was
  (selected on device, no host round trip); the host checks the flags at
  every log step and before every checkpoint, and stops with an error naming
  the first bad step, so the last checkpoint on disk is a good one.
* Restarts resume by themselves: the latest checkpoint in
  `workdir/checkpoints/` restores params, optimizer state, step, RNG, the
  input position and the metrics of the steps since the last log.
* A preemption notice (SIGTERM; `preemption.Notice`) stops every process
  after the same step, with that step's checkpoint whole (`Preempted`); a
  checkpoint or metrics write that fails stops the run naming the path
  (`checkpointing.WriteError`). Either way the same command resumes.
* Metrics go to TensorBoard (clu) and to `workdir/metrics.jsonl`, one JSON
  object per logged step; the terminal gets a progress line (steps/s, ETA).
"""

import json
import time
from typing import Any, Mapping

from absl import logging
from clu import metric_writers
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from etils import epath

from nocsformer_jax import checkpointing
from nocsformer_jax import config_checks
from nocsformer_jax import eval_loop
from nocsformer_jax import input_pipeline
from nocsformer_jax import optim
from nocsformer_jax import preemption
from nocsformer_jax import sharding
from nocsformer_jax import terminal
from nocsformer_jax import train_state as train_state_lib
from nocsformer_jax.data import conventions
from nocsformer_jax.models import registry


class NonFiniteLossError(FloatingPointError):
  """The loss or the gradient norm became NaN/Inf."""


# -- Step ------------------------------------------------------------------------


def make_train_step(config: ml_collections.ConfigDict, model, tx, schedule, state_shardings,
                    batch_shardings):
  """The jitted, sharded train step `(state, batch) -> (state, metrics)`."""

  def train_step(state, batch):
    dropout_rng = jax.random.fold_in(state.rng, state.step)

    def loss_fn(params):
      outputs = model.apply({"params": params}, batch["image"], batch["boxes"],
                            batch["box_valid"], batch["intrinsics"], train=True,
                            rngs={"dropout": dropout_rng})
      return registry.compute_losses(outputs, batch, config)

    (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    grad_norm = optax.global_norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    updated = train_state_lib.apply_gradients(state, grads, tx)
    # A non-finite step keeps the old params/optimizer (but counts the step so
    # the host can name it); the host stops at its next check.
    new_state = jax.tree.map(lambda new, old: jnp.where(finite, new, old), updated, state)
    new_state = new_state.replace(step=state.step + 1)
    metrics = {"train/loss": loss, "train/grad_norm": grad_norm,
               "learning_rate": schedule(state.step), "finite": finite}
    metrics.update({f"train/{k}": v for k, v in terms.items()})
    return new_state, metrics

  replicated = jax.sharding.NamedSharding(batch_shardings["image"].mesh,
                                          jax.sharding.PartitionSpec())
  return jax.jit(train_step, in_shardings=(state_shardings, batch_shardings),
                 out_shardings=(state_shardings, replicated), donate_argnums=(0,))


def batch_shardings_for(batch: Mapping[str, np.ndarray], mesh) -> dict:
  return {k: sharding.batch_sharding(mesh, ndim=np.ndim(v)) for k, v in batch.items()
          if k not in input_pipeline.HOST_KEYS}


# -- Metrics ---------------------------------------------------------------------


class JsonlWriter:
  """One JSON object per logged step in `workdir/metrics.jsonl`.

  A resumed run first drops the records after its checkpoint step (logged by
  the killed run, and logged again now), so every step appears once. The file
  is rewritten whole on each write (object stores such as GCS cannot append;
  one record per log interval keeps it small), through a renamed temporary
  file: a run killed mid-write keeps the previous history.
  """

  def __init__(self, path: epath.Path, enabled: bool, resume_step: int = 0):
    self.path = epath.Path(path)
    self.enabled = enabled
    self._lines: list[str] = []
    if enabled and self.path.exists():
      for line in self.path.read_text().splitlines():
        try:
          if int(json.loads(line)["step"]) <= resume_step:
            self._lines.append(line)
        except (ValueError, KeyError, TypeError):  # A line cut by the kill: dropped.
          continue

  def write(self, step: int, scalars: Mapping[str, float]) -> None:
    if not self.enabled:
      return
    record = {"step": int(step), **{k: float(v) for k, v in scalars.items()}}
    self._lines.append(json.dumps(record))
    checkpointing.write_text_atomic(self.path, "\n".join(self._lines) + "\n")


def _check_finite(history: list[tuple[int, dict]]) -> None:
  for step, metrics in history:
    if not bool(metrics["finite"]):
      raise NonFiniteLossError(
          f"non-finite loss at step {step}: train/loss={float(metrics['train/loss'])}, "
          f"train/grad_norm={float(metrics['train/grad_norm'])}; stopping. The update of "
          f"that step was not applied and no checkpoint after it was written; the "
          f"checkpoints before it (if any were due) stay in the workdir.")


def _mean_metrics(history: list[tuple[int, dict]]) -> dict[str, float]:
  fetched = jax.device_get([m for _, m in history])
  keys = [k for k in fetched[0] if k != "finite"]
  return {k: float(np.mean([m[k] for m in fetched])) for k in keys}


# -- Loop ------------------------------------------------------------------------

# The terminal's progress line at most this often (and at the last step): a run's terminal
# stays readable at any step rate; metrics.jsonl and TensorBoard keep every logged step.
PROGRESS_INTERVAL_SECS = 30.0


# The checkpoint's input item also holds the metrics of the steps since the last log, so the
# first record after a resume is the mean over the same steps as in an uninterrupted run.
_UNLOGGED = "unlogged_metrics"


def _unlogged(history: list[tuple[int, dict]]) -> list[dict]:
  """`history` (checked finite) as JSON records: `{"step": s, name: value}`."""
  fetched = jax.device_get([m for _, m in history])
  return [{"step": int(step), **{k: float(v) for k, v in m.items() if k != "finite"}}
          for (step, _), m in zip(history, fetched)]


def _history(records: list[dict]) -> list[tuple[int, dict]]:
  # float32, as the step returned them: the mean is over the very same values.
  return [(int(r["step"]), {**{k: np.float32(v) for k, v in r.items() if k != "step"},
                            "finite": True}) for r in records]


def _train_loop(config, state, state_shardings, model, tx, schedule, mesh, train_iter, ckpt,
                writer, jsonl, start_step: int, notice: preemption.Notice,
                history: list[tuple[int, dict]]) -> dict[str, float]:
  """Steps `start_step + 1 .. total_steps`; returns the last logged scalars.

  `history`: the steps since the last log (restored from the checkpoint). Stops after the
  step every process agrees on when a preemption notice comes, once its checkpoint is
  whole (`preemption.Preempted`).
  """
  train_step = None
  # Sets the sync manager's step counter: a notice that came while the run was starting up
  # is answered at the first step, not at a step the loop has already passed.
  notice.reached(start_step, ckpt)
  last = {}
  window_start, window_steps = time.time(), 0
  # (step, time) of this process's first log: the ETA's rate is measured from there, after
  # the step's compile.
  first_log = None
  last_progress = -float("inf")
  for step in range(start_step + 1, config.total_steps + 1):
    batch = next(train_iter)
    global_batch = sharding.make_global_batch(batch, mesh)
    if train_step is None:
      train_step = make_train_step(config, model, tx, schedule, state_shardings,
                                   batch_shardings_for(global_batch, mesh))
    state, metrics = train_step(state, global_batch)
    history.append((step, metrics))
    window_steps += 1
    log_now = step % config.log_train_steps == 0 or step == config.total_steps
    preempted = notice.reached(step, ckpt)
    save_now = preempted or ckpt.should_save(step) or step == config.total_steps
    if log_now or save_now:
      _check_finite(history)
    if log_now:
      scalars = _mean_metrics(history)
      now = time.time()
      scalars["steps_per_sec"] = window_steps / max(now - window_start, 1e-9)
      writer.write_scalars(step, scalars)
      jsonl.write(step, scalars)
      eta = None
      if first_log is None:
        first_log = (step, now)
      elif step > first_log[0]:
        eta = (config.total_steps - step) * (now - first_log[1]) / (step - first_log[0])
      if now - last_progress >= PROGRESS_INTERVAL_SECS or step == config.total_steps:
        logging.info(terminal.progress_line(step, config.total_steps, scalars["train/loss"],
                                            scalars["steps_per_sec"], eta))
        last_progress = now
      last = scalars
      history, window_start, window_steps = [], time.time(), 0
    if save_now:
      ckpt.save(step, state, {**train_iter.get_state(), _UNLOGGED: _unlogged(history)},
                force=True)
    if preempted and step < config.total_steps:
      ckpt.wait_until_finished()  # Whole on every process before anyone exits.
      raise preemption.Preempted(preemption.stopped_message(step))
  return last


def train(config: ml_collections.ConfigDict, workdir: str,
          notice: preemption.Notice | None = None) -> dict[str, Any]:
  """Trains to `config.total_steps` (resuming from `workdir`); returns the last metrics.

  `notice`: the run's preemption notice (None: one of its own, for this call).

  Raises:
    preemption.Preempted: a notice came; the checkpoint of the step it stopped at is whole.
    checkpointing.WriteError: a checkpoint or a metrics file could not be written.
  """
  if notice is None:
    with preemption.Notice() as own:
      return train(config, workdir, own)
  workdir = checkpointing.workdir_path(workdir)
  logging.info("Process %d/%d, local devices %s, global devices %d", jax.process_index(),
               jax.process_count(), jax.local_devices(), jax.device_count())
  mesh = sharding.make_mesh(config.mesh)
  local_batch = sharding.check_batch_divisible(config.batch_size, mesh)
  input_pipeline.ensure_dataset(config, stop=notice.received)
  # Before config.json is written: the run records the convention it trains with.
  try:
    config = input_pipeline.with_data_conventions(config)
  except conventions.ConventionError as e:
    raise config_checks.SetupError(str(e)) from None
  tx, schedule = optim.make_optimizer(config)
  model = registry.build_model(config)
  state, state_shardings = train_state_lib.create_train_state(config, model, tx, mesh)
  workdir.mkdir(parents=True, exist_ok=True)  # Only once the run can start: nothing is left.
  logging.info("NOCS normalisation: %s; map pixel alignment: %s",
               config.data.nocs_normalization, config.data.map_alignment)
  logging.info("Mesh %s; global batch %d (%d per process)", dict(mesh.shape), config.batch_size,
               local_batch)

  config_file = workdir / checkpointing.CONFIG_FILE
  sharding.wait_for_processes("train_start")  # Before the first collective (Orbax's).
  ckpt = checkpointing.Checkpointer(workdir, save_every=config.ckpt_steps,
                                    keep=config.keep_checkpoints)
  resuming_from = ckpt.latest_step()
  if resuming_from is not None and config_file.exists():
    # Before anything is overwritten: a different model must not clobber the config the
    # saved checkpoints need (the eval loop and the predictor rebuild the model from it).
    saved = config_file.read_text()
    changes = checkpointing.check_resume_config(config, saved, str(workdir))
    for change in changes:
      logging.warning("Resuming (latest saved step %d) with a changed config: %s", resuming_from,
                      change)
    if changes and jax.process_index() == 0:  # Kept: what the earlier steps were trained with.
      (workdir / f"config.before_step_{resuming_from}.json").write_text(saved)
  if jax.process_index() == 0:
    # The predictor and the eval loop rebuild the model from this file.
    checkpointing.write_text_atomic(config_file, config.to_json_best_effort(indent=2))
  logging.info("Parameters per part: %s", registry.param_counts(state.params))

  train_iter = input_pipeline.create_train_iterator(config)
  restored = ckpt.restore(sharding.abstract_with_shardings(state, state_shardings))
  history = []
  if restored is not None:
    state, input_state = restored
    history = _history(input_state.pop(_UNLOGGED, []))
    train_iter.set_state(input_state)
    logging.info("Resumed from step %d (input position %s)", int(state.step), input_state)
  start_step = int(jax.device_get(state.step))

  is_chief = jax.process_index() == 0
  writer = metric_writers.create_default_writer(str(workdir), just_logging=not is_chief)
  jsonl = JsonlWriter(workdir / "metrics.jsonl", enabled=is_chief, resume_step=start_step)
  try:
    last = _train_loop(config, state, state_shardings, model, tx, schedule, mesh, train_iter,
                       ckpt, writer, jsonl, start_step, notice, history)
  finally:
    # Waits for in-flight saves, so the last checkpoint is whole even when the
    # loop stops with an error.
    ckpt.close()
    writer.flush()
  if start_step >= config.total_steps:
    logging.info("Already trained to step %d; nothing to do.", start_step)
  return {"step": config.total_steps, **last, "dropped_objects":
          train_iter.stats["dropped_objects"]}


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str,
                       notice: preemption.Notice | None = None) -> dict[str, Any]:
  """Trains, then evaluates the final checkpoint; returns `{"train": ..., "eval": ...}`."""
  if notice is None:
    with preemption.Notice() as own:
      return train_and_evaluate(config, workdir, own)
  train_metrics = train(config, workdir, notice)
  eval_metrics = eval_loop.evaluate_checkpoint(config, workdir, step=config.total_steps,
                                               stop=notice.received)
  if jax.process_index() == 0:
    logging.info(terminal.files_summary(checkpointing.workdir_path(workdir), config.total_steps))
  return {"train": train_metrics, "eval": eval_metrics}


MODES = ("train", "eval", "train_and_eval")


def run(config: ml_collections.ConfigDict, workdir: str, mode: str = "train_and_eval",
        eval_step: int | None = None) -> dict[str, Any]:
  """The command line's job: config check, multi-host init, then train / eval / both.

  `mode` "eval" evaluates checkpoint `eval_step` of `workdir`, or every checkpoint as it
  appears (`eval_step` None).

  Raises:
    config_checks.ConfigError: config values no run can use, or (`SetupError`) a run that
      cannot start here: a workdir that is a file, an `eval_step` that was never saved.
  """
  if mode not in MODES:
    raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")
  config_checks.check_config(config)
  path = checkpointing.workdir_path(workdir)
  if path.exists() and not path.is_dir():
    raise config_checks.SetupError(f"--workdir={workdir} exists and is not a directory; give "
                                   "a new or an existing run's folder")
  sharding.initialize_multihost(config)
  with preemption.Notice() as notice:
    if mode == "train":
      return train(config, workdir, notice)
    if mode == "train_and_eval":
      return train_and_evaluate(config, workdir, notice)
    if eval_step is None:
      return eval_loop.continuous_eval(config, workdir, stop=notice.received)
    saved = checkpointing.saved_steps(workdir)
    if eval_step not in saved:
      raise config_checks.SetupError(
          f"--eval_step={eval_step}: no checkpoint of that step in {path / 'checkpoints'}; "
          f"saved steps: {', '.join(map(str, saved)) if saved else 'none'}")
    return eval_loop.evaluate_checkpoint(config, workdir, step=eval_step, stop=notice.received)
