"""The tf.data pipelines and their factories: TFDS by name -> per-process split -> [shuffle]
-> `augmentation.prepare_example` -> batches; the checkpointable `InputIterator`.
"""

import dataclasses
import math
from typing import Any, Callable, Iterator, Mapping

import jax
import ml_collections
import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds

from nocsformer_jax.data import conventions

from nocsformer_jax.input_pipeline import augmentation
from nocsformer_jax.input_pipeline.settings import Params

# Batch entries that stay on the host (strings); everything else goes to devices.
HOST_KEYS = ("frame_id",)
_ENCODED = ("image", "nocs", "instances")
_PREFETCH_BATCHES = 2  # Batches tf.data prepares ahead of the train / eval step.


def encoded_decoders() -> dict[str, Any]:
  return {k: tfds.decode.SkipDecoding() for k in _ENCODED}


def read_config(seed: int) -> tfds.ReadConfig:
  """The deterministic `tfds.ReadConfig` of both iterators (file order fixed, no auto-cache)."""
  options = tf.data.Options()
  options.deterministic = True
  # No auto-cache: each training epoch re-reads the split (partially, at the end).
  return tfds.ReadConfig(shuffle_seed=seed, interleave_cycle_length=1, options=options,
                         try_autocache=False)


def eval_read_config(seed: int) -> tfds.ReadConfig:
  """ReadConfig of `create_eval_iterator`: reading the same split with it (and
  `shuffle_files=False`) yields the raw examples in eval-batch order."""
  return read_config(seed)


def _num_parallel() -> int:
  return tf.data.AUTOTUNE


def process_split(builder: tfds.core.DatasetBuilder, split: str, process_index: int,
                  process_count: int) -> tuple[str, int, int]:
  """(this process's split string, its example count, the max count over processes)."""
  mine = tfds.split_for_jax_process(split, process_index=process_index,
                                    process_count=process_count)
  # The counts of all processes (eval pads every process to the largest).
  splits = tfds.even_splits(split, n=process_count, drop_remainder=False)
  counts = [builder.info.splits[s].num_examples for s in splits]
  return mine, builder.info.splits[mine].num_examples, max(counts)


def _options() -> tf.data.Options:
  options = tf.data.Options()
  options.deterministic = True
  options.experimental_optimization.map_parallelization = True
  # Map parallelism stays at one call per CPU core: with the autotuner on, deleting an
  # iterator waits for the autotuner thread's current period (up to a minute).
  options.autotune.enabled = False
  return options


