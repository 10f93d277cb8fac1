"""Figures of the first frames: input | prediction | ground truth (`config.eval.num_visualizations`)."""

import dataclasses
import pathlib
from typing import Any, Mapping, Sequence

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax import outputs as outputs_lib
from nocsformer_jax import visualization
from nocsformer_jax.data import release
from nocsformer_jax.evaluators import common


class VisualizationEvaluator:
  """Writes `<directory>/000.png, 001.png, ...` for the first `num_figures` frames.

  Each predicted object is labelled with its category and its 3D IoU with the ground-truth
  box it was queried with (`visualization.comparison_figure`). `directory` None (e.g. on
  every process but the first) writes nothing.
  """

  def __init__(self, directory: pathlib.Path | None, num_figures: int, *,
               mask_threshold: float, normalization: str = "diagonal"):
    self._directory = directory
    self._num_figures = num_figures
    self._mask_threshold = mask_threshold
    self._normalization = normalization  # The model's NOCS (drawn in the GT's).
    self._written = 0

  def update(self, batch: Mapping[str, np.ndarray], outputs: Mapping[str, np.ndarray],
             frames: Sequence[common.EvalFrame]) -> None:
    for frame in frames:
      if self._directory is None or self._written >= self._num_figures:
        return
      write_figure(self._directory / f"{self._written:03d}.png", outputs, batch, frame,
                   self._mask_threshold, self._normalization)
      self._written += 1

  def result(self) -> dict[str, Any]:
    return {}  # The figures are files (the eval loop also sends them to TensorBoard).


def write_figure(path: pathlib.Path, outputs: Mapping[str, np.ndarray],
                 batch: Mapping[str, np.ndarray], frame: common.EvalFrame,
                 mask_threshold: float, normalization: str = "diagonal") -> None:
  """The comparison figure of one frame, at the image's resolution, as a PNG."""
  example = frame.example
  image = example["image"]
  intrinsics = np.asarray(example["intrinsics"], np.float64)
  objects, nocs, instances = outputs_lib.frame_predictions(
      outputs, batch, example, frame.index, mask_threshold=mask_threshold, map_downscale=1.0,
      normalization=normalization)
  gt_nocs, gt_valid = release.nocs_from_raw(example["nocs"])
  scale = image.shape[0] // gt_nocs.shape[0]
  gt_nocs = visualization.upscale(gt_nocs, scale)[:image.shape[0], :image.shape[1]]
  gt_valid = visualization.upscale(gt_valid, scale)[:image.shape[0], :image.shape[1]]
  gt_by_id = {o.object_id: o for o in frame.gt_objects}
  labels = {}
  for o in objects:
    gt = gt_by_id.get(o.object_id)
    iou = (geometry.iou_3d(o.rotation, o.translation, o.size, gt.rotation, gt.translation,
                           gt.size) if gt is not None else None)
    labels[o.object_id] = o.category if iou is None else f"{o.category} {iou:.2f}"
  figure = visualization.comparison_figure(
      image, intrinsics, ([dataclasses.asdict(o) for o in objects], nocs, instances > 0),
      ([dataclasses.asdict(o) for o in frame.gt_objects], gt_nocs, gt_valid), labels)
  visualization.write_png(path, figure)
