"""One training / eval example in TF ops: random scale and crop (paper appendix C.1), the
per-epoch object selection, and `prepare_example` (decode -> augment -> targets).

Every random draw is a stateless function of `(config.seed, global example index)`
(`augmentation_params`), the object selection of `(seed, frame, epoch)`: the stream is a
pure function of the position, which is what makes resumption exact.
"""

from typing import Any, Mapping

import tensorflow as tf


from nocsformer_jax.input_pipeline import targets
from nocsformer_jax.input_pipeline.settings import Params

_AUG_STREAMS = 2  # Scale, crop.
# Offsets the seed of the object order (`selection_keys`), which is keyed by
# frame, not by example index, so the streams above are unchanged.
_SELECTION_STREAM = 7919


def augmentation_params(index: tf.Tensor, height: tf.Tensor, width: tf.Tensor, params: Params,
                        train: bool) -> dict[str, tf.Tensor]:
  """Scale, crop offset and visible extent of one example (stateless in `index`).

  Returns:
    Dict with `size` (nh, nw) int32, `scale` (sx, sy) float64, `offset`
    (ox, oy) int32, `visible` (vw, vh) int32 and `seeds` (`_AUG_STREAMS`, 2).
  """
  seed = tf.stack([tf.cast(params.seed, tf.int64), tf.cast(index, tf.int64)])
  seeds = tf.random.experimental.stateless_split(seed, num=_AUG_STREAMS)
  canvas = params.image_size
  h = tf.cast(height, tf.float64)
  w = tf.cast(width, tf.float64)
  base = canvas / tf.maximum(h, w)
  if train:
    lo, hi = params.scale_range
    s_aug = tf.random.stateless_uniform([], seeds[0], lo, hi, dtype=tf.float64)
  else:
    s_aug = tf.constant(1.0, tf.float64)
  nh = tf.maximum(tf.cast(tf.round(base * s_aug * h), tf.int32), 1)
  nw = tf.maximum(tf.cast(tf.round(base * s_aug * w), tf.int32), 1)
  if train:
    u = tf.random.stateless_uniform([2], seeds[1], dtype=tf.float64)
    slack = tf.cast(tf.maximum(tf.stack([nw, nh]) - canvas, 0), tf.float64)
    offset = tf.cast(tf.floor(u * (slack + 1.0)), tf.int32)  # Integer in [0, slack].
    offset = tf.minimum(offset, tf.cast(slack, tf.int32))
  else:
    offset = tf.zeros([2], tf.int32)
  visible = tf.minimum(tf.stack([nw, nh]) - offset, canvas)
  scale = tf.stack([tf.cast(nw, tf.float64) / w, tf.cast(nh, tf.float64) / h])
  return {"size": tf.stack([nh, nw]), "scale": scale, "offset": offset, "visible": visible,
          "seeds": seeds}


def selection_keys(frame_id: tf.Tensor, num_objects: tf.Tensor, epoch: tf.Tensor,
                   params: Params) -> tf.Tensor:
  """`(N,)` keys choosing which of a crowded frame's objects train in `epoch` (smallest first).

  A fixed random order of the frame's objects (seeded by `params.seed` and the
  frame id) read from position `epoch * max_instances` on, cyclically: each
  epoch takes the next `max_instances`, so every usable object is trained on
  within `ceil(N / max_instances)` epochs, in an order drawn for each frame.
  A pure function of (seed, frame, epoch): the same after a resume.
  """
  frame_hash = tf.strings.to_hash_bucket_fast(frame_id, 2**62)
  seed = tf.stack([tf.cast(params.seed, tf.int64) + _SELECTION_STREAM, frame_hash])
  order = tf.argsort(tf.random.stateless_uniform([num_objects], seed, dtype=tf.float64))
  rank = tf.math.invert_permutation(tf.cast(order, tf.int32))
  count = tf.maximum(num_objects, 1)
  start = (tf.cast(epoch, tf.int32) * params.max_instances) % count
  return tf.cast((rank - start) % count, tf.float64)


def prepare_example(index: tf.Tensor, example: Mapping[str, Any], params: Params,
                    train: bool, epoch: tf.Tensor | int = 0) -> dict[str, tf.Tensor]:
  """Encoded TFDS example (images undecoded) -> model-input example.

  Args:
    index: global example index (int64 scalar): seeds every random draw.
    epoch: the training epoch (`index // examples per epoch`): which subset of a
      frame with more than `max_instances` usable objects is trained on
      (`selection_keys`).
    example: the TFDS features with `image`, `nocs`, `instances` still PNG bytes.
    params: pipeline settings.
    train: augment (random scale and crop) or not.

  Returns:
    One example of the batch dict (module docstring) plus the counters.
  """
  image = tf.image.decode_image(example["image"], channels=3, dtype=tf.uint8,
                                expand_animations=False)
  nocs_raw = tf.io.decode_png(example["nocs"], channels=4, dtype=tf.uint16)
  instances = tf.io.decode_png(example["instances"], channels=1, dtype=tf.uint16)
  shape = tf.shape(image)
  aug = augmentation_params(index, shape[0], shape[1], params, train)
  canvas = params.image_size
  image = tf.cast(image, tf.float32) / 255.0
  # Antialiasing only matters when shrinking, and costs ~4x: skip it otherwise
  # (for enlargement the antialiased and plain bilinear kernels coincide).
  shrink = tf.reduce_any(aug["size"] < shape[:2])
  resized = tf.cond(
      shrink, lambda: tf.image.resize(image, aug["size"], method="bilinear", antialias=True),
      lambda: tf.image.resize(image, aug["size"], method="bilinear", antialias=False))
  ox, oy = aug["offset"][0], aug["offset"][1]
  vw, vh = aug["visible"][0], aug["visible"][1]
  visible = tf.clip_by_value(resized[oy:oy + vh, ox:ox + vw], 0.0, 1.0)
  model_image = tf.image.pad_to_bounding_box(visible, 0, 0, canvas, canvas)  # Top-left anchored.
  model_image.set_shape((canvas, canvas, 3))

  objects = example["objects"]
  num_objects = tf.shape(objects["object_id"])[0]
  selection = selection_keys(example["frame_id"], num_objects, epoch, params) if train else (
      tf.zeros([num_objects], tf.float64))  # Eval: the first usable objects, in file order.
  inputs = dict(
      intrinsics=example["intrinsics"], downscale=example["nocs_image_downscale"],
      nocs_raw=nocs_raw, instances=instances,
      category=targets.category_ids(objects["category"]),
      object_id=objects["object_id"], rotation=objects["rotation"],
      translation=objects["translation"], size=objects["size"], box2d=objects["box2d"],
      has_mask=objects["has_mask"], scale=aug["scale"], offset=aug["offset"],
      visible=aug["visible"], selection_keys=selection, subset=example["subset"])
  signature = targets.target_signature(params)
  out = targets.compute_targets_tf(params=params, **inputs)
  for key, value in out.items():
    value.set_shape(signature[key][1])
  out["image"] = model_image
  out["image_valid"] = tf.constant(True)
  out["frame_id"] = example["frame_id"]
  return out
