r"""Inference on any image: lift 2D boxes to NOCS maps, masks, metric 3D boxes and point clouds.

Command line:

    python -m nocsformer_jax.predict --checkpoint=PATH --image=FILE|DIR --boxes=FILE --out=DIR \
        [--intrinsics=fx,fy,cx,cy|FILE] [--fov_degrees=60] \
        [--pose_solver=learned|pnp|umeyama [--depth=FILE|DIR --depth_scale=1000]] \
        [--step=N] [--subset=synthetic --split=test] [--name_prefix=P] [--default_category=box]

Python:

    predictor = NOCSformerPredictor.from_checkpoint("workdir")   # or workdir/checkpoints/<step>
    results = predictor.predict(image_uint8, [[x1, y1, x2, y2], ...], intrinsics=None)
    results[0].corners, results[0].points, results[0].rotation, ...

Checkpoints: `--checkpoint` is a training workdir (its latest checkpoint, or
`--step`), its `checkpoints/` folder, or one step folder
`workdir/checkpoints/<step>`. The model is rebuilt from `workdir/config.json`
(written by the training run) and the params are restored read-only (Orbax
`read_only=True`: a training run writing into the same workdir is never
disturbed).

Model input (exactly the eval input pipeline, `input_pipeline.prepare_example`
with `train=False`): scale `s = image_size / max(H, W)`, the image is resized
(bilinear, antialiased; `jax.image.resize` equals `tf.image.resize` to ~2e-7)
to `(round(s H), round(s W))`, anchored top-left on the zero-padded
`image_size` square; the exact per-axis scales `sx = nw / W`, `sy = nh / H`
scale the boxes and the intrinsics (`geometry.scale_intrinsics`). Both are
pure scalings of continuous coordinates, so the 3D camera frame, and with it
every predicted pose, is that of the original image.

Compilation: boxes are padded (with `box_valid = False`) to a bucket of
`config.input.max_instances * 2**k` instances; the model is compiled once per
bucket (the image canvas is fixed), the resize once per input image size.
`NOCSformerPredictor.trace_counts` counts how often each was traced.

Without intrinsics the camera is assumed to have a horizontal field of view of
`DEFAULT_FOV_DEGREES` (60 degrees, `--fov_degrees`), square pixels and the
principal point at the image centre (`geometry.intrinsics_from_fov`); the CLI
prints the assumption. Metric depth and size then scale with that guess.

Per box (`BoxPrediction`):

  * `nocs (S, S, 3)`, `mask_prob (S, S)`, `mask (S, S)` on the RoI grid
    (`geometry.roi_grid_centers`), `mask` = prob > `mask_threshold`
    (`config.model.localization.mask_threshold`);
  * `image_nocs (H, W, 3)` / `image_mask (H, W)`: the RoI maps pasted onto
    the image pixels (`geometry.paste_roi_map`, bilinear);
  * `size`, `rotation` (egocentric, object->camera), `translation` (box
    centre, metres), `corners (8, 3)` (`geometry.box_corners`),
    `points (M, 3)` camera-frame metric points of the mask cells with their
    NOCS colours `colors (M, 3)`, `pose_valid`;
  * `mask_score` = mean mask probability over the RoI grid (the eval loop's
    score); `score = box_score * mask_score` with `box_score` the detector's
    score from the box file (1 when absent).

Pose solvers (`--pose_solver`):

  * `learned`: the model's learned-PnP rotation and closed-form depth;
  * `pnp`: `models.localization.solve_pnp` (OpenCV EPnP + RANSAC + LM) on the
    mask cells' NOCS (scaled by the predicted size) <-> their pixel centres;
  * `umeyama`: needs metric depth `(H, W)`; the mask cells with depth > 0 are
    back-projected (`geometry.unproject`) and aligned to the NOCS object
    points by a similarity (`models.localization.pose_from_depth`), whose
    scale also corrects the size.
  A solver that fails (too few cells, OpenCV failure) keeps the learned pose
  with `pose_valid = False` and `pose_source = "learned (pnp failed)"`.

Box files (`--boxes`, JSON), any of:

  * `[{"box2d": [x1, y1, x2, y2], "category": str?, "score": float?}, ...]`;
  * `[[x1, y1, x2, y2], ...]`;
  * COCO detections `[{"bbox": [x, y, w, h], "image_id": ..., "category_id"?,
    "category"?, "score"?}, ...]` or a COCO dataset dict with `annotations`,
    `images` (`id` -> `file_name`) and `categories` (`id` -> `name`);
  * for a folder of images, a dict `{image key: [boxes as above]}`.
  Image keys (`image_id`s or dict keys) match an image by file name
  (`"cat.png"`), stem (`"cat"`), COCO `file_name`, or numerically for digit
  stems (`image_id` 42 matches `000042.jpg`). With a single `--image`, entries
  without `image_id` (or all with the same one) belong to that image. Keys that
  match no image (other images of a larger COCO file) are skipped with a
  warning, and it is an error when none matches; images of a folder without
  boxes get a frame without objects.

Boxes use the `(x1, y1, x2, y2)` pixel convention of SPEC §2 on the image as
given. A box reaching past the border is clipped to the image (with a
warning); a box with NaN/Inf, `x2 <= x1` or `y2 <= y1`, or less than one
pixel of overlap with the image is an error.

Categories: the box file's category when it is in the vocabulary
(`data.categories`, aliases accepted); otherwise (missing, unknown, or only a
numeric COCO `category_id`) `--default_category` (`DEFAULT_CATEGORY`,
"box": the vocabulary has no generic class; the model is class-agnostic, the
category only labels the output). The original string is kept in the summary.

Outputs in `--out`:

    release/<subset>_<split>_metadata.json   release format (SPEC §3): one frame per image,
    release/<name>_nocs.png                  omninocs_name = --name_prefix + image stem, maps at the image
    release/<name>_instances.png             resolution (downscale 1), objects with score, box2d;
                                             object_id = 1 + box index; instance pixels go to
                                             the box with the highest mask probability
    overlays/<stem>.png                      NOCS colours in the masks, query boxes (grey),
                                             3D box wireframes and object axes
    point_clouds/<stem>.ply                  all objects, metric, camera frame, NOCS colours
    point_clouds/<stem>/object_<id>.ply      one object (a folder per image: no name of
                                             one image's clouds can be another's)
    summary.json                             checkpoint, camera assumption, every prediction

The release format only knows the released subset names (`data.release.SUBSETS`),
so predictions go to `--subset` (default `synthetic`, the one subset not tied
to a source dataset) and `--split` (default `test`); to score them with
`python -m nocsformer_jax.benchmark`, pass the GT folder's subset and split,
and `--name_prefix` so that prefix + image stem is the GT frame's name (for
the synthetic release: `--name_prefix=synthetic/val/` on its `val/` images).

Exit status: 0 on success, 2 when an input is bad (the message names the file,
box or flag and what is wrong).
"""

