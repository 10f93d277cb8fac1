"""Training: `train_and_evaluate(config, workdir)` and the sharded train step.

Composes the input pipeline, the model, the losses, the optimizer, the mesh
and the checkpoints; `main.py` only parses flags and calls `run`.

* The state is created already sharded: shapes from `jax.eval_shape`,
  shardings from `config.partition_rules`, `jax.jit(init, out_shardings=...)`.
* The step is `jax.jit` with explicit in/out shardings and the state donated.
  Dropout keys are `fold_in(state.rng, step)`, so a resumed run draws the
  same keys as an uninterrupted one.
* A step whose loss or gradient norm is non-finite leaves the state as it was
  (selected on device, no host round trip); the host checks the flags at
  every log step and before every checkpoint, and stops with an error naming
  the first bad step, so the last checkpoint on disk is a good one.
* Restarts resume by themselves: the latest checkpoint in
  `workdir/checkpoints/` restores params, optimizer state, step, RNG and the
  input position.
* Metrics go to TensorBoard (clu) and to `workdir/metrics.jsonl`, one JSON
  object per logged step.
"""

import json
import math
import os
import pathlib
import subprocess
import sys
import time
from typing import Any, Mapping

from absl import logging
from clu import metric_writers
from clu import periodic_actions
import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import tensorflow_datasets as tfds
from etils import epath

from nocsformer_jax import checkpointing
from nocsformer_jax import input_pipeline
from nocsformer_jax import losses
from nocsformer_jax import optim
from nocsformer_jax import sharding
from nocsformer_jax import train_state as train_state_lib
from nocsformer_jax.data import conventions
from nocsformer_jax.models import nocsformer as nocsformer_lib


class NonFiniteLossError(FloatingPointError):
  """The loss or the gradient norm became NaN/Inf."""


# -- State -----------------------------------------------------------------------


def init_params(config: ml_collections.ConfigDict, model, rng: jax.Array) -> Any:
  """Random-init params (`init_from` is applied afterwards, outside jit)."""
  variables = nocsformer_lib.init_variables(model, rng, 1, config.input.image_size,
                                            config.input.max_instances)
  return flax.core.unfreeze(variables["params"])


def _state_init_fn(config: ml_collections.ConfigDict, model, tx):
  def init(rng):
    params_rng, state_rng = jax.random.split(rng)
    params = init_params(config, model, params_rng)
    return train_state_lib.create_train_state(params, tx, state_rng)
  return init


def abstract_train_state(config: ml_collections.ConfigDict, model, tx, mesh):
  """`(abstract state with shardings, shardings)`, nothing materialised (for restores)."""
  abstract = jax.eval_shape(_state_init_fn(config, model, tx), jax.random.PRNGKey(config.seed))
  shardings = sharding.tree_shardings(abstract, mesh, config.partition_rules)
  return sharding.abstract_with_shardings(abstract, shardings), shardings


def create_train_state(config: ml_collections.ConfigDict, model, tx, mesh):
  """Creates the sharded `TrainState`; returns `(state, state_shardings)`."""
  state, shardings = sharding.create_sharded(_state_init_fn(config, model, tx),
                                             jax.random.PRNGKey(config.seed), mesh=mesh,
                                             rules=config.partition_rules)
  if config.model.backbone.init_from:
    params = checkpointing.load_backbone_params(state.params, config.model.backbone.init_from)
    # The backbone is frozen (no optimizer state), so only the params change.
    state = state.replace(params=jax.device_put(params, shardings.params))
    logging.info("Backbone initialised from %s", config.model.backbone.init_from)
  return state, shardings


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
      return losses.compute_losses(outputs, batch, config)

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


def workdir_path(workdir: str | os.PathLike) -> epath.Path:
  """The workdir as an absolute `epath.Path`: local folders (relative ones from the current
  folder) and object stores (`gs://bucket/run`) alike (`pathlib` would collapse `gs://` to
  `gs:/`)."""
  return checkpointing.absolute_path(workdir)


