"""OmniNOCS release format (SPEC §3): read, write and resolve release folders.

A release root holds, per subset and split, `<subset>_<split>_metadata.json`:
a JSON list with one entry per frame,

  {"image_name": str,                 # RGB path inside the source dataset
   "omninocs_name": str,              # prefix (relative to root) of the maps
   "nocs_image_downscale": float,     # image resolution / map resolution
   "intrinsics": {"fx", "fy", "cx", "cy"},  # full-res image, OpenCV convention (SPEC §2)
   "image_size": [H, W],              # optional (written by this project)
   "objects": [{"object_id": int, "category": str, "rotation": 3x3,
                "translation": [3], "size": [3],
                "score": float,       # predictions only
                "box2d": [x1, y1, x2, y2]}]}   # optional

and the maps `<omninocs_name>_nocs.png` (16-bit, 4 channels in FILE order
X, Y, Z, valid; value / 65535 = NOCS) and `<omninocs_name>_instances.png`
(16-bit, 1 channel: object_id, 0 = background, 65535 = unknown).

OpenCV decodes colour PNGs as B, G, R(, A); this module undoes that swap itself
(`_FILE_FROM_CV2`), so arrays returned here are always in file channel order.
Frames with no objects are valid and kept. Every path taken from metadata
must stay inside the root (`resolve`).

Structural checks (types, shapes, required keys) happen when parsing; semantic
checks (rotations, sizes, map sizes, ids, categories) live in
`nocsformer_jax.data.validation`.
"""

import dataclasses
import json
import os
import pathlib
import re
from typing import Any, Iterator

import cv2
import numpy as np

from nocsformer_jax import geometry

# Canonical subset names (as released) -> accepted aliases (matched
# case-insensitively, together with the canonical name itself).
SUBSETS: dict[str, tuple[str, ...]] = {
    "kitti": ("kitti3d", "kitti_3d", "kitti-3d"),
    "vkitti": ("virtual_kitti", "virtualkitti", "vkitti2", "virtual-kitti"),
    "nuscenes": ("nusc", "nu_scenes", "nu-scenes"),
    "waymo": ("waymo_open", "wod"),
    "cityscapes": ("cityscapes3d", "cityscapes_3d", "cityscapes-3d"),
    "hypersim": ("ml_hypersim", "ml-hypersim"),
    "Objectron": ("objectron",),
    "ARKitScenes": ("arkitscenes", "arkit", "arkit_scenes"),
    "NOCSreal275": ("nocsreal275", "real275", "nocs_real275", "nocs-real275", "nocs"),
    "sunrgbd": ("sun_rgbd", "sun-rgbd", "sunrgb-d"),
    "synthetic": ("synth",),
}
SPLITS = ("train", "val", "test")
UNKNOWN_ID = 65535
BACKGROUND_ID = 0
NOCS_MAX = 65535  # uint16 value of NOCS coordinate 1.0.

NOCS_SUFFIX = "_nocs.png"
INSTANCES_SUFFIX = "_instances.png"
METADATA_SUFFIX = "_metadata.json"

_ALIASES = {}
for _canonical, _aliases in SUBSETS.items():
  for _name in (_canonical,) + _aliases:
    _ALIASES[_name.lower()] = _canonical

# cv2 array channel c holds file channel _FILE_FROM_CV2[c] (B,G,R,A <-> R,G,B,A);
# the permutation is its own inverse, so it converts both ways.
_FILE_FROM_CV2 = (2, 1, 0, 3)
_METADATA_RE = re.compile(r"^(?P<subset>.+)_(?P<split>[^_]+)" + re.escape(METADATA_SUFFIX) + r"$")


class ReleaseError(ValueError):
  """A release folder entry is malformed; the message names the frame/file."""


def canonical_subset(name: str) -> str:
  """Canonical subset name for `name` (case-insensitive, aliases accepted)."""
  try:
    return _ALIASES[str(name).lower()]
  except KeyError:
    raise ReleaseError(
        f"unknown subset {name!r}; expected one of {sorted(SUBSETS)} (or an alias)") from None