def train_dataset(raw: tf.data.Dataset, num_examples: int, params: Params, batch_size: int,
                  start_example: int = 0) -> tf.data.Dataset:
  """Infinite training stream of `batch_size` batches starting at example `start_example`.

  Epoch `e` is `raw` shuffled with seed `(params.seed, e)` (buffer
  `params.shuffle_buffer`); example `n` of the stream gets augmentation seed
  `(params.seed, n)`. So the stream depends only on the position.
  """
  if num_examples <= 0:
    raise ValueError("training split is empty")
  start_epoch, within = divmod(int(start_example), num_examples)
  buffer = max(1, min(params.shuffle_buffer, num_examples))

  def epoch(e):
    seed = tf.bitwise.bitwise_xor(tf.cast(params.seed, tf.int64) * 1_000_003, e)
    shuffled = raw.shuffle(buffer, seed=seed, reshuffle_each_iteration=False)
    return shuffled.enumerate().map(lambda i, ex: (e * num_examples + i, ex))

  ds = tf.data.Dataset.range(start_epoch, 2**62).flat_map(epoch)
  ds = ds.skip(within)  # Still-encoded records: cheap.
  ds = ds.map(_without_autograph(lambda i, ex: augmentation.prepare_example(
      i, ex, params, train=True, epoch=i // num_examples)),
              num_parallel_calls=_num_parallel(), deterministic=True)
  ds = ds.batch(batch_size, drop_remainder=True)
  return ds.with_options(_options()).prefetch(_PREFETCH_BATCHES)


def _without_autograph(fn):
  """`fn` traced as written. `prepare_example` is TF ops only (no Python control flow on
  tensors, which would fail to trace here), so AutoGraph's source conversion buys nothing
  and costs seconds at a process's first trace."""
  return tf.autograph.experimental.do_not_convert(fn)


def eval_dataset(raw: tf.data.Dataset, num_examples: int, max_examples: int, params: Params,
                 batch_size: int) -> tuple[tf.data.Dataset, int]:
  """Deterministic eval batches padded to `ceil(max_examples / batch_size)` steps.

  Padding examples are all-zero with `image_valid = False` (and no valid boxes),
  so every process runs the same number of steps.
  """
  num_steps = max(1, math.ceil(max_examples / batch_size))
  ds = raw.enumerate().map(
      _without_autograph(lambda i, ex: augmentation.prepare_example(i, ex, params, train=False)),
      num_parallel_calls=_num_parallel(), deterministic=True)
  pad = num_steps * batch_size - num_examples
  if pad:
    blank = tf.nest.map_structure(lambda s: tf.zeros(s.shape, s.dtype), ds.element_spec)
    ds = ds.concatenate(tf.data.Dataset.from_tensors(blank).repeat(pad))
  ds = ds.batch(batch_size, drop_remainder=True)
  return ds.with_options(_options()).prefetch(_PREFETCH_BATCHES), num_steps


class InputIterator:
  """Iterator of NumPy batches with a checkpointable position.

  `get_state()` returns `{"examples": n}` (examples this process consumed);
  `set_state(state)` rebuilds the stream so the next batch is the one that
  followed position `n`. `stats` accumulates `dropped_objects` (degenerate
  box after augmentation / behind the camera) and `truncated_objects` (beyond
  `max_instances`). Eval iterators also carry `num_steps`.
  """

  def __init__(self, make_dataset: Callable[[int], tf.data.Dataset], batch_size: int,
               num_steps: int | None = None):
    self._make = make_dataset
    self.batch_size = batch_size
    self.num_steps = num_steps
    self._examples = 0
    self._it: Iterator | None = None
    self.stats = {"dropped_objects": 0, "truncated_objects": 0}

  def __iter__(self) -> "InputIterator":
    return self

  def __next__(self) -> dict[str, np.ndarray]:
    if self._it is None:
      self._it = iter(tfds.as_numpy(self._make(self._examples)))
    batch = dict(next(self._it))
    self.stats["dropped_objects"] += int(batch.pop("num_dropped").sum())
    self.stats["truncated_objects"] += int(batch.pop("num_truncated").sum())
    self._examples += self.batch_size
    return batch

  def get_state(self) -> dict[str, int]:
    return {"examples": int(self._examples)}

  def set_state(self, state: Mapping[str, Any]) -> None:
    examples = int(state["examples"])
    if examples < 0 or examples % self.batch_size:
      raise ValueError(f"iterator state {dict(state)} is not a multiple of the per-process "
                       f"batch size {self.batch_size}")
    self._examples = examples
    self._it = None  # Rebuilt lazily at the new position.


def _local_batch_size(global_batch: int, process_count: int) -> int:
  if global_batch % process_count:
    raise ValueError(f"global batch size {global_batch} is not divisible by the "
                     f"{process_count} processes")
  return global_batch // process_count


def dataset_builder(config: ml_collections.ConfigDict, data_dir: str | None = None):
  """The prepared TFDS dataset `config.data.name`, read by name (never imports the builder)."""
  return tfds.builder(config.data.name, data_dir=data_dir or config.data.data_dir)


def with_data_conventions(config: ml_collections.ConfigDict,
                          data_dir: str | None = None) -> ml_collections.ConfigDict:
  """A copy of `config` with the prepared dataset's conventions (`data.conventions`).

  Each subset's NOCS normalisation and map alignment are its record's (`"auto"`),
  the config's explicit value (checked against the record) or its entry in
  `config.data.subset_conventions` (`conventions.resolve_subsets`). The copy's
  `data.subset_conventions` lists every subset (the pipeline reads it per example),
  `data.nocs_normalization` the run's own normalisation (the model's NOCS, the
  losses', the depth solve's) and `data.map_alignment` the run's alignment (the
  predictor's maps); the run's `config.json` holds them, so the predictor and later
  evals use the same ones.

  Raises:
    conventions.ConventionError: no usable record for `auto`, or a contradiction.
  """
  metadata = dataset_builder(config, data_dir).info.metadata
  normalization, alignment, subsets = conventions.resolve_subsets(
      str(config.data.nocs_normalization), str(config.data.map_alignment),
      str(config.data.subset_conventions), conventions.recorded_convention(metadata),
      conventions.recorded_convention(metadata, conventions.ALIGNMENT_METADATA_KEY),
      config.data.name)
  resolved = config.copy_and_resolve_references()
  with resolved.unlocked():
    resolved.data.nocs_normalization = normalization
    resolved.data.map_alignment = alignment
    resolved.data.subset_conventions = conventions.format_subset_conventions(subsets)
  return resolved


def create_train_iterator(config: ml_collections.ConfigDict, *, data_dir: str | None = None,
                          split: str | None = None, process_index: int | None = None,
                          process_count: int | None = None) -> InputIterator:
  """Training iterator over this process's share of `config.data.train_split`.

  Yields process-local batches of `config.batch_size / process_count`
  examples (NumPy; `sharding.make_global_batch` makes them global). Infinite.
  """
  params = Params.from_config(config)
  pi = jax.process_index() if process_index is None else process_index
  pc = jax.process_count() if process_count is None else process_count
  builder = dataset_builder(config, data_dir)
  split_name, count, _ = process_split(builder, split or config.data.train_split, pi, pc)
  batch = _local_batch_size(config.batch_size, pc)
  raw = builder.as_dataset(split=split_name, shuffle_files=False, decoders=encoded_decoders(),
                           read_config=read_config(params.seed))
  return InputIterator(lambda start: train_dataset(raw, count, params, batch, start), batch)


def max_objects_per_frame(builder: tfds.core.DatasetBuilder, split: str) -> int:
  """The most objects any frame of `split` has (all processes get the same number).

  From the build's record (`conventions.MAX_OBJECTS_METADATA_KEY`) when there is
  one, else counted over the split (the maps and images are not decoded).
  """
  metadata = builder.info.metadata
  record = dict(metadata.items()).get(conventions.MAX_OBJECTS_METADATA_KEY) if metadata else None
  if isinstance(record, Mapping) and split in record:
    return int(record[split])
  raw = builder.as_dataset(split=split, shuffle_files=False, decoders=encoded_decoders(),
                           read_config=read_config(0))
  counts = raw.map(lambda ex: tf.shape(ex["objects"]["object_id"])[0],
                   num_parallel_calls=_num_parallel())
  return int(counts.reduce(tf.constant(0, tf.int32), tf.maximum))


def eval_max_instances(config: ml_collections.ConfigDict, builder: tfds.core.DatasetBuilder,
                       split: str) -> int:
  """Boxes per eval example: `config.eval.max_instances`, or with 0 the largest frame of
  `split` (at least `config.input.max_instances`, the shapes training compiled), so the
  eval predicts every ground-truth box (as `predict` + `benchmark` do)."""
  cap = int(config.eval.max_instances)
  if cap > 0:
    return cap
  return max(int(config.input.max_instances), max_objects_per_frame(builder, split))


def create_eval_iterator(config: ml_collections.ConfigDict, *, data_dir: str | None = None,
                         split: str | None = None, batch_size: int | None = None,
                         process_index: int | None = None,
                         process_count: int | None = None,
                         max_instances: int | None = None) -> InputIterator:
  """One deterministic pass over this process's share of the eval split.

  Every process yields exactly `iterator.num_steps` batches of
  `config.eval.batch_size / process_count`; padding examples have
  `image_valid = False`. Examples hold `eval_max_instances` boxes (with
  `config.eval.max_instances = 0`, every box of the largest frame), not
  `config.input.max_instances`: training samples a frame's objects, the eval
  scores them all (`max_instances` overrides both). Iterating again after
  exhaustion needs `set_state({"examples": 0})`.
  """
  pi = jax.process_index() if process_index is None else process_index
  pc = jax.process_count() if process_count is None else process_count
  builder = dataset_builder(config, data_dir)
  split = split or config.eval.split
  if max_instances is None:
    max_instances = eval_max_instances(config, builder, split)
  params = dataclasses.replace(Params.from_config(config), max_instances=int(max_instances))
  split_name, count, max_count = process_split(builder, split, pi, pc)
  batch = _local_batch_size(batch_size or config.eval.batch_size, pc)
  raw = builder.as_dataset(split=split_name, shuffle_files=False, decoders=encoded_decoders(),
                           read_config=read_config(params.seed))
  ds, num_steps = eval_dataset(raw, count, max_count, params, batch)

  def make(start):
    return ds.skip(start // batch)

  return InputIterator(make, batch, num_steps=num_steps)


def raw_eval_examples(config: ml_collections.ConfigDict, split: str) -> Iterator[dict]:
  """This process's raw (original-resolution, decoded) examples of `split`, in the order of
  `create_eval_iterator`'s valid rows (the eval loop's ground truth)."""
  builder = dataset_builder(config)
  split_name, _, _ = process_split(builder, split, jax.process_index(), jax.process_count())
  ds = builder.as_dataset(split=split_name, shuffle_files=False,
                          read_config=eval_read_config(config.seed))
  return iter(tfds.as_numpy(ds))