import argparse
import dataclasses
import json
import math
import pathlib
import sys
from typing import Any, Callable, Mapping, Sequence

import cv2
import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax import host_memory
from nocsformer_jax import visualization
from nocsformer_jax.data import categories
from nocsformer_jax.data import release

DEFAULT_FOV_DEGREES = 60.0
DEFAULT_CATEGORY = "box"
DEFAULT_SUBSET = "synthetic"
DEFAULT_SPLIT = "test"
POSE_SOLVERS = ("learned", "pnp", "umeyama")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
CONFIG_FILE = "config.json"  # = checkpointing.CONFIG_FILE (not imported: keeps --help light).
# Model outputs copied to the host.
_OUTPUT_KEYS = ("nocs", "mask_prob", "size", "rotation", "translation", "centroid_2d",
                "pose_valid")
# Query-box colour in the overlays (RGB).
_QUERY_BOX_COLOR = (160, 160, 160)


class PredictError(ValueError):
  """Bad input to the predictor; the message names the file / box / flag and the problem."""


# -- Results ---------------------------------------------------------------------------


@dataclasses.dataclass
class BoxPrediction:
  """Predictions for one query box (NumPy; image pixels of the image as given).

  Attributes:
    box2d: `(4,)` query box `x1, y1, x2, y2` (clipped to the image).
    nocs: `(S, S, 3)` NOCS in [0, 1] on the RoI grid.
    mask_prob: `(S, S)` mask probability on the RoI grid.
    mask: `(S, S)` bool, `mask_prob > mask_threshold`.
    image_nocs: `(H, W, 3)` float32 pasted NOCS (0 outside the box), or None.
    image_mask: `(H, W)` bool pasted mask, or None.
    size: `(3,)` metres along object X, Y, Z.
    rotation: `(3, 3)` egocentric object->camera.
    translation: `(3,)` box centre, metres, camera frame.
    corners: `(8, 3)` 3D box corners (`geometry.box_corners` order).
    points: `(M, 3)` metric camera-frame points of the mask cells.
    colors: `(M, 3)` uint8 NOCS colours of `points`.
    pose_valid: the solver produced a pose (learned: closed-form depth well posed).
    pose_source: the solver whose pose this is (e.g. "pnp", "learned (pnp failed)").
    score: `box_score * mask_score`.
    mask_score: mean of `mask_prob` over the RoI grid.
    box_score: the detector's score (1.0 when not given).
    centroid_2d: `(2,)` projected 3D centre predicted by the model, pixels.
    intrinsics: `(4,)` `[fx, fy, cx, cy]` used for this image.
  """
  box2d: np.ndarray
  nocs: np.ndarray
  mask_prob: np.ndarray
  mask: np.ndarray
  image_nocs: np.ndarray | None
  image_mask: np.ndarray | None
  size: np.ndarray
  rotation: np.ndarray
  translation: np.ndarray
  corners: np.ndarray
  points: np.ndarray
  colors: np.ndarray
  pose_valid: bool
  pose_source: str
  score: float
  mask_score: float
  box_score: float
  centroid_2d: np.ndarray
  intrinsics: np.ndarray


# -- Geometry of the model input ----------------------------------------------------------


def model_input_scale(height: int, width: int, image_size: int) -> tuple[int, int, float, float]:
  """`(nh, nw, sx, sy)` of the eval input pipeline (`input_pipeline.augmentation_params`).

  `nh = max(round(s H), 1)`, `nw = max(round(s W), 1)` with `s = image_size / max(H, W)`
  (round half to even, like `tf.round`), `sx = nw / W`, `sy = nh / H`.
  """
  base = image_size / max(float(height), float(width))
  nh = max(int(np.round(base * 1.0 * height)), 1)
  nw = max(int(np.round(base * 1.0 * width)), 1)
  return nh, nw, nw / float(width), nh / float(height)


def box_bucket(num_boxes: int, base: int) -> int:
  """Smallest `base * 2**k >= num_boxes` (`base >= 1`): the padded number of instances."""
  bucket = max(int(base), 1)
  while bucket < num_boxes:
    bucket *= 2
  return bucket


def check_boxes(boxes: Any, height: int, width: int, where: str = "boxes"
                ) -> tuple[np.ndarray, np.ndarray]:
  """Validates `(N, 4)` boxes against an `H x W` image; returns `(clipped boxes, was_clipped)`.

  Raises:
    PredictError: naming the box (`where`, index, values) for non-numeric or
      non-finite coordinates, `x2 <= x1` / `y2 <= y1`, or a box with less than
      one pixel of overlap with the image.
  """
  try:
    boxes = np.asarray(boxes, np.float64)
  except (TypeError, ValueError):
    raise PredictError(f"{where}: boxes are not numeric") from None
  if boxes.ndim == 1 and boxes.size == 0:
    boxes = boxes.reshape(0, 4)
  if boxes.ndim != 2 or boxes.shape[1] != 4:
    raise PredictError(f"{where}: boxes must have shape (N, 4) [x1, y1, x2, y2], got "
                       f"{boxes.shape}")
  clipped = np.clip(boxes, 0.0, [width, height, width, height])
  for i, (box, clip) in enumerate(zip(boxes, clipped)):
    tag = f"{where}: box {i} {box.tolist()}"
    if not np.all(np.isfinite(box)):
      raise PredictError(f"{tag} has NaN or Inf coordinates")
    if box[2] <= box[0] or box[3] <= box[1]:
      raise PredictError(f"{tag} is degenerate (needs x2 > x1 and y2 > y1)")
    if clip[2] - clip[0] < 1.0 or clip[3] - clip[1] < 1.0:
      raise PredictError(f"{tag} is outside the {width}x{height} image (less than 1 pixel "
                         "inside)")
  return clipped, np.any(clipped != boxes, axis=-1)


def check_intrinsics(intrinsics: Any, where: str = "intrinsics") -> np.ndarray:
  """`[fx, fy, cx, cy]` float64 from a vector / dict / 3x3 pinhole K
  (`geometry.intrinsics_vector`); finite, fx, fy > 0."""
  try:
    k = np.asarray(geometry.intrinsics_vector(intrinsics), np.float64)
  except (KeyError, TypeError, ValueError) as e:
    raise PredictError(f"{where}: not [fx, fy, cx, cy], {{fx, fy, cx, cy}} or a 3x3 matrix "
                       f"({e})") from None
  if k.shape != (4,):
    raise PredictError(f"{where}: expected 4 values [fx, fy, cx, cy], got shape {k.shape}")
  if not np.all(np.isfinite(k)) or k[0] <= 0 or k[1] <= 0:
    raise PredictError(f"{where}: {k.tolist()} must be finite with fx, fy > 0")
  return k