@dataclasses.dataclass
class ObjectAnnotation:
  """One annotated (or predicted) object."""
  object_id: int
  category: str
  rotation: np.ndarray  # (3, 3) float64 object->camera.
  translation: np.ndarray  # (3,) metres, camera frame, box centre.
  size: np.ndarray  # (3,) metres, full extents along object X, Y, Z.
  score: float | None = None  # Predictions only.
  box2d: np.ndarray | None = None  # (4,) x1, y1, x2, y2 image pixels, optional.


@dataclasses.dataclass
class Frame:
  """One frame's metadata entry."""
  image_name: str
  omninocs_name: str
  nocs_image_downscale: float
  # (4,) [fx, fy, cx, cy] float64 of the full-res image, in the library's pixel-centre
  # convention (geometry.cameras); the metadata file holds them in OpenCV's.
  intrinsics: np.ndarray
  objects: list[ObjectAnnotation]
  subset: str = ""
  split: str = ""
  image_size: tuple[int, int] | None = None  # (H, W) full-res, if known.


# -- Paths --------------------------------------------------------------------


def resolve(root: Any, relative: str, *, frame_name: str | None = None) -> pathlib.Path:
  """`root / relative`, refusing absolute paths and paths that climb out of root.

  The check is lexical (after normalising `.` and `..`), so a release that
  lives behind a symlink still works.

  Raises:
    ReleaseError: naming the path (and `frame_name` when given).
  """
  where = f"frame {frame_name!r}: " if frame_name is not None else ""
  if not isinstance(relative, str) or not relative:
    raise ReleaseError(f"{where}path {relative!r} is empty or not a string")
  if "\x00" in relative:
    raise ReleaseError(f"{where}path {relative!r} contains a NUL byte")
  posix = relative.replace("\\", "/")
  if posix.startswith("/") or os.path.isabs(relative) or re.match(r"^[A-Za-z]:", posix):
    raise ReleaseError(f"{where}path {relative!r} is absolute; release paths must be relative to the root")
  normal = os.path.normpath(posix)
  if normal == ".." or normal.startswith("../") or normal.startswith(".." + os.sep):
    raise ReleaseError(f"{where}path {relative!r} escapes the release root")
  return pathlib.Path(root) / normal


def nocs_path(root: Any, frame: Frame) -> pathlib.Path:
  """Path of the frame's `_nocs.png` (checked to stay inside root)."""
  return resolve(root, frame.omninocs_name + NOCS_SUFFIX, frame_name=frame.omninocs_name)


def instances_path(root: Any, frame: Frame) -> pathlib.Path:
  """Path of the frame's `_instances.png` (checked to stay inside root)."""
  return resolve(root, frame.omninocs_name + INSTANCES_SUFFIX, frame_name=frame.omninocs_name)


def metadata_path(root: Any, subset: str, split: str) -> pathlib.Path:
  """`root/<subset>_<split>_metadata.json` with the canonical subset name."""
  if split not in SPLITS:
    raise ReleaseError(f"unknown split {split!r}; expected one of {SPLITS}")
  return pathlib.Path(root) / f"{canonical_subset(subset)}_{split}{METADATA_SUFFIX}"


def parse_metadata_name(path: Any) -> tuple[str, str]:
  """`(subset, split)` from a metadata file name; subset canonical when known.

  Raises:
    ReleaseError: the name is not `<subset>_<split>_metadata.json`.
  """
  name = pathlib.Path(path).name
  match = _METADATA_RE.match(name)
  if match is None:
    raise ReleaseError(f"{path}: metadata file name is not <subset>_<split>{METADATA_SUFFIX}")
  subset = _ALIASES.get(match["subset"].lower(), match["subset"])
  return subset, match["split"]


def metadata_files(root: Any, subset: str | None = None,
                   split: str | None = None) -> list[tuple[str, str, pathlib.Path]]:
  """`(subset, split, path)` of the metadata files under root, sorted by path.

  Subset names are canonicalised when known (unknown ones are returned as
  written; the validator reports them). `subset` / `split` filter the list.
  """
  root = pathlib.Path(root)
  if not root.is_dir():
    raise ReleaseError(f"release root {str(root)!r} is not a directory")
  want_subset = canonical_subset(subset) if subset is not None else None
  out = []
  for path in sorted(root.glob("*" + METADATA_SUFFIX)):
    file_subset, file_split = parse_metadata_name(path)
    if want_subset is not None and file_subset != want_subset:
      continue
    if split is not None and file_split != split:
      continue
    out.append((file_subset, file_split, path))
  return out


