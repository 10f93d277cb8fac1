"""What every evaluator shares: the interface, the frames it is fed, and the scoring path.

`FrameScorer` is the one path from model-shaped outputs to benchmark metrics: each box's
RoI-grid NOCS and mask pasted back onto the frame's NOCS-map grid
(`outputs.frame_predictions`) and scored against the frame's ground truth by
`evaluation.evaluator.MetricsAccumulator`, exactly as `nocsformer_jax.benchmark` scores a
release-format folder. The model, each baseline and each oracle go through it.
"""

import contextlib
import dataclasses
import json
import pathlib
import tempfile
from typing import Any, Iterator, Mapping, Protocol, Sequence

from etils import epath
import jax
from jax.experimental import multihost_utils
import numpy as np

from nocsformer_jax import outputs as outputs_lib
from nocsformer_jax.data import categories
from nocsformer_jax.data import release
from nocsformer_jax.evaluation import evaluator
from nocsformer_jax.evaluation import omni3d


@dataclasses.dataclass(frozen=True)
class EvalFrame:
  """One valid frame of a batch.

  index: its row in the batch; example: the raw TFDS example (original resolution);
  frame_id: its release name; gt_objects: `release.ObjectAnnotation`s; gt_maps: its
  ground-truth NOCS / instance maps.
  """
  index: int
  example: Mapping[str, Any]
  frame_id: str
  gt_objects: list
  gt_maps: evaluator.FrameMaps


class Evaluator(Protocol):
  """The eval loop's view of an evaluator."""

  def update(self, batch: Mapping[str, np.ndarray], outputs: Mapping[str, np.ndarray],
             frames: Sequence[EvalFrame]) -> None:
    """Takes one batch: the input-pipeline batch (NumPy, this process's rows), the model's
    outputs of it (NumPy) and its valid frames."""

  def result(self) -> dict[str, Any]:
    """This evaluator's part of `eval_<step>.json`, merged over processes (collective:
    every process calls it)."""


@dataclasses.dataclass(frozen=True)
class Scoring:
  """How outputs become scored predictions.

  eval_config: the benchmark's settings (a protocol's, or every category);
  mask_threshold: a cell is the object's above this probability
  (`config.model.localization.mask_threshold`, as in the model's depth solve);
  map_alignment: how the maps sit on the image grid (`config.data.map_alignment`; an
  example's own where the batch says, `outputs.frame_predictions`);
  split: the split scored (Omni3D's category lists depend on it);
  normalization: the NOCS normalisation the model predicts in
  (`config.data.nocs_normalization`).
  """
  eval_config: evaluator.EvalConfig
  mask_threshold: float
  map_alignment: str
  split: str = "val"
  normalization: str = "diagonal"


def gt_frame(example: Mapping[str, Any]) -> tuple[list, evaluator.FrameMaps]:
  """Ground-truth objects and maps of a raw TFDS example (`has_mask` false: the object's
  id in `FrameMaps.no_mask_ids`)."""
  obj = example["objects"]
  objects = [release.ObjectAnnotation(
      object_id=int(obj["object_id"][k]), category=categories.stored_name(obj["category"][k]),
      rotation=np.asarray(obj["rotation"][k], np.float64),
      translation=np.asarray(obj["translation"][k], np.float64),
      size=np.asarray(obj["size"][k], np.float64)) for k in range(len(obj["object_id"]))]
  nocs, valid = release.nocs_from_raw(example["nocs"])
  # Per object: one without a GT mask (point-like or absent) gets no mask IoU.
  no_masks = frozenset(int(i) for i, m in zip(obj["object_id"], obj["has_mask"]) if not m)
  return objects, evaluator.FrameMaps(nocs, valid, example["instances"][..., 0],
                                      no_mask_ids=no_masks)


def eval_frame(example: Mapping[str, Any], index: int) -> EvalFrame:
  """The `EvalFrame` of row `index` from its raw example."""
  objects, maps = gt_frame(example)
  return EvalFrame(index, example, example["frame_id"].decode(), objects, maps)


@contextlib.contextmanager
def local_folder(target: Any) -> Iterator[pathlib.Path | None]:
  """A local folder for the writers that need one (OpenCV's PNGs): `target` itself when
  it is local (None stays None), else a temporary folder copied to `target` (e.g.
  `gs://...`) at the end."""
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


def gather_states(state: Any) -> list[Any]:
  """Every process's JSON-able state, in process order (collective)."""
  if jax.process_count() == 1:
    return [state]
  data = np.frombuffer(json.dumps(state).encode(), np.uint8)
  lengths = multihost_utils.process_allgather(np.asarray([len(data)]))
  padded = np.zeros(int(np.max(lengths)), np.uint8)
  padded[:len(data)] = data
  gathered = multihost_utils.process_allgather(padded)
  return [json.loads(bytes(row[:int(n)]).decode())
          for row, n in zip(gathered, np.ravel(lengths))]


class FrameScorer:
  """One predictor's benchmark metrics over the eval frames."""

  def __init__(self, scoring: Scoring):
    self.scoring = scoring
    self.accumulator = evaluator.MetricsAccumulator(scoring.eval_config)

  def add(self, outputs: Mapping[str, np.ndarray], batch: Mapping[str, np.ndarray],
          frames: Sequence[EvalFrame]) -> None:
    """Scores `frames` of a batch with `outputs` (model-shaped, `(B, R, ...)`)."""
    for frame in frames:
      objects, nocs, instances = outputs_lib.frame_predictions(
          outputs, batch, frame.example, frame.index, mask_threshold=self.scoring.mask_threshold,
          map_alignment=self.scoring.map_alignment, normalization=self.scoring.normalization)
      example = frame.example
      camera = omni3d.Camera(np.asarray(example["intrinsics"], np.float64),
                             tuple(example["image"].shape[:2]))
      self.accumulator.add_frame(frame.gt_objects, objects, frame.gt_maps,
                                 evaluator.FrameMaps(nocs, instances > 0, instances),
                                 frame_name=frame.frame_id, subset=example["subset"].decode(),
                                 split=self.scoring.split, camera=camera)

  def result(self) -> dict[str, Any]:
    """The metrics over every process's frames (SPEC §5 keys + `per_category`)."""
    config = self.scoring.eval_config
    return evaluator.merge_all(
        evaluator.MetricsAccumulator.from_state_dict(config, state)
        for state in gather_states(self.accumulator.state_dict())).finalize()