# -- Pose solvers and outputs ---------------------------------------------------------------


def solve_pose(solver: str, nocs: np.ndarray, mask: np.ndarray, box: np.ndarray,
               learned: Mapping[str, Any], intrinsics: np.ndarray, *,
               depth: np.ndarray | None = None, normalization: str = "diagonal") -> dict:
  """The pose of one box with the chosen solver.

  Args:
    solver: one of `POSE_SOLVERS`.
    nocs: `(S, S, 3)` NOCS on the RoI grid of `box`.
    mask: `(S, S)` bool foreground cells.
    box: `(4,)` the box in image pixels (the grid is `roi_grid_centers(box, S)`).
    learned: the model's `rotation (3, 3)`, `translation (3,)`, `size (3,)`,
      `pose_valid`.
    intrinsics: `[fx, fy, cx, cy]` of the image.
    depth: `(H, W)` metric depth of the image (umeyama only; <= 0 or NaN = missing).
    normalization: NOCS normalisation (SPEC §2).

  Returns:
    `{"rotation", "translation", "size", "pose_valid", "pose_source"}`.
  """
  out = {"rotation": np.asarray(learned["rotation"], np.float64),
         "translation": np.asarray(learned["translation"], np.float64),
         "size": np.asarray(learned["size"], np.float64),
         "pose_valid": bool(learned["pose_valid"]), "pose_source": "learned"}
  if solver == "learned":
    return out
  if solver not in POSE_SOLVERS:
    raise PredictError(f"unknown pose solver {solver!r}; expected one of {POSE_SOLVERS}")
  size_grid = nocs.shape[0]
  pixels = geometry.roi_grid_centers(np.asarray(box, np.float64), size_grid)[mask]
  cells = np.asarray(nocs, np.float64)[mask]
  from nocsformer_jax.models import localization  # pylint: disable=g-import-not-at-top
  if solver == "pnp":
    result = localization.solve_pnp(cells, pixels, out["size"], intrinsics,
                                    normalization=normalization)
    if result["valid"]:
      return {**out, "rotation": result["rotation"], "translation": result["translation"],
              "pose_valid": True, "pose_source": "pnp"}
    return {**out, "pose_valid": False, "pose_source": "learned (pnp failed)"}
  if depth is None:
    raise PredictError("pose solver 'umeyama' needs a depth map (--depth)")
  height, width = depth.shape
  rc = geometry.pixel_index(pixels)
  rows, cols = np.clip(rc[:, 0], 0, height - 1), np.clip(rc[:, 1], 0, width - 1)
  z = np.asarray(depth, np.float64)[rows, cols]
  has_depth = np.isfinite(z) & (z > 0)
  points = geometry.unproject(pixels[has_depth], z[has_depth], intrinsics)
  result = localization.pose_from_depth(cells[has_depth], points, out["size"],
                                        normalization=normalization)
  if result["valid"] and np.all(np.isfinite(result["size"])) and np.all(result["size"] > 0):
    return {"rotation": result["rotation"], "translation": result["translation"],
            "size": result["size"], "pose_valid": True, "pose_source": "umeyama"}
  return {**out, "pose_valid": False, "pose_source": "learned (umeyama failed)"}


def compose_maps(predictions: Sequence[BoxPrediction], height: int, width: int,
                 mask_threshold: float = 0.5, downscale: float = 1.0
                 ) -> tuple[np.ndarray, np.ndarray]:
  """Release-format maps of one image: `(nocs (h, w, 3) float, instances (h, w) uint16)`.

  Each box's RoI mask probability and NOCS are pasted (`geometry.paste_roi_map`);
  a pixel goes to the box with the highest probability above `mask_threshold`
  (the eval loop's rule). Object ids are `1 + index` in `predictions`.
  """
  h, w = int(round(height / downscale)), int(round(width / downscale))
  if not predictions:
    return np.zeros((h, w, 3)), np.zeros((h, w), np.uint16)
  return geometry.paste_instances(
      [p.mask_prob for p in predictions], [p.nocs for p in predictions],
      [p.box2d for p in predictions], np.arange(1, len(predictions) + 1), h, w, downscale,
      mask_threshold)


def render(image: np.ndarray, predictions: Sequence[BoxPrediction], intrinsics: Any,
           mask_threshold: float = 0.5) -> np.ndarray:
  """The overlay: NOCS colours in the masks, query boxes (grey), 3D boxes and axes."""
  height, width = image.shape[:2]
  nocs, instances = compose_maps(predictions, height, width, mask_threshold)
  out = image
  for pred in predictions:
    out = visualization.draw_box2d(out, pred.box2d, _QUERY_BOX_COLOR)
  out = visualization.overlay_nocs(out, nocs, instances > 0)
  objects = [{"rotation": p.rotation, "translation": p.translation, "size": p.size,
              "valid": p.pose_valid} for p in predictions]
  return visualization.render_predictions(out, intrinsics, objects)


# -- Checkpoints -------------------------------------------------------------------------


def resolve_checkpoint(path: Any, step: int | None = None) -> tuple[pathlib.Path, int | None]:
  """`(workdir, step)` for a workdir, its `checkpoints/` folder or `checkpoints/<step>`.

  `step` None = the latest (resolved when restoring).

  Raises:
    PredictError: the path does not exist or holds no config / checkpoints.
  """
  path = pathlib.Path(path)
  if not path.exists():
    raise PredictError(f"checkpoint {str(path)!r} does not exist")
  if not path.is_dir():
    raise PredictError(f"checkpoint {str(path)!r} is not a directory (expected a training "
                       "workdir or workdir/checkpoints/<step>)")
  if path.name.isdigit() and path.parent.name == "checkpoints":
    if step is not None and int(step) != int(path.name):
      raise PredictError(f"checkpoint {str(path)!r} is step {int(path.name)} but step {step} "
                         "was asked for")
    workdir, step = path.parent.parent, int(path.name)
  elif path.name == "checkpoints" and not (path / "checkpoints").is_dir():
    workdir = path.parent
  else:
    workdir = path
  if not (workdir / CONFIG_FILE).is_file():
    raise PredictError(f"checkpoint {str(path)!r}: no {CONFIG_FILE} in the workdir "
                       f"{str(workdir)!r} (written by the training run)")
  ckpt_dir = workdir / "checkpoints"
  steps = sorted(int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit()) \
      if ckpt_dir.is_dir() else []
  if not steps:
    raise PredictError(f"checkpoint {str(path)!r}: no saved steps in {str(ckpt_dir)!r}")
  if step is not None and int(step) not in steps:
    raise PredictError(f"checkpoint {str(path)!r}: step {step} is not saved (steps: {steps})")
  return workdir, step