# -- JSON <-> dataclasses -------------------------------------------------------


def _float_array(value: Any, shape: tuple[int, ...], what: str, where: str) -> np.ndarray:
  try:
    arr = np.asarray(value, dtype=np.float64)
  except (TypeError, ValueError):
    raise ReleaseError(f"{where}: {what} is not numeric: {value!r}") from None
  if arr.shape != shape:
    raise ReleaseError(f"{where}: {what} has shape {arr.shape}, expected {shape}")
  return arr


def _intrinsics_from_json(value: Any, where: str) -> np.ndarray:
  if isinstance(value, dict):
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in value]
    if missing:
      raise ReleaseError(f"{where}: intrinsics lack {missing}")
    value = [value[k] for k in ("fx", "fy", "cx", "cy")]
  if isinstance(value, str):
    raise ReleaseError(f"{where}: intrinsics is not numeric: {value!r}")
  try:
    arr = np.asarray(value, dtype=np.float64)
  except (TypeError, ValueError):  # Ragged lists, strings or nested lists in fx/fy/cx/cy.
    raise ReleaseError(f"{where}: intrinsics is not numeric: {value!r}") from None
  if arr.shape == (3, 3):  # A K matrix.
    try:
      arr = geometry.intrinsics_vector(arr)
    except ValueError as e:
      raise ReleaseError(f"{where}: intrinsics: {e}") from None
  return _float_array(arr, (4,), "intrinsics", where)


def _object_from_json(d: Any, where: str) -> ObjectAnnotation:
  if not isinstance(d, dict):
    raise ReleaseError(f"{where}: object entry is not a JSON object: {d!r}")
  for key in ("object_id", "category", "rotation", "translation", "size"):
    if key not in d:
      raise ReleaseError(f"{where}: object lacks {key!r}")
  object_id = d["object_id"]
  if isinstance(object_id, bool) or not isinstance(object_id, (int, float)) or (
      isinstance(object_id, float) and not object_id.is_integer()):
    raise ReleaseError(f"{where}: object_id {object_id!r} is not an integer")
  where = f"{where}, object {int(object_id)}"
  if not isinstance(d["category"], str):
    raise ReleaseError(f"{where}: category {d['category']!r} is not a string")
  score = d.get("score")
  if score is not None:
    if isinstance(score, bool) or not isinstance(score, (int, float)):
      raise ReleaseError(f"{where}: score {score!r} is not a number")
    score = float(score)
  box2d = d.get("box2d")
  if box2d is not None:
    box2d = _float_array(box2d, (4,), "box2d", where)
  return ObjectAnnotation(
      object_id=int(object_id), category=d["category"],
      rotation=_float_array(d["rotation"], (3, 3), "rotation", where),
      translation=_float_array(d["translation"], (3,), "translation", where),
      size=_float_array(d["size"], (3,), "size", where),
      score=score, box2d=box2d)