# Config subtrees that fix the checkpoint's contents: a workdir's checkpoints can only be
# resumed by a config that agrees on them.
_STATE_DEFINING = ("model.",)
_ABSENT = "<absent>"


def check_resume_config(config: ml_collections.ConfigDict, saved_json: str, where: str) -> list[str]:
  """Keys (`a.b: old -> new`) where `config` differs from the run's saved config.

  Raises:
    ValueError: naming the keys, when one that defines the checkpoint (`model.*`)
      differs: resuming would fail on the shapes (or, worse, restore into a different
      model). Use a fresh workdir for a different model.
  """
  old = flax.traverse_util.flatten_dict(json.loads(saved_json), sep=".")
  new = flax.traverse_util.flatten_dict(json.loads(config.to_json_best_effort()), sep=".")
  changed, fatal = [], []
  for key in sorted(set(old) | set(new)):
    if old.get(key, _ABSENT) == new.get(key, _ABSENT):
      continue
    change = f"{key}: {old.get(key, _ABSENT)!r} -> {new.get(key, _ABSENT)!r}"
    changed.append(change)
    # A key only one side has was added or removed by a code change since the run was
    # saved (new keys default to the old behaviour, inference.ADDED_CONFIG_KEYS): logged only.
    if key.startswith(_STATE_DEFINING) and key in old and key in new:
      fatal.append(change)
  if fatal:
    raise ValueError(f"{where} holds checkpoints of another model; the config differs in "
                     f"{'; '.join(fatal)}. Resume with the saved config or use a new workdir.")
  return changed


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


# -- Dataset ---------------------------------------------------------------------


def default_builder_dir() -> pathlib.Path:
  """`datasets/omninocs` of this checkout (the TFDS builder lives outside the package)."""
  return pathlib.Path(__file__).resolve().parents[1] / "datasets" / "omninocs"


def split_dataset_name(full_name: str) -> tuple[str, str, str]:
  """TFDS `name[/config][:version]` -> `(name, config, version)` ('' where absent)."""
  name_and_config, _, version = full_name.partition(":")
  name, _, builder_config = name_and_config.partition("/")
  return name, builder_config, version


def _builds_without_manual_data(builder_config: str) -> bool:
  """Whether the named builder config generates its data (synthetic) rather than reading
  a manual download; custom JSON configs say so with `"synthetic": true`."""
  if builder_config.lstrip().startswith("{"):
    try:
      return bool(json.loads(builder_config).get("synthetic"))
    except (json.JSONDecodeError, AttributeError):
      return False
  return builder_config.startswith("synthetic")


def _last_error_line(stderr: str) -> str:
  """The exception line of a Python traceback in `stderr` (else its last line)."""
  lines = [line.strip() for line in stderr.splitlines() if line.strip()]
  errors = [line for line in lines if ": " in line and line.split(":", 1)[0].endswith(
      ("Error", "Exception", "BadFrame"))]
  return (errors or lines or ["(no output)"])[-1]