# Config keys added after runs were already being saved, each with the value
# that reproduces what runs saved before it were trained with. `load_config`
# fills the ones a saved config lacks, so an older workdir still restores with
# its own architecture (instead of a KeyError in the model code).
ADDED_CONFIG_KEYS = {
    "model.attention_impl": None,
    "model.remat": False,
    "model.backbone.layer_scale_init": 1e-5,
    "model.backbone.pad_tokens_to": 0,
    "model.image_skip.width": 0,
    "model.image_skip.num_convs": 2,
    "model.image_skip.mode": "image",
    "optim.decay": "none",
    "optim.final_learning_rate_fraction": 0.0,
    "loss.w_nocs_l1": 1.0,
    "loss.w_category": 0.0,
    "loss.size_l1": "relative",
    "model.nocs_head.num_categories": 0,
    "model.box_geometry": False,
}


def load_config(workdir: Any):
  """The run's `ml_collections.ConfigDict` from `workdir/config.json`, with any of
  `ADDED_CONFIG_KEYS` it predates filled in."""
  import ml_collections  # pylint: disable=g-import-not-at-top
  path = pathlib.Path(workdir) / CONFIG_FILE
  try:
    saved = json.loads(path.read_text())
  except (OSError, json.JSONDecodeError) as e:
    raise PredictError(f"cannot read the run config {str(path)!r}: {e}") from None
  for dotted, value in ADDED_CONFIG_KEYS.items():
    *parents, leaf = dotted.split(".")
    node = saved
    for name in parents:
      node = node.setdefault(name, {})
    node.setdefault(leaf, value)
  return ml_collections.ConfigDict(saved)


def restore_params(config, workdir: Any, step: int | None = None):
  """`(model, params, step)`: params restored read-only from `workdir/checkpoints/<step>`.

  `step` None = the latest; the params are placed on the first device.

  The abstract train state comes from the training code
  (`train.abstract_train_state`, the optimizer of `optim.make_optimizer`), so
  any checkpoint written by the training loop restores.
  """
  import jax  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import checkpointing  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import optim  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import sharding  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import train  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.models import nocsformer  # pylint: disable=g-import-not-at-top

  model = nocsformer.build_model(config.model)
  tx, _ = optim.make_optimizer(config)
  # One device, every mesh axis of the run of size 1: partition rules stay valid.
  axes = [(str(entry[0]), 1) for entry in config.mesh] or [("data", 1)]
  mesh = sharding.make_mesh(axes, devices=jax.devices()[:1])
  abstract, _ = train.abstract_train_state(config, model, tx, mesh)
  ckpt = checkpointing.Checkpointer(workdir, save_every=0, keep=None, read_only=True)
  try:
    step = ckpt.latest_step() if step is None else int(step)
    if step is None:
      raise PredictError(f"no checkpoint in {str(pathlib.Path(workdir) / 'checkpoints')!r}")
    state, _ = ckpt.restore(abstract, step)
  except checkpointing.CheckpointError as e:  # Corrupt files, or a config.json of another run.
    raise PredictError(f"{e} (with the model of {str(pathlib.Path(workdir) / CONFIG_FILE)!r})"
                       ) from None
  finally:
    ckpt.close()
  return model, state.params, step


# -- The predictor -------------------------------------------------------------------------


