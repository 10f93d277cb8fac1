"""Input-pipeline throughput: examples/s at the model resolution vs raw PNG decode.

  python bench/data_pipeline.py [--config=configs/omninocs.py[:ARG]] [--image_size=896]
                                [--data_dir=D --name=omninocs/synthetic]
                                [--batch_size=8 --num_batches=12] [--json=FILE] [--quick]

Without `--data_dir` a small synthetic dataset (`--frames` train frames at
`--source_size`) is built in a temporary folder first (in-process TFDS
builder, no download). Rows of the table:

  raw_png_decode        tf.data reading the same TFDS records and decoding the
                        image, NOCS and instance PNGs (nothing else), parallel map
  pipeline_train        `input_pipeline.create_train_iterator` (decode, random
                        scale/crop, resize/pad to image_size, targets in TF ops),
                        batched, NumPy out
  pipeline_eval         `create_eval_iterator` (no augmentation)
  synthetic_render      `data.synthetic.render_frame` frames/s at source_size
  stage_*               (--stages) pipeline_train with one stage replaced, to split its
                        cost: `no_targets` (targets zeros; the decoded maps still consumed),
                        `no_resize` (resized image zeros), `no_antialias` (plain bilinear)

`ratio` = pipeline_train examples/s / raw_png_decode examples/s. Rates are
measured after two warm-up batches, on whatever CPU cores tf.data gets; the
CPU ms/item column (process CPU time over all threads / items) is the steadier
number on a shared machine.
"""

import contextlib
import json
import pathlib
import sys
import tempfile
import time
import types

from absl import flags
import tensorflow as tf
import tensorflow_datasets as tfds

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import benchlib  # pylint: disable=wrong-import-position

from nocsformer_jax import input_pipeline as ip  # pylint: disable=wrong-import-position
from nocsformer_jax.data import synthetic  # pylint: disable=wrong-import-position
from nocsformer_jax.tools import make_synthetic  # pylint: disable=wrong-import-position


def _config(spec: str, name: str, data_dir: str, image_size: int | None,
            batch_size: int | None):
  """The config `spec` names, reading `name` from `data_dir`, with the bench's overrides."""
  config = benchlib.load_config(spec)
  config.data.name = name
  config.data.data_dir = data_dir
  if image_size:
    config.input.image_size = image_size
  config.input.shuffle_buffer = 64
  if batch_size:
    config.batch_size = batch_size
  config.eval.batch_size = config.batch_size
  return config


def _rate(iterator, batch_size: int, num_batches: int) -> tuple[float, float]:
  """(examples/s wall, CPU ms/example over all threads of this process)."""
  next(iterator)  # Warm-up (graph tracing, buffers).
  next(iterator)
  wall, cpu = time.perf_counter(), time.process_time()
  for _ in range(num_batches):
    next(iterator)
  wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
  n = batch_size * num_batches
  return n / wall, 1000 * cpu / n


def _raw_decode_rate(config, batch_size: int, num_batches: int) -> float:
  builder = tfds.builder(config.data.name, data_dir=config.data.data_dir)
  ds = builder.as_dataset(split=config.data.train_split, decoders=ip.encoded_decoders())

  def decode(ex):
    return (tf.image.decode_image(ex["image"], channels=3, expand_animations=False),
            tf.io.decode_png(ex["nocs"], channels=4, dtype=tf.uint16),
            tf.io.decode_png(ex["instances"], channels=1, dtype=tf.uint16))

  ds = ds.repeat().map(decode, num_parallel_calls=tf.data.AUTOTUNE)
  ds = ds.map(lambda a, b, c: tf.reduce_sum(tf.cast(a[:1, :1], tf.int32)))  # Keep the work.
  ds = ds.batch(batch_size).prefetch(2)
  return _rate(iter(tfds.as_numpy(ds)), batch_size, num_batches)


STAGE_VARIANTS = ("full", "no_targets", "no_resize", "no_antialias")


@contextlib.contextmanager
def _stage_replaced(variant: str):
  """While tracing inside, one stage of `prepare_example` is replaced (bench-only patch)."""
  targets, resize = ip.compute_targets_tf, tf.image.resize

  def zero_targets(**kw):
    out = {k: tf.zeros(shape, dt) for k, (dt, shape) in
           ip.target_signature(kw["params"]).items()}
    # Consume the decoded maps, or tf.data prunes their decoding too.
    # (min(., 0) is 0 for the unsigned maps but, unlike * 0, not folded away.)
    out["num_dropped"] = tf.minimum(tf.cast(kw["nocs_raw"][0, 0, 0], tf.int32) +
                                    tf.cast(kw["instances"][0, 0, 0], tf.int32), 0)
    return out

  if variant == "no_targets":
    ip.compute_targets_tf = zero_targets
  elif variant == "no_resize":
    tf.image.resize = lambda image, size, **kw: tf.zeros(tf.concat([size, [3]], 0), tf.float32)
  elif variant == "no_antialias":
    tf.image.resize = lambda image, size, **kw: resize(image, size, method="bilinear",
                                                       antialias=False)
  elif variant != "full":
    raise ValueError(f"unknown stage variant {variant!r}")
  try:
    yield
  finally:
    ip.compute_targets_tf, tf.image.resize = targets, resize