def frame_from_json(d: Any, subset: str = "", split: str = "") -> Frame:
  """Parses one metadata entry (structure only; see `validation` for semantics).

  Raises:
    ReleaseError: naming the frame and the malformed field.
  """
  if not isinstance(d, dict):
    raise ReleaseError(f"{subset}/{split}: frame entry is not a JSON object: {str(d)[:80]!r}")
  name = d.get("omninocs_name")
  where = f"frame {name!r}"
  for key in ("image_name", "omninocs_name", "nocs_image_downscale", "intrinsics"):
    if key not in d:
      raise ReleaseError(f"{where}: lacks {key!r}")
  if not isinstance(name, str) or not name:
    raise ReleaseError(f"{where}: omninocs_name must be a non-empty string")
  if not isinstance(d["image_name"], str):
    raise ReleaseError(f"{where}: image_name {d['image_name']!r} is not a string")
  downscale = d["nocs_image_downscale"]
  if isinstance(downscale, bool) or not isinstance(downscale, (int, float)):
    raise ReleaseError(f"{where}: nocs_image_downscale {downscale!r} is not a number")
  try:
    downscale = float(downscale)
  except OverflowError:  # A JSON integer beyond float range.
    raise ReleaseError(f"{where}: nocs_image_downscale {downscale!r} is out of range") from None
  objects = d.get("objects", [])
  if not isinstance(objects, list):
    raise ReleaseError(f"{where}: objects is not a list")
  image_size = d.get("image_size")
  if image_size is not None:
    if (not isinstance(image_size, (list, tuple)) or len(image_size) != 2 or
        not all(isinstance(v, int) and not isinstance(v, bool) for v in image_size)):
      raise ReleaseError(f"{where}: image_size {image_size!r} is not [H, W] integers")
    image_size = (int(image_size[0]), int(image_size[1]))
  return Frame(
      image_name=d["image_name"], omninocs_name=name,
      nocs_image_downscale=downscale,
      # The file holds OpenCV-convention intrinsics (SPEC §2); a Frame holds the library's.
      intrinsics=geometry.intrinsics_from_opencv(_intrinsics_from_json(d["intrinsics"], where)),
      objects=[_object_from_json(o, where) for o in objects],
      subset=subset, split=split, image_size=image_size)


def _to_list(x: np.ndarray) -> list:
  return np.asarray(x, dtype=np.float64).tolist()


def frame_to_json(frame: Frame) -> dict:
  """The metadata entry of `frame` (subset/split live in the file name)."""
  opencv = geometry.intrinsics_to_opencv(np.asarray(frame.intrinsics, np.float64).reshape(4))
  fx, fy, cx, cy = (float(v) for v in opencv)
  out = {
      "image_name": frame.image_name,
      "omninocs_name": frame.omninocs_name,
      "nocs_image_downscale": float(frame.nocs_image_downscale),
      "intrinsics": {"fx": fx, "fy": fy, "cx": cx, "cy": cy},
  }
  if frame.image_size is not None:
    out["image_size"] = [int(frame.image_size[0]), int(frame.image_size[1])]
  objects = []
  for obj in frame.objects:
    o = {
        "object_id": int(obj.object_id),
        "category": obj.category,
        "rotation": _to_list(obj.rotation),
        "translation": _to_list(obj.translation),
        "size": _to_list(obj.size),
    }
    if obj.score is not None:
      o["score"] = float(obj.score)
    if obj.box2d is not None:
      o["box2d"] = _to_list(obj.box2d)
    objects.append(o)
  out["objects"] = objects
  return out


def read_metadata(path: Any, subset: str = "", split: str = "") -> list[Frame]:
  """All frames of one metadata file."""
  return list(_iter_metadata(pathlib.Path(path), subset, split))


def _iter_metadata(path: pathlib.Path, subset: str, split: str) -> Iterator[Frame]:
  try:
    with open(path, "r", encoding="utf-8") as f:
      entries = json.load(f)
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ReleaseError(f"{path}: cannot read metadata: {e}") from None
  if not isinstance(entries, list):
    raise ReleaseError(f"{path}: metadata is not a JSON list of frames")
  for index, entry in enumerate(entries):
    try:
      yield frame_from_json(entry, subset, split)
    except ReleaseError as e:
      raise ReleaseError(f"{path.name} entry {index}: {e}") from None


def read_frames(root: Any, subset: str | None = None, split: str | None = None) -> Iterator[Frame]:
  """Streams every frame of the release (metadata files in sorted order)."""
  for file_subset, file_split, path in metadata_files(root, subset, split):
    yield from _iter_metadata(path, file_subset, file_split)


def write_metadata(root: Any, subset: str, split: str, frames: list[Frame]) -> pathlib.Path:
  """Writes `root/<subset>_<split>_metadata.json`; returns its path."""
  path = metadata_path(root, subset, split)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(path.name + ".tmp")
  with open(tmp, "w", encoding="utf-8") as f:
    json.dump([frame_to_json(fr) for fr in frames], f)
  os.replace(tmp, path)  # Readers never see half a file.
  return path