class NOCSformerPredictor:
  """Batched, compile-once inference of a NOCSformer checkpoint on any image + boxes."""

  def __init__(self, config, model, params, *, step: int | None = None,
               fov_degrees: float = DEFAULT_FOV_DEGREES, checkpoint: str | None = None):
    """Use `from_checkpoint`; `config` is the run's full config, `params` the model params."""
    self.config = config
    self.model = model
    self.params = params
    self.step = step
    self.checkpoint = checkpoint
    self.fov_degrees = float(fov_degrees)
    self.image_size = int(config.input.image_size)
    self.max_instances = int(config.input.max_instances)
    self.mask_threshold = float(config.model.localization.mask_threshold)
    self.normalization = str(config.model.nocs_normalization)
    self.trace_counts = {"model": 0, "resize": 0}
    self._model_fns: dict[tuple[int, ...], Callable] = {}
    self._resize_fns: dict[tuple[int, int], Callable] = {}

  @classmethod
  def from_checkpoint(cls, path: Any, step: int | None = None,
                      fov_degrees: float = DEFAULT_FOV_DEGREES) -> "NOCSformerPredictor":
    """From a training workdir (latest step, or `step`) or `workdir/checkpoints/<step>`."""
    workdir, step = resolve_checkpoint(path, step)
    config = load_config(workdir)
    model, params, step = restore_params(config, workdir, step)
    return cls(config, model, params, step=step, fov_degrees=fov_degrees, checkpoint=str(path))

  def default_intrinsics(self, width: int, height: int) -> np.ndarray:
    """`[fx, fy, cx, cy]` assumed when none are given (horizontal FOV `fov_degrees`)."""
    return geometry.intrinsics_from_fov(width, height, self.fov_degrees)

  # Compiled functions, cached by padded shapes.

  def _resize_fn(self, height: int, width: int) -> Callable:
    key = (height, width)
    if key not in self._resize_fns:
      import jax  # pylint: disable=g-import-not-at-top
      import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
      nh, nw, _, _ = model_input_scale(height, width, self.image_size)
      canvas = self.image_size

      def resize(image):
        self.trace_counts["resize"] += 1  # Runs only while tracing.
        x = image.astype(jnp.float32) / 255.0
        x = jax.image.resize(x, (nh, nw, 3), method="linear", antialias=True)
        x = jnp.clip(x, 0.0, 1.0)[:canvas, :canvas]
        return jnp.pad(x, ((0, canvas - x.shape[0]), (0, canvas - x.shape[1]), (0, 0)))[None]

      spec = jax.ShapeDtypeStruct((height, width, 3), jnp.uint8)
      self._resize_fns[key] = jax.jit(resize).lower(spec).compile()
    return self._resize_fns[key]

  def _model_fn(self, num_instances: int) -> Callable:
    key = (1, self.image_size, self.image_size, num_instances)
    if key not in self._model_fns:
      import jax  # pylint: disable=g-import-not-at-top
      import jax.numpy as jnp  # pylint: disable=g-import-not-at-top

      def forward(params, images, boxes, box_valid, intrinsics):
        self.trace_counts["model"] += 1  # Runs only while tracing.
        out = self.model.apply({"params": params}, images, boxes, box_valid, intrinsics,
                               train=False)
        if "mask_logits" in out:
          out["mask_prob"] = jax.nn.sigmoid(out["mask_logits"])
        return {k: out[k] for k in _OUTPUT_KEYS if k in out}

      c = self.image_size
      specs = (jax.ShapeDtypeStruct((1, c, c, 3), jnp.float32),
               jax.ShapeDtypeStruct((1, num_instances, 4), jnp.float32),
               jax.ShapeDtypeStruct((1, num_instances), jnp.bool_),
               jax.ShapeDtypeStruct((1, 4), jnp.float32))
      self._model_fns[key] = jax.jit(forward).lower(self.params, *specs).compile()
    return self._model_fns[key]

  def model_outputs(self, image: np.ndarray, boxes: np.ndarray, intrinsics: np.ndarray
                    ) -> dict[str, np.ndarray]:
    """Raw model outputs `(N, ...)` for validated boxes (image pixels) and intrinsics."""
    height, width = image.shape[:2]
    _, _, sx, sy = model_input_scale(height, width, self.image_size)
    num = len(boxes)
    bucket = box_bucket(num, self.max_instances)
    model_boxes = np.zeros((1, bucket, 4), np.float32)
    model_boxes[0, :num] = boxes * [sx, sy, sx, sy]
    valid = np.zeros((1, bucket), bool)
    valid[0, :num] = True
    k_model = np.asarray(geometry.scale_intrinsics(intrinsics, sx, sy), np.float32)[None]
    model_image = self._resize_fn(height, width)(np.ascontiguousarray(image))
    out = self._model_fn(bucket)(self.params, model_image, model_boxes, valid, k_model)
    return {k: np.asarray(v)[0, :num] for k, v in out.items()}

  def predict(self, image: np.ndarray, boxes: Any, intrinsics: Any = None, *,
              depth: np.ndarray | None = None, pose_solver: str = "learned",
              box_scores: Sequence[float] | None = None, paste: bool = True
              ) -> list[BoxPrediction]:
    """Predicts every box of one image.

    Args:
      image: `(H, W, 3)` uint8 RGB.
      boxes: `(N, 4)` `x1, y1, x2, y2` in image pixels (clipped to the image;
        see `check_boxes` for what is refused).
      intrinsics: `[fx, fy, cx, cy]` (dict / 3x3 accepted) of `image`; None =
        `default_intrinsics` (horizontal FOV `fov_degrees`).
      depth: `(H, W)` metric depth, for `pose_solver="umeyama"`.
      pose_solver: "learned", "pnp" or "umeyama".
      box_scores: `(N,)` detector scores (default 1).
      paste: also paste each box's NOCS and mask onto the image
        (`image_nocs`, `image_mask`; memory `N x H x W x 4` floats).

    Returns:
      One `BoxPrediction` per box, in order ([] for no boxes).
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
      raise PredictError(f"image must be (H, W, 3) uint8 RGB, got {image.dtype} {image.shape}")
    height, width = image.shape[:2]
    if pose_solver not in POSE_SOLVERS:
      raise PredictError(f"unknown pose solver {pose_solver!r}; expected one of {POSE_SOLVERS}")
    if depth is not None:
      depth = np.asarray(depth, np.float64)
      if depth.shape != (height, width):
        raise PredictError(f"depth map is {depth.shape}, the image is {(height, width)}")
    elif pose_solver == "umeyama":
      raise PredictError("pose solver 'umeyama' needs a depth map (--depth)")
    k = (self.default_intrinsics(width, height) if intrinsics is None
         else check_intrinsics(intrinsics))
    boxes, _ = check_boxes(boxes, height, width)
    if box_scores is None:
      box_scores = np.ones(len(boxes))
    box_scores = np.asarray(box_scores, np.float64).reshape(-1)
    if len(box_scores) != len(boxes):
      raise PredictError(f"{len(box_scores)} box scores for {len(boxes)} boxes")
    if not len(boxes):
      return []
    out = self.model_outputs(image, boxes, k)
    results = []
    if "nocs" not in out:  # Cubeformer: boxes only, no NOCS or mask.
      out["nocs"] = np.zeros((len(boxes), 1, 1, 3))
      out["mask_prob"] = np.zeros((len(boxes), 1, 1))
    for i, box in enumerate(boxes):
      nocs = out["nocs"][i].astype(np.float64)
      prob = out["mask_prob"][i].astype(np.float64)
      mask = prob > self.mask_threshold
      learned = {key: out[key][i] for key in ("rotation", "translation", "size", "pose_valid")}
      pose = solve_pose(pose_solver, nocs, mask, box, learned, k, depth=depth,
                        normalization=self.normalization)
      points = geometry.camera_from_nocs(nocs[mask], pose["rotation"], pose["translation"],
                                         pose["size"], self.normalization)
      image_nocs = image_mask = None
      if paste:  # Whole-image arrays, filled in the box's window only.
        rows, cols, window_nocs = geometry.paste_roi_window(nocs, box, height, width)
        _, _, window_prob = geometry.paste_roi_window(prob, box, height, width)
        image_nocs = np.zeros((height, width, 3), np.float32)
        image_mask = np.zeros((height, width), bool)
        image_nocs[rows, cols] = window_nocs
        image_mask[rows, cols] = window_prob > self.mask_threshold
      mask_score = float(prob.mean())
      results.append(BoxPrediction(
          box2d=np.asarray(box, np.float64), nocs=nocs, mask_prob=prob, mask=mask,
          image_nocs=image_nocs, image_mask=image_mask, size=pose["size"],
          rotation=pose["rotation"], translation=pose["translation"],
          corners=geometry.box_corners(pose["rotation"], pose["translation"], pose["size"]),
          points=np.asarray(points, np.float64).reshape(-1, 3),
          colors=visualization.nocs_to_rgb(nocs[mask]).reshape(-1, 3),
          pose_valid=bool(pose["pose_valid"]), pose_source=pose["pose_source"],
          score=float(box_scores[i]) * mask_score, mask_score=mask_score,
          box_score=float(box_scores[i]),
          centroid_2d=np.asarray(out["centroid_2d"][i], np.float64), intrinsics=k))
    return results


# -- Command-line inputs ------------------------------------------------------------------------


@dataclasses.dataclass
class BoxQuery:
  """One entry of a box file."""
  box2d: np.ndarray  # (4,) x1, y1, x2, y2.
  category: str | None = None
  score: float | None = None
  category_id: Any = None
  image_key: Any = None  # image_id or the key of a per-image dict; None = the only image.
  where: str = ""  # Names the entry in errors ("boxes.json entry 3").


def _parse_entry(entry: Any, where: str, coco_categories: Mapping[Any, str]) -> BoxQuery:
  if isinstance(entry, (list, tuple)):
    return BoxQuery(box2d=_four_numbers(entry, where), where=where)
  if not isinstance(entry, dict):
    raise PredictError(f"{where}: expected {{\"box2d\": [x1, y1, x2, y2], ...}}, a COCO "
                       f"{{\"bbox\": [x, y, w, h], ...}} or [x1, y1, x2, y2], got {entry!r}")
  if "box2d" in entry:
    box = _four_numbers(entry["box2d"], where + " box2d")
  elif "bbox" in entry:
    x, y, w, h = _four_numbers(entry["bbox"], where + " bbox")
    box = np.asarray([x, y, x + w, y + h])
  else:
    raise PredictError(f"{where}: has neither \"box2d\" [x1, y1, x2, y2] nor COCO \"bbox\" "
                       f"[x, y, w, h] (keys {sorted(entry)})")
  score = entry.get("score")
  if score is not None:
    try:
      score = float(score)
    except (TypeError, ValueError):
      raise PredictError(f"{where}: score {score!r} is not a number") from None
    if not math.isfinite(score):
      raise PredictError(f"{where}: score {score!r} is not finite")
  category = entry.get("category", entry.get("category_name"))
  category_id = entry.get("category_id")
  if category is None and category_id is not None:
    category = coco_categories.get(category_id)
  return BoxQuery(box2d=box, category=None if category is None else str(category), score=score,
                  category_id=category_id, image_key=entry.get("image_id"), where=where)


def _four_numbers(value: Any, where: str) -> np.ndarray:
  if not isinstance(value, (list, tuple)) or len(value) != 4 or not all(
      isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
    raise PredictError(f"{where}: expected 4 numbers, got {value!r}")
  return np.asarray(value, np.float64)


def load_boxes(path: Any) -> tuple[list[BoxQuery], dict[Any, str]]:
  """Parses a box file (formats in the module doc).

  Returns:
    `(queries, image_names)` where `image_names` maps COCO image ids to file names.

  Raises:
    PredictError: missing / unreadable / malformed file or no boxes at all.
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise PredictError(f"box file {str(path)!r} does not exist")
  try:
    data = json.loads(path.read_text())
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise PredictError(f"box file {str(path)!r} is not valid JSON: {e}") from None
  name = path.name
  coco_categories: dict[Any, str] = {}
  image_names: dict[Any, str] = {}
  queries: list[BoxQuery] = []
  if isinstance(data, dict) and "annotations" in data:  # COCO dataset format.
    for c in data.get("categories") or []:
      if isinstance(c, dict) and "id" in c and "name" in c:
        coco_categories[c["id"]] = str(c["name"])
    for im in data.get("images") or []:
      if isinstance(im, dict) and "id" in im and "file_name" in im:
        image_names[im["id"]] = str(im["file_name"])
    entries = data["annotations"]
    if not isinstance(entries, list):
      raise PredictError(f"box file {str(path)!r}: \"annotations\" is not a list")
    queries = [_parse_entry(e, f"{name} annotation {i}", coco_categories)
               for i, e in enumerate(entries)]
  elif isinstance(data, dict):  # {image key: [entries]}.
    for key, entries in data.items():
      if not isinstance(entries, list):
        raise PredictError(f"box file {str(path)!r}: value of image {key!r} is not a list of "
                           "boxes")
      for i, e in enumerate(entries):
        q = _parse_entry(e, f"{name} image {key!r} entry {i}", coco_categories)
        q.image_key = key
        queries.append(q)
  elif isinstance(data, list):
    queries = [_parse_entry(e, f"{name} entry {i}", coco_categories) for i, e in enumerate(data)]
  else:
    raise PredictError(f"box file {str(path)!r}: expected a JSON list of boxes or a dict, got "
                       f"{type(data).__name__}")
  if not queries:
    raise PredictError(f"box file {str(path)!r} has no boxes (empty list)")
  return queries, image_names


