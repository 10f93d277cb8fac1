r"""Inference on any image: lift 2D boxes to NOCS maps, masks, metric 3D boxes and point clouds.

Command line:

    python -m nocsformer_jax.predict --checkpoint=PATH --image=FILE|DIR --boxes=FILE --out=DIR \
        [--intrinsics=fx,fy,cx,cy|FILE] [--fov_degrees=60] \
        [--pose_solver=learned|pnp|umeyama [--depth=FILE|DIR --depth_scale=1000]] \
        [--step=N] [--subset=synthetic --split=test] [--name_prefix=P] [--default_category=box]

The predictions come from `inference.NOCSformerPredictor` (model input, pose
solvers and the fields of each prediction are described there).

Box files (`--boxes`, JSON), any of:

  * `[{"box2d": [x1, y1, x2, y2], "category": str?, "score": float?,
    "object_id": int?}, ...]` (`object_id`: the id the object is written with,
    e.g. that of the ground-truth box it queries, so the benchmark pairs it
    with that box; all of an image's boxes or none);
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

Categories: the box file's category, any name (`data.categories.category_name`: the
category table's spelling of a known name or alias, else the name normalised);
without one (missing, empty, or only a numeric COCO `category_id`)
`--default_category` (`DEFAULT_CATEGORY`, "box"; the model is class-agnostic, the
category only labels the output). The original string is kept in the summary.

Outputs in `--out`:

    release/<subset>_<split>_metadata.json   release format (SPEC §3): one frame per image,
    release/<name>_nocs.png                  <name> = omninocs_name = --name_prefix + image
    release/<name>_instances.png             stem; maps at the image resolution (downscale
                                             1), objects with score, box2d;
                                             object_id = the box's, else 1 + box index; instance pixels go to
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

import dataclasses
import json
import math
import pathlib
import sys
import types
from typing import Any, Mapping, Sequence

from absl import flags
import cv2
import numpy as np

from nocsformer_jax import cli
from nocsformer_jax import geometry
from nocsformer_jax import inference
from nocsformer_jax import outputs
from nocsformer_jax import visualization
from nocsformer_jax.data import categories
from nocsformer_jax.data import release

DEFAULT_CATEGORY = "box"
DEFAULT_SUBSET = "synthetic"
DEFAULT_SPLIT = "test"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
# The API's error: bad input to the command line is reported (exit 2) the same way.
PredictError = inference.PredictError


# -- Command-line inputs ------------------------------------------------------------------------


@dataclasses.dataclass
class BoxQuery:
  """One entry of a box file."""
  box2d: np.ndarray  # (4,) x1, y1, x2, y2.
  category: str | None = None
  score: float | None = None
  category_id: Any = None
  object_id: int | None = None  # Written as the object's id (e.g. the GT box it queries).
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
  object_id = entry.get("object_id")
  if object_id is not None and (isinstance(object_id, bool) or not isinstance(object_id, int)
                                or not 1 <= object_id <= (release.UNKNOWN_ID - 1)):
    raise PredictError(f"{where}: object_id {object_id!r} is not an integer in "
                       f"1..{(release.UNKNOWN_ID - 1)}")
  return BoxQuery(box2d=box, category=None if category is None else str(category), score=score,
                  category_id=category_id, object_id=object_id, image_key=entry.get("image_id"),
                  where=where)


def object_ids(queries: Sequence[BoxQuery], image: str) -> list[int]:
  """The ids one image's objects are written with: the box file's `object_id`s (all or
  none of an image's boxes have one, each once), else `1 + box index`."""
  given = [q.object_id for q in queries if q.object_id is not None]
  if not given:
    return list(range(1, len(queries) + 1))
  if len(given) != len(queries):
    raise PredictError(f"image {image}: {len(given)} of its {len(queries)} boxes have an "
                       "object_id; give one to every box or to none")
  if len(set(given)) != len(given):
    raise PredictError(f"image {image}: object_id used by several boxes: "
                       f"{sorted(i for i in set(given) if given.count(i) > 1)}")
  return given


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
        out[p] = inference.check_intrinsics(data[hit[0]],
                                            f"--intrinsics file {value!r} entry {hit[0]!r}")
      return out
    k = inference.check_intrinsics(data, f"--intrinsics file {value!r}")
    return {p: k for p in images}
  parts = value.split(",")
  try:
    numbers = [float(v) for v in parts]
  except ValueError:
    numbers = None
  if numbers is None or len(numbers) != 4:
    raise PredictError(f"bad --intrinsics {value!r}: expected fx,fy,cx,cy (4 comma-separated "
                       "numbers) or an existing file")
  k = inference.check_intrinsics(numbers, f"--intrinsics {value!r}")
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
  """`(H, W, 3)` uint8 RGB, as displayed: OpenCV applies EXIF orientation, so the
  boxes and intrinsics a user gives refer to the image a viewer shows (16-bit
  images are divided by 256)."""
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
  """(category name, whether the box file's category was used); any non-empty name is
  kept (`categories.category_name`)."""
  name = "" if query.category is None else categories.category_name(query.category)
  return (name, True) if name else (default, False)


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


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> types.SimpleNamespace:
  """The command line's flags."""
  fv = {"flag_values": flag_values}
  defined = types.SimpleNamespace(
      checkpoint=flags.DEFINE_string(
          "checkpoint", None,
          "Training workdir (its latest checkpoint) or workdir/checkpoints/<step>.", **fv),
      step=flags.DEFINE_integer("step", None, "Checkpoint step (default: the latest).", **fv),
      image=flags.DEFINE_string("image", None, "An image file or a folder of images.", **fv),
      boxes=flags.DEFINE_string("boxes", None, "JSON box file (formats: module doc).", **fv),
      out=flags.DEFINE_string("out", None, "Output folder.", **fv),
      intrinsics=flags.DEFINE_string(
          "intrinsics", None,
          "fx,fy,cx,cy in the OpenCV convention of calibrations (pixel (i, j) centred at "
          "(j, i)), or a file (JSON camera / {image: camera} / 4 or 9 numbers); default: "
          "assumed from --fov_degrees.", **fv),
      fov_degrees=flags.DEFINE_float("fov_degrees", inference.DEFAULT_FOV_DEGREES,
                                     "Assumed horizontal field of view without --intrinsics.",
                                     **fv),
      pose_solver=flags.DEFINE_enum(
          "pose_solver", "learned", list(inference.POSE_SOLVERS),
          "learned (the model's), pnp (OpenCV on NOCS), umeyama (needs --depth).", **fv),
      depth=flags.DEFINE_string(
          "depth", None, "Metric depth for umeyama: .npy (metres) or 16-bit PNG, or a folder "
          "with <stem>.npy/.png per image.", **fv),
      depth_scale=flags.DEFINE_float("depth_scale", 1000.0, "16-bit depth PNG units per metre.",
                                     **fv),
      subset=flags.DEFINE_string("subset", DEFAULT_SUBSET,
                                 "Release subset name of the predictions' metadata file.", **fv),
      split=flags.DEFINE_enum("split", DEFAULT_SPLIT, list(release.SPLITS),
                              "Release split of the predictions' metadata file.", **fv),
      name_prefix=flags.DEFINE_string(
          "name_prefix", "", "Prepended to each image stem to give its release frame name "
          "(omninocs_name), e.g. 'synthetic/val/' to score the predictions against a release "
          "whose frames are named so.", **fv),
      default_category=flags.DEFINE_string(
          "default_category", DEFAULT_CATEGORY,
          "Category of the boxes the box file gives none.", **fv))
  flags.mark_flags_as_required(["checkpoint", "image", "boxes", "out"], **fv)
  return defined


def run(args: types.SimpleNamespace) -> dict:
  """Runs the command line on its flag values (`define_flags`' names); returns the summary.

  Raises PredictError on bad input.
  """
  # Check every input before loading the model: bad input fails fast.
  images, root, single = list_images(args.image)
  queries, image_names = load_boxes(args.boxes)
  per_image = assign_boxes(queries, images, root, image_names, single)
  try:
    subset = release.canonical_subset(args.subset)
  except release.ReleaseError as e:
    raise PredictError(f"--subset: {e}") from None
  default_category = categories.category_name(args.default_category)
  if not default_category:
    raise PredictError(f"--default_category {args.default_category!r} is empty")
  if not math.isfinite(args.fov_degrees) or not 0 < args.fov_degrees < 180:
    raise PredictError(f"--fov_degrees {args.fov_degrees} must be in (0, 180)")
  if not math.isfinite(args.depth_scale) or args.depth_scale <= 0:
    raise PredictError(f"--depth_scale {args.depth_scale} must be finite and > 0 (PNG depth "
                       "units per metre)")
  if args.pose_solver == "umeyama" and args.depth is None:
    raise PredictError("--pose_solver=umeyama needs --depth")
  prefix = pathlib.PurePosixPath(args.name_prefix or ".")
  if args.name_prefix and (prefix.is_absolute() or ".." in prefix.parts
                           or "\\" in args.name_prefix):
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
    boxes, clipped = inference.check_boxes(np.stack([q.box2d for q in per_image[path]])
                                 if per_image[path] else np.zeros((0, 4)),
                                 image.shape[0], image.shape[1],
                                 where=f"{pathlib.Path(args.boxes).name} (image {path.name})")
    for q, was in zip(per_image[path], clipped):
      if was:
        _warn(f"{q.where}: box {q.box2d.tolist()} reaches past the {image.shape[1]}x"
              f"{image.shape[0]} image {path.name}; clipped")
    depth = (read_depth(args.depth, path, single, image.shape[:2], args.depth_scale)
             if args.depth is not None else None)
    loaded[path] = (image, boxes, depth, object_ids(per_image[path], path.name))
  checkpoint = args.checkpoint
  # Names a missing checkpoint before JAX starts.
  inference.resolve_checkpoint(checkpoint, args.step)

  predictor = inference.NOCSformerPredictor.from_checkpoint(checkpoint, args.step, args.fov_degrees)
  release_root = out / "release"
  frames, summary_images = [], []
  for path in images:
    image, boxes, depth, ids = loaded[path]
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
    nocs_map, instances = outputs.compose_maps(preds, height, width, predictor.mask_threshold,
                                                 object_ids=ids)
    objects, summary_objects, all_points, all_colors = [], [], [], []
    for q, p, object_id in zip(queries_here, preds, ids):
      category, from_file = _category(q, default_category)
      if q.category is not None and not from_file:
        _warn(f"{q.where}: empty category {q.category!r}; using {default_category!r}")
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
                          nocs_image_downscale=1.0, intrinsics=geometry.intrinsics_from_opencv(k),
                          objects=objects,
                          image_size=(height, width))
    release.write_frame_maps(release_root, frame, release.raw_from_nocs(nocs_map, instances > 0),
                             instances)
    frames.append(frame)
    overlay = out / "overlays" / f"{stem}.png"
    visualization.write_png(overlay, inference.render(image, preds, k, predictor.mask_threshold))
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
      "backbone": inference.backbone_origin(predictor.config),
      "release": {"root": "release", "metadata": metadata.relative_to(out).as_posix(),
                  "subset": subset, "split": args.split},
      "trace_counts": dict(predictor.trace_counts), "images": summary_images}
  text = json.dumps(summary, indent=2, default=_jsonable)
  (out / "summary.json").write_text(text)
  num_boxes = sum(len(i["objects"]) for i in summary_images)
  print(f"wrote predictions for {len(images)} image(s), {num_boxes} box(es) to {out}")
  return summary


def main(argv, defined: types.SimpleNamespace) -> int:
  """The command line's exit status: 2 on bad input, naming it."""
  cli.no_arguments(argv)
  try:
    run(cli.values(defined))
  except PredictError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  cli.run(main, define_flags)
