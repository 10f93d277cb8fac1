"""The model's predictions as a release-format folder (`config.eval.write_predictions`).

The same maps and objects the benchmark metrics score, so `nocsformer_jax.benchmark` on
the folder gives the eval's numbers (up to the uint16 quantisation of the NOCS files).
"""

import pathlib
from typing import Any, Mapping, Sequence

import numpy as np

from nocsformer_jax import outputs as outputs_lib
from nocsformer_jax.data import release
from nocsformer_jax.evaluators import common


class PredictionWriter:
  """Writes every frame's predicted maps as it comes, and each subset's metadata at the end."""

  def __init__(self, directory: pathlib.Path, split: str, scoring: common.Scoring):
    self._directory = directory
    self._split = split
    self._scoring = scoring
    self._frames: dict[str, list[release.Frame]] = {}  # Per subset.

  def update(self, batch: Mapping[str, np.ndarray], outputs: Mapping[str, np.ndarray],
             frames: Sequence[common.EvalFrame]) -> None:
    for frame in frames:
      example = frame.example
      objects, nocs, instances = outputs_lib.frame_predictions(
          outputs, batch, example, frame.index, mask_threshold=self._scoring.mask_threshold,
          map_alignment=self._scoring.map_alignment, normalization=self._scoring.normalization)
      written = release.Frame(
          image_name=example["image_name"].decode(), omninocs_name=frame.frame_id,
          nocs_image_downscale=float(example["nocs_image_downscale"]),
          intrinsics=np.asarray(example["intrinsics"], np.float64), objects=objects,
          image_size=tuple(example["image"].shape[:2]))
      release.write_frame_maps(self._directory, written,
                               release.raw_from_nocs(nocs, instances > 0), instances)
      self._frames.setdefault(example["subset"].decode(), []).append(written)

  def result(self) -> dict[str, Any]:
    for subset, frames in self._frames.items():
      release.write_metadata(self._directory, subset, self._split, frames)
    return {}