def _image_keys(path: pathlib.Path, root: pathlib.Path) -> set[str]:
  keys = {path.name, path.stem, path.relative_to(root).as_posix()}
  if path.stem.isdigit():
    keys.add(str(int(path.stem)))
  return keys


def assign_boxes(queries: Sequence[BoxQuery], images: Sequence[pathlib.Path], root: pathlib.Path,
                 image_names: Mapping[Any, str], single: bool) -> dict[pathlib.Path, list]:
  """Boxes per image (matching rules in the module doc).

  Raises:
    PredictError: entries without an image key for a folder, a key matching
      several images, or no entry matching any image. Keys matching no image
      (other images of a larger COCO file) are skipped with a warning.
  """
  out = {p: [] for p in images}
  distinct = {str(q.image_key) for q in queries if q.image_key is not None}
  if single and len(distinct) <= 1:
    out[images[0]] = list(queries)
    return out
  keys_of = {p: _image_keys(p, root) for p in images}
  unmatched = []
  for q in queries:
    if q.image_key is None:
      if single:
        out[images[0]].append(q)
        continue
      raise PredictError(f"{q.where}: has no image_id / image key, but --image is a folder of "
                         f"{len(images)} images")
    key = str(image_names.get(q.image_key, q.image_key))
    candidates = {key, pathlib.PurePosixPath(key).name, pathlib.PurePosixPath(key).stem}
    if key.isdigit():
      candidates.add(str(int(key)))
    hits = [p for p in images if keys_of[p] & candidates]
    if len(hits) > 1:
      raise PredictError(f"{q.where}: image key {q.image_key!r} matches several images: "
                         f"{[p.name for p in hits]}")
    if hits:
      out[hits[0]].append(q)
    else:
      unmatched.append(str(q.image_key))
  if not any(out.values()):
    raise PredictError(f"box file: no image key ({sorted(set(unmatched))[:10]}) matches an image "
                       f"of {str(root)!r} (keys match a file name, stem, COCO file_name or a "
                       "numeric stem)")
  if unmatched:
    _warn(f"box file: skipping boxes of image keys {sorted(set(unmatched))[:10]} that match no "
          "image")
  return out


def parse_intrinsics_flag(value: str, images: Sequence[pathlib.Path], root: pathlib.Path
                          ) -> dict[pathlib.Path, np.ndarray]:
  """`--intrinsics`: `fx,fy,cx,cy`, or a JSON file (one camera, or {image key: camera}),
  or a text file with 4 (fx fy cx cy) or 9 (3x3 K) numbers."""
  path = pathlib.Path(value)
  if path.is_file():
    try:
      text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
      raise PredictError(f"--intrinsics file {value!r} cannot be read as text: {e}") from None
    try:
      data = json.loads(text)
    except json.JSONDecodeError:
      try:
        data = np.loadtxt(path, dtype=np.float64).reshape(-1)
      except ValueError:
        raise PredictError(f"--intrinsics file {value!r}: neither JSON nor numbers") from None
      data = data.reshape(3, 3) if data.size == 9 else data
    if isinstance(data, dict) and not {"fx", "fy", "cx", "cy"} <= set(data):
      out = {}
      for p in images:
        keys = _image_keys(p, root)
        hit = [k for k in data if str(k) in keys]
        if not hit:
          raise PredictError(f"--intrinsics file {value!r} has no camera for image {p.name}")
        out[p] = check_intrinsics(data[hit[0]], f"--intrinsics file {value!r} entry {hit[0]!r}")
      return out
    k = check_intrinsics(data, f"--intrinsics file {value!r}")
    return {p: k for p in images}
  parts = value.split(",")
  try:
    numbers = [float(v) for v in parts]
  except ValueError:
    numbers = None
  if numbers is None or len(numbers) != 4:
    raise PredictError(f"bad --intrinsics {value!r}: expected fx,fy,cx,cy (4 comma-separated "
                       "numbers) or an existing file")
  k = check_intrinsics(numbers, f"--intrinsics {value!r}")
  return {p: k for p in images}