def ensure_dataset(config: ml_collections.ConfigDict) -> None:
  """Builds the TFDS dataset with the `tfds build` CLI when it is absent.

  The library reads prepared datasets by name; it never imports the builder
  (SPEC §8), so building goes through the command line, exactly as a user
  would run it. Only the synthetic config can be built without manual data.
  A version in the name (`omninocs/synthetic:1.1.0`) must be the one prepared:
  an older build in the same data_dir is then rebuilt, not silently read.
  """
  name, builder_config, version = split_dataset_name(config.data.name)
  # TFDS's own default ($TFDS_DATA_DIR, else ~/tensorflow_datasets): where tfds.builder reads.
  data_dir = config.data.data_dir or tfds.core.constants.get_default_data_dir()
  prepared = lambda: list(epath.Path(data_dir, name, builder_config).glob(
      f"{version or '*'}/dataset_info.json"))
  if prepared():
    return
  how = (f"`tfds build datasets/omninocs --config={builder_config} --data_dir={data_dir}"
         + ("" if _builds_without_manual_data(builder_config) else " --manual_dir=MANUAL") + "`")
  if not config.data.build_if_missing:
    raise SetupError(f"dataset {config.data.name} is not prepared in {data_dir}; run {how}")
  if not _builds_without_manual_data(builder_config):
    manual = config.data.manual_dir
    if not manual:
      raise SetupError(
          f"dataset {config.data.name} is not prepared in {data_dir} and needs the OmniNOCS "
          "release: pass --config.data.manual_dir=MANUAL (MANUAL/omninocs/ holds the "
          "annotations, MANUAL/images/<subset>/ the source images; datasets/omninocs/README.md), "
          f"or build it first with {how}; --config=configs/omninocs.py:synthetic needs no data")
    if not epath.Path(manual, "omninocs").is_dir():
      raise SetupError(f"--config.data.manual_dir={manual}: {manual}/omninocs/ does not exist "
                       "(it must hold the release's *_metadata.json files and maps; "
                       "datasets/omninocs/README.md)")
  builder_dir = config.data.builder_dir or str(default_builder_dir())
  command = [sys.executable, "-m", "tensorflow_datasets.scripts.cli.main", "build", builder_dir,
             f"--data_dir={data_dir}"]
  if builder_config:
    command.append(f"--config={builder_config}")
  if config.data.manual_dir:
    command.append(f"--manual_dir={config.data.manual_dir}")
  logging.info("Building %s: %s", config.data.name, " ".join(command))
  if jax.process_index() == 0:
    result = subprocess.run(command, check=False, stderr=subprocess.PIPE, text=True)
    if result.returncode != 0:
      sys.stderr.write(result.stderr)  # The build's own log, then the one line that matters.
      raise SetupError(f"building {config.data.name} failed (`{' '.join(command)}` exited "
                       f"{result.returncode}): {_last_error_line(result.stderr)}")
    if not prepared():
      raise SetupError(f"`{' '.join(command)}` did not prepare {config.data.name} in "
                       f"{data_dir} (the builder in {builder_dir} makes another version?)")
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
    multihost_utils.sync_global_devices("dataset_built")


# -- Loop ------------------------------------------------------------------------


def _train_loop(config, state, state_shardings, model, tx, schedule, mesh, train_iter, ckpt,
                writer, jsonl, progress, start_step: int) -> dict[str, float]:
  """Steps `start_step + 1 .. total_steps`; returns the last logged scalars."""
  train_step = None
  history: list[tuple[int, dict]] = []
  last = {}
  window_start, window_steps = time.time(), 0
  for step in range(start_step + 1, config.total_steps + 1):
    batch = next(train_iter)
    global_batch = sharding.make_global_batch(batch, mesh)
    if train_step is None:
      train_step = make_train_step(config, model, tx, schedule, state_shardings,
                                   batch_shardings_for(global_batch, mesh))
    state, metrics = train_step(state, global_batch)
    history.append((step, metrics))
    window_steps += 1
    progress(step)
    log_now = step % config.log_train_steps == 0 or step == config.total_steps
    if log_now or ckpt.should_save(step):
      _check_finite(history)
    if log_now:
      scalars = _mean_metrics(history)
      scalars["steps_per_sec"] = window_steps / max(time.time() - window_start, 1e-9)
      writer.write_scalars(step, scalars)
      jsonl.write(step, scalars)
      last = scalars
      history, window_start, window_steps = [], time.time(), 0
    ckpt.save(step, state, train_iter.get_state(), force=step == config.total_steps)
  return last