def _stage_rates(config, batch_size: int, num_batches: int) -> dict:
  rows = {}
  for variant in STAGE_VARIANTS:
    with _stage_replaced(variant):  # The map function is traced when the iterator starts.
      it = ip.create_train_iterator(config)
      rows[f"stage_{variant}"] = _rate(it, batch_size, num_batches)
  return rows


def _render_rate(size: tuple[int, int], n: int = 8) -> tuple[float, float]:
  wall, cpu = time.perf_counter(), time.process_time()
  for i in range(n):
    synthetic.render_frame(synthetic.frame_rng(0, "train", i), size)
  wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
  return n / wall, 1000 * cpu / n


def define_flags() -> types.SimpleNamespace:
  return types.SimpleNamespace(
      data_dir=flags.DEFINE_string("data_dir", None, "Prepared TFDS data_dir."),
      name=flags.DEFINE_string("name", "omninocs/synthetic", "TFDS name in --data_dir."),
      config=flags.DEFINE_string(
          "config", "configs/omninocs.py",
          "Config file[:ARG] (default: the paper settings, S = 56, 16 instances)."),
      image_size=flags.DEFINE_integer("image_size", None, "Default: the config's."),
      batch_size=flags.DEFINE_integer("batch_size", None, "Default: the config's."),
      num_batches=flags.DEFINE_integer("num_batches", 12, "Batches per measure."),
      frames=flags.DEFINE_integer("frames", 48, "Train frames if building."),
      source_size=flags.DEFINE(make_synthetic.ImageSizeParser(), "source_size", "192x256",
                               "Image size of the frames built, N or HxW.",
                               serializer=make_synthetic.ImageSizeSerializer()),
      json=flags.DEFINE_string("json", None, "Also write the numbers here."),
      stages=flags.DEFINE_bool("stages", False, "Also time pipeline_train with one stage "
                               "replaced (stage_* rows)."),
      quick=flags.DEFINE_bool("quick", False, "Seconds-long smoke run: 8 frames of 96 x 128, "
                              "56 px, batch 2, 3 batches."))


def main(args) -> None:
  if args.quick:
    args.frames, args.source_size = 8, (96, 128)
    args.image_size, args.batch_size, args.num_batches = 56, 2, 3

  tmp = None
  data_dir, name = args.data_dir, args.name
  if data_dir is None:
    tmp = tempfile.TemporaryDirectory()
    data_dir = tmp.name
    name = benchlib.build_synthetic_dataset(data_dir, "bench", {"train": args.frames, "val": 4},
                                            args.source_size)
  config = _config(args.config, name, data_dir, args.image_size, args.batch_size)
  b, n, size = config.batch_size, args.num_batches, config.input.image_size

  def eval_rate(cfg):
    it = ip.create_eval_iterator(cfg, split="train")
    if not it.num_steps:
      return float("nan"), float("nan")
    if it.num_steps >= 4:  # One pass holds the 2 warm-up batches and >= 2 measured ones.
      return _rate(it, b, min(n, it.num_steps - 2))

    def passes():  # A short split (--quick): start the pass over (rebuild time included).
      while True:
        yield from it
        it.set_state({"examples": 0})

    return _rate(passes(), b, n)

  rows = {
      "raw_png_decode": _raw_decode_rate(config, b, n),
      "pipeline_train": _rate(ip.create_train_iterator(config), b, n),
      "pipeline_eval": eval_rate(config),
      "synthetic_render": _render_rate(tuple(args.source_size)),
  }
  if args.stages:
    rows.update(_stage_rates(config, b, n))
  ratio = rows["pipeline_train"][0] / rows["raw_png_decode"][0]
  units = {"synthetic_render": "frames/s"}
  params = ip.Params.from_config(config)
  print(f"input pipeline of {args.config} at {size}x{size}, batch {b}, {n} batches, "
        f"targets {params.max_instances} x {params.roi_output_size}^2, "
        f"dataset {name} ({data_dir})")
  print(f"{'measure':<22}{'rate':>10}  {'unit':<11}{'CPU ms/item':>12}")
  for key, (rate, cpu) in rows.items():
    print(f"{key:<22}{rate:>10.2f}  {units.get(key, 'examples/s'):<11}{cpu:>12.2f}")
  print(f"{'ratio train/raw':<22}{ratio:>10.3f}")
  if args.json:
    meta = {"config": args.config, "image_size": size, "batch_size": b,
            "max_instances": params.max_instances, "roi_output_size": params.roi_output_size,
            "num_batches": n, "dataset": name,
            "source_size": list(args.source_size)}
    result = {key: {"rate": rate, "cpu_ms_per_item": cpu} for key, (rate, cpu) in rows.items()}
    meta["machine"] = benchlib.machine_info(("tensorflow", "tensorflow_datasets"))
    pathlib.Path(args.json).write_text(
        json.dumps({**meta, **result, "ratio": ratio}, indent=2) + "\n")
  if tmp is not None:
    tmp.cleanup()


if __name__ == "__main__":
  benchlib.run(main, define_flags)