def list_images(value: str) -> tuple[list[pathlib.Path], pathlib.Path, bool]:
  """`(images, root, single)` for `--image` (a file or a folder of images)."""
  path = pathlib.Path(value)
  if path.is_file():
    return [path], path.parent, True
  if path.is_dir():
    images = sorted(p for p in path.iterdir()
                    if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
      raise PredictError(f"image folder {value!r} has no images ({', '.join(IMAGE_SUFFIXES)})")
    stems = {}
    for p in images:
      if p.stem in stems:
        raise PredictError(f"image folder {value!r}: {stems[p.stem].name} and {p.name} share "
                           "the stem used to name their outputs")
      stems[p.stem] = p
    return images, path, False
  raise PredictError(f"image {value!r} does not exist")


def read_image(path: pathlib.Path) -> np.ndarray:
  """`(H, W, 3)` uint8 RGB."""
  image = cv2.imread(str(path), cv2.IMREAD_COLOR)
  if image is None:
    raise PredictError(f"image {str(path)!r} cannot be decoded")
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth(value: str, image: pathlib.Path, single: bool, shape: tuple[int, int],
               depth_scale: float) -> np.ndarray:
  """Metric depth for `image`: `.npy` (metres) or 16-bit PNG (/ `depth_scale`)."""
  path = pathlib.Path(value)
  if path.is_dir() or not single:
    hits = [path / f"{image.stem}{s}" for s in (".npy", ".png")]
    hits = [h for h in hits if h.is_file()]
    if not hits:
      raise PredictError(f"--depth folder {value!r} has no {image.stem}.npy / .png for image "
                         f"{image.name}")
    path = hits[0]
  if not path.is_file():
    raise PredictError(f"depth file {value!r} does not exist")
  if path.suffix.lower() == ".npy":
    try:
      depth = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
      raise PredictError(f"depth file {str(path)!r} is not a readable .npy array: {e}") from None
    if not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)):
      raise PredictError(f"depth file {str(path)!r} holds {depth.dtype}, not numbers")
    depth = depth.astype(np.float64)
  else:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
      raise PredictError(f"depth file {str(path)!r} is not a single-channel image")
    depth = raw.astype(np.float64) / depth_scale
  if depth.shape != tuple(shape):
    raise PredictError(f"depth file {str(path)!r} is {depth.shape}, image {image.name} is "
                       f"{tuple(shape)}")
  return depth


def _category(query: BoxQuery, default: str) -> tuple[str, bool]:
  """(vocabulary name, whether the box file's category was used)."""
  if query.category is not None and categories.is_known(query.category):
    return categories.canonical_category(query.category), True
  return default, False


def _warn(message: str) -> None:
  print(f"warning: {message}", file=sys.stderr)


def _jsonable(value: Any) -> Any:
  if isinstance(value, np.ndarray):
    return value.tolist()
  if isinstance(value, (np.generic,)):
    return value.item()
  if isinstance(value, pathlib.Path):
    return str(value)
  return value


# -- Command line -------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
      prog="python -m nocsformer_jax.predict",
      description="NOCSformer inference: 2D boxes in any image -> NOCS, masks, 3D boxes, "
                  "point clouds (release-format predictions, overlays, PLY, summary).")
  parser.add_argument("--checkpoint", required=True,
                      help="training workdir (latest checkpoint) or workdir/checkpoints/<step>")
  parser.add_argument("--step", type=int, default=None, help="checkpoint step (default latest)")
  parser.add_argument("--image", required=True, help="an image file or a folder of images")
  parser.add_argument("--boxes", required=True, help="JSON box file (formats: module doc)")
  parser.add_argument("--out", required=True, help="output folder")
  parser.add_argument("--intrinsics", default=None,
                      help="fx,fy,cx,cy or a file (JSON camera / {image: camera} / 4 or 9 "
                           "numbers); default: assumed from --fov_degrees")
  parser.add_argument("--fov_degrees", type=float, default=DEFAULT_FOV_DEGREES,
                      help="assumed horizontal field of view without --intrinsics")
  parser.add_argument("--pose_solver", choices=POSE_SOLVERS, default="learned",
                      help="learned (the model's), pnp (OpenCV on NOCS), umeyama (needs --depth)")
  parser.add_argument("--depth", default=None,
                      help="metric depth for umeyama: .npy (metres) or 16-bit PNG, or a folder "
                           "with <stem>.npy/.png per image")
  parser.add_argument("--depth_scale", type=float, default=1000.0,
                      help="16-bit depth PNG units per metre")
  parser.add_argument("--subset", default=DEFAULT_SUBSET,
                      help="release subset name of the predictions metadata file")
  parser.add_argument("--split", default=DEFAULT_SPLIT, choices=release.SPLITS,
                      help="release split of the predictions metadata file")
  parser.add_argument("--name_prefix", default="",
                      help="prepended to each image stem to give its release frame name "
                           "(omninocs_name), e.g. 'synthetic/val/' to score the predictions "
                           "against a release whose frames are named so")
  parser.add_argument("--default_category", default=DEFAULT_CATEGORY,
                      help="vocabulary category for boxes without a known category")
  parser.add_argument("--host_malloc", default="auto", choices=host_memory.MODES,
                      help="glibc malloc settings that let XLA:CPU reuse its large buffers "
                           "(host_memory.py; 1.5x on the ViT-B forward at 896 px on CPU); "
                           "auto = on unless an accelerator backend is installed")
  return parser