def train(config: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
  """Trains to `config.total_steps` (resuming from `workdir`); returns the last metrics."""
  workdir = workdir_path(workdir)
  logging.info("Process %d/%d, local devices %s, global devices %d", jax.process_index(),
               jax.process_count(), jax.local_devices(), jax.device_count())
  ensure_dataset(config)
  # Before config.json is written: the run records the convention it trains with.
  try:
    config = input_pipeline.with_data_conventions(config)
  except conventions.ConventionError as e:
    raise SetupError(str(e)) from None
  workdir.mkdir(parents=True, exist_ok=True)  # Only once the run can start: nothing is left.
  logging.info("NOCS normalisation: %s; map pixel alignment: %s",
               config.data.nocs_normalization, config.data.map_alignment)
  mesh = sharding.make_mesh(config.mesh)
  local_batch = sharding.check_batch_divisible(config.batch_size, mesh)
  logging.info("Mesh %s; global batch %d (%d per process)", dict(mesh.shape), config.batch_size,
               local_batch)

  config_file = workdir / checkpointing.CONFIG_FILE
  ckpt = checkpointing.Checkpointer(workdir, save_every=config.ckpt_steps,
                                    keep=config.keep_checkpoints)
  resuming_from = ckpt.latest_step()
  if resuming_from is not None and config_file.exists():
    # Before anything is overwritten: a different model must not clobber the config the
    # saved checkpoints need (the eval loop and the predictor rebuild the model from it).
    saved = config_file.read_text()
    changes = check_resume_config(config, saved, str(workdir))
    for change in changes:
      logging.warning("Resuming (latest saved step %d) with a changed config: %s", resuming_from,
                      change)
    if changes and jax.process_index() == 0:  # Kept: what the earlier steps were trained with.
      (workdir / f"config.before_step_{resuming_from}.json").write_text(saved)
  if jax.process_index() == 0:
    # The predictor and the eval loop rebuild the model from this file.
    checkpointing.write_text_atomic(config_file, config.to_json_best_effort(indent=2))
  model = nocsformer_lib.build_model(config.model)
  tx, schedule = optim.make_optimizer(config)
  state, state_shardings = create_train_state(config, model, tx, mesh)
  logging.info("Parameters per part: %s", nocsformer_lib.param_counts(state.params))

  train_iter = input_pipeline.create_train_iterator(config)
  restored = ckpt.restore(sharding.abstract_with_shardings(state, state_shardings))
  if restored is not None:
    state, input_state = restored
    train_iter.set_state(input_state)
    logging.info("Resumed from step %d (input position %s)", int(state.step), input_state)
  start_step = int(jax.device_get(state.step))

  is_chief = jax.process_index() == 0
  writer = metric_writers.create_default_writer(str(workdir), just_logging=not is_chief)
  jsonl = JsonlWriter(workdir / "metrics.jsonl", enabled=is_chief, resume_step=start_step)
  progress = periodic_actions.ReportProgress(num_train_steps=config.total_steps, writer=writer,
                                             every_steps=config.log_train_steps)
  try:
    last = _train_loop(config, state, state_shardings, model, tx, schedule, mesh, train_iter,
                       ckpt, writer, jsonl, progress, start_step)
  finally:
    # Waits for in-flight saves, so the last checkpoint is whole even when the
    # loop stops with an error.
    ckpt.close()
    writer.flush()
  if start_step >= config.total_steps:
    logging.info("Already trained to step %d; nothing to do.", start_step)
  return {"step": config.total_steps, **last, "dropped_objects":
          train_iter.stats["dropped_objects"]}


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
  """Trains, then evaluates the final checkpoint; returns `{"train": ..., "eval": ...}`."""
  from nocsformer_jax import eval_loop  # pylint: disable=g-import-not-at-top
  train_metrics = train(config, workdir)
  eval_metrics = eval_loop.evaluate_checkpoint(config, workdir, step=config.total_steps)
  return {"train": train_metrics, "eval": eval_metrics}


class ConfigError(ValueError):
  """Config values no run can use; the message lists every one."""


class SetupError(ConfigError):
  """The run cannot start here (workdir, dataset); the message says what to do."""


def check_config(config: ml_collections.ConfigDict) -> None:
  """Refuses values that would otherwise fail deep inside JAX / tf.data, or exit 0 having
  done nothing (`total_steps=-1`), before the workdir is touched.

  Raises:
    ConfigError: naming each bad field and its value.
  """
  problems = []

  def need(ok: bool, field: str, value: Any, rule: str) -> None:
    if not ok:
      problems.append(f"config.{field}={value!r} {rule}")

  counts = {"batch_size": config.batch_size, "ckpt_steps": config.ckpt_steps,
            "log_train_steps": config.log_train_steps,
            "input.max_instances": config.input.max_instances,
            "eval.batch_size": config.eval.batch_size, "model.roi_size": config.model.roi_size}
  for field, value in counts.items():
    need(isinstance(value, int) and value > 0, field, value, "must be a positive integer")
  need(isinstance(config.total_steps, int) and config.total_steps >= 0, "total_steps",
       config.total_steps, "must be an integer >= 0")
  size = config.input.image_size
  need(isinstance(size, int) and size > 0 and size % 14 == 0, "input.image_size", size,
       "must be a positive multiple of the 14-pixel patch")
  need(config.data.nocs_normalization in conventions.CHOICES, "data.nocs_normalization",
       config.data.nocs_normalization, f"must be one of {conventions.CHOICES}")
  cap = config.eval.max_instances
  need(isinstance(cap, int) and not isinstance(cap, bool) and cap >= 0, "eval.max_instances",
       cap, "must be an integer >= 0 (0: every box of the largest eval frame)")
  need(config.data.map_alignment in conventions.ALIGNMENT_CHOICES, "data.map_alignment",
       config.data.map_alignment, f"must be one of {conventions.ALIGNMENT_CHOICES}")
  need(not (config.eval.attribution and config.model.kind != "nocsformer"),
       "eval.attribution", config.eval.attribution,
       "needs model.kind='nocsformer' (the oracles recompose its NOCS-based boxes)")
  robust = config.loss.ss_robust_px
  need(isinstance(robust, (int, float)) and math.isfinite(robust) and robust >= 0,
       "loss.ss_robust_px", robust, "must be finite and >= 0 (0: the plain distance)")
  turns = config.loss.symmetry_turns
  need(isinstance(turns, int) and not isinstance(turns, bool) and turns >= 2 and turns % 2 == 0,
       "loss.symmetry_turns", turns, "must be an even integer >= 2 (it includes the half turn)")
  need(not (config.loss.symmetry and config.model.kind != "nocsformer"), "loss.symmetry",
       config.loss.symmetry, "needs model.kind='nocsformer' (it picks the turn by the NOCS loss)")
  lr = config.optim.learning_rate
  need(isinstance(lr, (int, float)) and math.isfinite(lr) and lr >= 0, "optim.learning_rate",
       lr, "must be finite and >= 0")
  backbone = config.model.backbone
  if backbone.frozen and not backbone.init_from and not backbone.allow_random_frozen:
    problems.append(
        "config.model.backbone.frozen=True without init_from would train the heads on a "
        "random DINOv2: convert the official weights with `python -m "
        f"nocsformer_jax.tools.convert_dinov2 --input=dinov2_{backbone.variant}_pretrain.pth "
        f"--output=DIR` and pass --config.model.backbone.init_from=DIR "
        "(or --config.model.backbone.allow_random_frozen=True to mean it)")
  if problems:
    raise ConfigError("; ".join(problems))


def run(config: ml_collections.ConfigDict, workdir: str, mode: str = "train_and_eval",
        eval_step: int | None = None) -> dict[str, Any]:
  """What `main.py` calls: config check, multi-host init, then train / eval / both."""
  check_config(config)
  path = workdir_path(workdir)
  if path.exists() and not path.is_dir():
    raise SetupError(f"--workdir={workdir} exists and is not a directory; give a new or an "
                     "existing run's folder")
  sharding.initialize_multihost(config)
  if mode == "train":
    return train(config, workdir)
  if mode == "eval":
    from nocsformer_jax import eval_loop  # pylint: disable=g-import-not-at-top
    if eval_step is not None:
      return eval_loop.evaluate_checkpoint(config, workdir, step=eval_step)
    return eval_loop.continuous_eval(config, workdir)
  if mode == "train_and_eval":
    return train_and_evaluate(config, workdir)
  raise ValueError(f"unknown mode {mode!r}; expected train, eval or train_and_eval")