# -- Maps ---------------------------------------------------------------------


def _imread16(path: pathlib.Path, frame: Frame, what: str) -> np.ndarray:
  if not path.is_file():
    raise ReleaseError(f"frame {frame.omninocs_name!r}: {what} map {str(path)!r} is missing")
  image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
  if image is None:
    raise ReleaseError(f"frame {frame.omninocs_name!r}: {what} map {str(path)!r} cannot be decoded")
  if image.dtype != np.uint16:
    raise ReleaseError(
        f"frame {frame.omninocs_name!r}: {what} map {str(path)!r} is {image.dtype}, expected 16-bit")
  return image


def read_nocs_raw(root: Any, frame: Frame) -> np.ndarray:
  """`(h, w, 4)` uint16 NOCS map in file channel order X, Y, Z, valid."""
  image = _imread16(nocs_path(root, frame), frame, "NOCS")
  if image.ndim != 3 or image.shape[2] != 4:
    raise ReleaseError(f"frame {frame.omninocs_name!r}: NOCS map has shape {image.shape}, "
                       "expected (h, w, 4) (X, Y, Z, valid)")
  return np.ascontiguousarray(image[..., _FILE_FROM_CV2])


def nocs_from_raw(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """uint16 `(h, w, 4)` -> (NOCS float32 `(h, w, 3)` in [0, 1], valid bool `(h, w)`)."""
  return raw[..., :3].astype(np.float32) / np.float32(NOCS_MAX), raw[..., 3] != 0


def raw_from_nocs(nocs: np.ndarray, valid: np.ndarray) -> np.ndarray:
  """NOCS `(h, w, 3)` in [0, 1] + valid `(h, w)` -> uint16 `(h, w, 4)` (invalid = 0)."""
  valid = np.asarray(valid, bool)
  q = np.round(np.clip(np.asarray(nocs, np.float64), 0.0, 1.0) * NOCS_MAX).astype(np.uint16)
  q[~valid] = 0
  return np.concatenate([q, (valid * NOCS_MAX).astype(np.uint16)[..., None]], axis=-1)


def read_nocs(root: Any, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
  """(NOCS float32 `(h, w, 3)` in [0, 1], valid bool `(h, w)`)."""
  return nocs_from_raw(read_nocs_raw(root, frame))


def read_instances(root: Any, frame: Frame) -> np.ndarray:
  """`(h, w)` uint16 instance map (object_id, 0 background, 65535 unknown)."""
  image = _imread16(instances_path(root, frame), frame, "instances")
  if image.ndim == 3 and image.shape[2] == 1:
    image = image[..., 0]
  if image.ndim != 2:
    raise ReleaseError(f"frame {frame.omninocs_name!r}: instances map has shape {image.shape}, "
                       "expected (h, w) single channel")
  return image


def write_frame_maps(root: Any, frame: Frame, nocs_raw: np.ndarray, instances: np.ndarray) -> None:
  """Writes the frame's `_nocs.png` (file order X, Y, Z, valid) and `_instances.png`."""
  nocs_raw, instances = np.asarray(nocs_raw), np.asarray(instances)
  name = frame.omninocs_name
  if nocs_raw.dtype != np.uint16 or nocs_raw.ndim != 3 or nocs_raw.shape[2] != 4:
    raise ReleaseError(f"frame {name!r}: NOCS map must be uint16 (h, w, 4), got "
                       f"{nocs_raw.dtype} {nocs_raw.shape}")
  if instances.ndim == 3 and instances.shape[2] == 1:
    instances = instances[..., 0]
  if instances.dtype != np.uint16 or instances.shape != nocs_raw.shape[:2]:
    raise ReleaseError(f"frame {name!r}: instances must be uint16 {nocs_raw.shape[:2]}, got "
                       f"{instances.dtype} {instances.shape}")
  for path, image in ((nocs_path(root, frame), nocs_raw[..., _FILE_FROM_CV2]),
                      (instances_path(root, frame), instances)):
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(image)):
      raise ReleaseError(f"frame {name!r}: cannot write {str(path)!r}")