def run(args: argparse.Namespace) -> dict:
  """Runs the CLI; returns the summary. Raises PredictError on bad input."""
  # Check every input before loading the model: bad input fails fast.
  images, root, single = list_images(args.image)
  queries, image_names = load_boxes(args.boxes)
  per_image = assign_boxes(queries, images, root, image_names, single)
  try:
    subset = release.canonical_subset(args.subset)
  except release.ReleaseError as e:
    raise PredictError(f"--subset: {e}") from None
  if not categories.is_known(args.default_category):
    raise PredictError(f"--default_category {args.default_category!r} is not in the "
                       f"vocabulary (nocsformer_jax.data.categories)")
  default_category = categories.canonical_category(args.default_category)
  if not math.isfinite(args.fov_degrees) or not 0 < args.fov_degrees < 180:
    raise PredictError(f"--fov_degrees {args.fov_degrees} must be in (0, 180)")
  if not math.isfinite(args.depth_scale) or args.depth_scale <= 0:
    raise PredictError(f"--depth_scale {args.depth_scale} must be finite and > 0 (PNG depth "
                       "units per metre)")
  if args.pose_solver == "umeyama" and args.depth is None:
    raise PredictError("--pose_solver=umeyama needs --depth")
  prefix = pathlib.PurePosixPath(args.name_prefix or ".")
  if args.name_prefix and (prefix.is_absolute() or ".." in prefix.parts or "\\" in args.name_prefix):
    raise PredictError(f"--name_prefix {args.name_prefix!r} must be a relative name without "
                       "'..' (it names files under OUT/release)")
  out = pathlib.Path(args.out)
  if out.exists() and not out.is_dir():
    raise PredictError(f"--out {args.out!r} exists and is not a folder")
  cameras = (parse_intrinsics_flag(args.intrinsics, images, root)
             if args.intrinsics is not None else {})
  loaded = {}
  for path in images:
    image = read_image(path)
    boxes, clipped = check_boxes(np.stack([q.box2d for q in per_image[path]])
                                 if per_image[path] else np.zeros((0, 4)),
                                 image.shape[0], image.shape[1],
                                 where=f"{pathlib.Path(args.boxes).name} (image {path.name})")
    for q, was in zip(per_image[path], clipped):
      if was:
        _warn(f"{q.where}: box {q.box2d.tolist()} reaches past the {image.shape[1]}x"
              f"{image.shape[0]} image {path.name}; clipped")
    depth = (read_depth(args.depth, path, single, image.shape[:2], args.depth_scale)
             if args.depth is not None else None)
    loaded[path] = (image, boxes, depth)
  checkpoint = args.checkpoint
  resolve_checkpoint(checkpoint, args.step)  # Names a missing checkpoint before JAX starts.

  predictor = NOCSformerPredictor.from_checkpoint(checkpoint, args.step, args.fov_degrees)
  release_root = out / "release"
  frames, summary_images = [], []
  for path in images:
    image, boxes, depth = loaded[path]
    height, width = image.shape[:2]
    if path in cameras:
      k, camera_source = cameras[path], "given"
    else:
      k = predictor.default_intrinsics(width, height)
      camera_source = f"assumed: horizontal FOV {args.fov_degrees:g} degrees"
      print(f"{path.name}: no intrinsics given; assuming a horizontal field of view of "
            f"{args.fov_degrees:g} degrees: fx=fy={k[0]:.2f}, cx={k[2]:.1f}, cy={k[3]:.1f}")
    queries_here = per_image[path]
    preds = predictor.predict(image, boxes, k, depth=depth, pose_solver=args.pose_solver,
                              box_scores=[1.0 if q.score is None else q.score
                                          for q in queries_here], paste=False)
    stem = path.stem
    frame_name = f"{args.name_prefix}{stem}"
    # A rerun into the same --out: clouds of objects the new run does not have must go.
    for stale in (out / "point_clouds" / stem).glob("object_*.ply"):
      stale.unlink()
    nocs_map, instances = compose_maps(preds, height, width, predictor.mask_threshold)
    objects, summary_objects, all_points, all_colors = [], [], [], []
    for index, (q, p) in enumerate(zip(queries_here, preds)):
      object_id = index + 1
      category, from_file = _category(q, default_category)
      if q.category is not None and not from_file:
        _warn(f"{q.where}: category {q.category!r} is not in the vocabulary; using "
              f"{default_category!r}")
      objects.append(release.ObjectAnnotation(
          object_id=object_id, category=category, rotation=p.rotation,
          translation=p.translation, size=p.size, score=p.score, box2d=p.box2d))
      ply = out / "point_clouds" / stem / f"object_{object_id}.ply"
      visualization.write_ply(ply, p.points, p.colors)
      all_points.append(p.points)
      all_colors.append(p.colors)
      summary_objects.append({
          "object_id": object_id, "category": category, "input_category": q.category,
          "category_id": q.category_id, "box2d": p.box2d, "score": p.score,
          "mask_score": p.mask_score, "box_score": p.box_score, "size": p.size,
          "rotation": p.rotation, "translation": p.translation, "corners": p.corners,
          "centroid_2d": p.centroid_2d, "pose_valid": p.pose_valid,
          "pose_source": p.pose_source, "num_points": int(len(p.points)),
          "point_cloud": ply.relative_to(out).as_posix()})
    frame = release.Frame(image_name=path.relative_to(root).as_posix(), omninocs_name=frame_name,
                          nocs_image_downscale=1.0, intrinsics=k, objects=objects,
                          image_size=(height, width))
    release.write_frame_maps(release_root, frame, release.raw_from_nocs(nocs_map, instances > 0),
                             instances)
    frames.append(frame)
    overlay = out / "overlays" / f"{stem}.png"
    visualization.write_png(overlay, render(image, preds, k, predictor.mask_threshold))
    cloud = out / "point_clouds" / f"{stem}.ply"
    visualization.write_ply(cloud, np.concatenate(all_points or [np.zeros((0, 3))]),
                            np.concatenate(all_colors or [np.zeros((0, 3), np.uint8)]))
    summary_images.append({
        "image": str(path), "omninocs_name": frame_name, "height": height, "width": width,
        "intrinsics": k, "intrinsics_source": camera_source,
        "overlay": overlay.relative_to(out).as_posix(),
        "point_cloud": cloud.relative_to(out).as_posix(), "objects": summary_objects})
  metadata = release.write_metadata(release_root, subset, args.split, frames)
  summary = {
      "checkpoint": str(checkpoint), "step": predictor.step, "pose_solver": args.pose_solver,
      "model_image_size": predictor.image_size, "mask_threshold": predictor.mask_threshold,
      "nocs_normalization": predictor.normalization,
      "release": {"root": "release", "metadata": metadata.relative_to(out).as_posix(),
                  "subset": subset, "split": args.split},
      "trace_counts": dict(predictor.trace_counts), "images": summary_images}
  text = json.dumps(summary, indent=2, default=_jsonable)
  (out / "summary.json").write_text(text)
  num_boxes = sum(len(i["objects"]) for i in summary_images)
  print(f"wrote predictions for {len(images)} image(s), {num_boxes} box(es) to {out}")
  return summary


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; returns the exit status (2 on bad input, naming it)."""
  args = build_parser().parse_args(argv)
  host_memory.maybe_reuse_freed_memory(args.host_malloc)  # Before JAX starts.
  try:
    run(args)
  except PredictError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
