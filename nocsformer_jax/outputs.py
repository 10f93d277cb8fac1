"""Model outputs as release-format predictions: objects and the frame's NOCS / instance maps.

The eval loop (`frame_predictions`, from a batch) and the predictor (`compose_maps`, from
its per-box results) both paste each box's RoI-grid mask probability and NOCS back onto
the frame's map grid with `geometry.paste_instances`: a pixel belongs to the object with
the highest mask probability above the mask threshold, the same threshold
(`config.model.localization.mask_threshold`) that selects the cells of the model's
depth solve.
"""

from typing import Any, Mapping, Sequence

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data import categories
from nocsformer_jax.data import release


def mask_probability(mask_logits: np.ndarray) -> np.ndarray:
  """`sigmoid(mask_logits)` in float64 (the maps' and the scores' probability)."""
  return 1.0 / (1.0 + np.exp(-np.asarray(mask_logits, np.float64)))


def frame_predictions(outputs: Mapping[str, np.ndarray], batch: Mapping[str, np.ndarray],
                      example: Mapping[str, Any], index: int, *, mask_threshold: float,
                      map_downscale: float | None = None, map_alignment: str = "block",
                      normalization: str = "diagonal") -> tuple[list, np.ndarray, np.ndarray]:
  """One example's predictions as release objects and maps at NOCS resolution.

  Args:
    outputs: model outputs of the batch (NumPy, `(B, R, ...)`).
    batch: the input-pipeline batch (NumPy).
    example: the raw TFDS example of this frame (original resolution).
    index: the example's row in the batch.
    mask_threshold: a cell is the object's where its mask probability is above this
      (`config.model.localization.mask_threshold`, as in the model's depth solve).
    map_downscale: image / map resolution of the output maps (default: the
      frame's `nocs_image_downscale`).
    map_alignment: how the output maps sit on the image grid (the dataset's
      `config.data.map_alignment`, so predictions land on the GT's pixels); the
      example's own (`batch["map_subsample"]`) where the batch has it.
    normalization: the NOCS normalisation of `outputs["nocs"]` (the run's,
      `config.data.nocs_normalization`); the maps are written in the example's
      (`batch["nocs_per_axis"]`, converted with the predicted size), as its GT.

  Returns:
    `(objects, nocs (h, w, 3), instances (h, w) uint16)`.
  """
  # The model input is the original image scaled by (sx, sy) (eval: no crop),
  # so its intrinsics are the original ones scaled the same way.
  model_k = np.asarray(batch["intrinsics"][index], np.float64)
  orig_k = np.asarray(example["intrinsics"], np.float64)
  sx, sy = model_k[0] / orig_k[0], model_k[1] / orig_k[1]
  height, width = example["image"].shape[:2]
  downscale = float(example["nocs_image_downscale"]) if map_downscale is None else map_downscale
  h, w = (example["nocs"].shape[:2] if map_downscale is None
          else (int(round(height / downscale)), int(round(width / downscale))))
  objects, boxes = [], []
  # Names from the example's text (any name: the batch ids do not tell names the
  # category table does not know apart).
  names = dict(zip((int(i) for i in example["objects"]["object_id"]),
                   (categories.stored_name(c) for c in example["objects"]["category"])))
  mask_prob = mask_probability(outputs["mask_logits"][index])
  slots = np.nonzero(batch["box_valid"][index])[0]
  for r in slots:
    box = np.asarray(batch["boxes"][index, r], np.float64) / [sx, sy, sx, sy]
    boxes.append(box)
    objects.append(release.ObjectAnnotation(
        object_id=int(batch["object_id"][index, r]),
        category=names[int(batch["object_id"][index, r])],
        rotation=np.asarray(outputs["rotation"][index, r], np.float64),
        translation=np.asarray(outputs["translation"][index, r], np.float64),
        size=np.asarray(outputs["size"][index, r], np.float64),
        score=float(mask_prob[r].mean()), box2d=box))
  nocs = np.asarray(outputs["nocs"][index][slots])
  if "nocs_per_axis" in batch:
    data = "per_axis" if bool(batch["nocs_per_axis"][index]) else "diagonal"
    nocs = geometry.convert_nocs(nocs.reshape(len(slots), -1, 3),
                                 np.asarray(outputs["size"][index][slots], np.float64),
                                 normalization, data).reshape(nocs.shape)
  if "map_subsample" in batch:
    map_alignment = "subsample" if bool(batch["map_subsample"][index]) else "block"
  nocs_map, instances = geometry.paste_instances(
      mask_prob[slots], nocs, boxes,
      [o.object_id for o in objects], h, w, downscale, mask_threshold, map_alignment)
  return objects, nocs_map, instances


def compose_maps(predictions: Sequence[Any], height: int, width: int,
                 mask_threshold: float, downscale: float = 1.0,
                 object_ids: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
  """Release-format maps of one image: `(nocs (h, w, 3) float, instances (h, w) uint16)`.

  `predictions`: the predictor's `inference.BoxPrediction`s (their `mask_prob`, `nocs`
  and `box2d`). Each box's RoI mask probability and NOCS are pasted (`geometry.paste_roi_map`);
  a pixel goes to the box with the highest probability above `mask_threshold`
  (the eval loop's rule). Object ids are `object_ids`, default `1 + index` in
  `predictions`.
  """
  h, w = int(round(height / downscale)), int(round(width / downscale))
  if not predictions:
    return np.zeros((h, w, 3)), np.zeros((h, w), np.uint16)
  ids = np.arange(1, len(predictions) + 1) if object_ids is None else np.asarray(object_ids)
  return geometry.paste_instances(
      [p.mask_prob for p in predictions], [p.nocs for p in predictions],
      [p.box2d for p in predictions], ids, h, w, downscale, mask_threshold)
