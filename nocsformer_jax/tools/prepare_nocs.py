r"""NOCS + instance maps from RGB-D frames and canonical 3D boxes, in release format.

  python -m nocsformer_jax.tools.prepare_nocs --manifest=FRAMES.json --out=ROOT \
      [--data_root=DIR] [--downscale=2] [--offsets=OFFSETS.json] \
      [--normalization=diagonal] [--box_margin=0.01]

Input layout: a JSON manifest (paths relative to `--data_root`, default the
manifest's folder):

  {"subset": "kitti",              # release subset name (aliases accepted)
   "split": "train",               # train | val | test
   "depth_scale": 0.001,           # optional: PNG depth units -> metres
                                   # (default 1e-3 for PNG = millimetres, 1 for .npy)
   "frames": [
     {"image": "training/image_2/000001.png",  # -> image_name (not read)
      "depth": "depth/000001.png",             # 16-bit PNG or .npy; 0 = no depth
      "mask": "masks/000001.png",              # optional (H, W) object_id map,
                                               # 0 background, 65535 unknown
      "name": "kitti/train/000001",            # optional omninocs_name
                                               # (default: image path without extension)
      "intrinsics": {"fx":…, "fy":…, "cx":…, "cy":…},   # or [4] or 3x3, full res,
                                                         # OpenCV convention (SPEC §2)
      "image_size": [H, W],                    # optional (default: depth size)
      "downscale": 2,                          # optional, else --downscale
      "objects": [{"object_id": 1, "category": "car",
                   "rotation": 3x3, "translation": [3], "size": [3],  # source frame
                   "orientation_offset": 3x3}]}]}  # optional per-instance override

Boxes are given in the source dataset's orientation; the canonical-orientation
offsets (`nocsformer_jax.data.nocs_prep.CANONICAL_OFFSETS`, extended by
`--offsets`, JSON `{"table": [{subset, category, rotation}], "instances":
[{subset, frame, object_id, rotation}]}`) are applied before NOCS is computed.
Without a mask, the depth points inside each box are used (nearest box centre
wins). Writes `<out>/<subset>_<split>_metadata.json` and the maps.
"""

import json
import pathlib
import sys
import types

from absl import flags

from nocsformer_jax import cli
from nocsformer_jax.data import nocs_prep
from nocsformer_jax.data import release


def _read_manifest(path: pathlib.Path) -> dict:
  """The manifest JSON, checked for the layout of the module docstring."""
  try:
    manifest = json.loads(path.read_text(encoding="utf-8"))
  except json.JSONDecodeError as e:
    raise release.ReleaseError(f"manifest {str(path)!r} is not valid JSON: {e}") from None
  if not isinstance(manifest, dict):
    raise release.ReleaseError(f"manifest {str(path)!r}: expected an object with 'subset', "
                               f"'split' and 'frames', got a {type(manifest).__name__}")
  missing = [key for key in ("subset", "split", "frames") if key not in manifest]
  if missing:
    raise release.ReleaseError(f"manifest {str(path)!r}: lacks {', '.join(map(repr, missing))}")
  if not isinstance(manifest["frames"], list):
    raise release.ReleaseError(f"manifest {str(path)!r}: 'frames' must be a list")
  for index, entry in enumerate(manifest["frames"]):
    if not isinstance(entry, dict):
      raise release.ReleaseError(f"manifest {str(path)!r}: frame {index} is a "
                                 f"{type(entry).__name__}, expected an object")
  return manifest


def _frame_from_manifest(entry: dict, subset: str, split: str, downscale: float) -> release.Frame:
  image = entry.get("image")
  if not isinstance(image, str):
    raise release.ReleaseError(f"manifest frame {entry.get('name')!r}: lacks 'image'")
  name = entry.get("name") or str(pathlib.PurePosixPath(image).with_suffix(""))
  d = {"image_name": image, "omninocs_name": name,
       "nocs_image_downscale": entry.get("downscale", downscale),
       "intrinsics": entry.get("intrinsics"), "objects": entry.get("objects", [])}
  if "image_size" in entry:
    d["image_size"] = entry["image_size"]
  if d["intrinsics"] is None:
    raise release.ReleaseError(f"manifest frame {name!r}: lacks 'intrinsics'")
  return release.frame_from_json(d, subset, split)


def prepare(manifest_path: str, out: str, data_root: str | None = None, downscale: float = 1.0,
            offsets_path: str | None = None, normalization: str = "diagonal",
            box_margin: float = nocs_prep.DEFAULT_BOX_MARGIN) -> pathlib.Path:
  """Runs the tool; returns the metadata path written."""
  manifest_path = pathlib.Path(manifest_path)
  manifest = _read_manifest(manifest_path)
  subset = release.canonical_subset(manifest["subset"])
  split = manifest["split"]
  data_root = pathlib.Path(data_root) if data_root else manifest_path.parent
  depth_scale = manifest.get("depth_scale")
  offsets = (nocs_prep.OrientationOffsets.from_json(offsets_path) if offsets_path
             else nocs_prep.OrientationOffsets())
  # Every frame's metadata first: a duplicate name must fail before any map is written
  # (the second frame's maps would overwrite the first's).
  metadata = [_frame_from_manifest(entry, subset, split, downscale)
              for entry in manifest["frames"]]
  seen = {}
  for index, frame in enumerate(metadata):
    if frame.omninocs_name in seen:
      raise release.ReleaseError(
          f"{str(manifest_path)!r}: frames {seen[frame.omninocs_name]} and {index} are both "
          f"named {frame.omninocs_name!r} (names must be unique: they name the map files)")
    seen[frame.omninocs_name] = index
  frames = []
  for entry, frame in zip(manifest["frames"], metadata):
    for obj_json in entry.get("objects", []):
      if "orientation_offset" in obj_json:
        offsets.instances[(subset, frame.omninocs_name, int(obj_json["object_id"]))] = (
            nocs_prep.check_offset(obj_json["orientation_offset"],
                                    f"of {frame.omninocs_name!r} object {obj_json['object_id']}"))
    if "depth" not in entry:
      raise release.ReleaseError(f"manifest frame {frame.omninocs_name!r}: lacks 'depth'")
    depth = nocs_prep.read_depth(release.resolve(data_root, entry["depth"],
                                                 frame_name=frame.omninocs_name), depth_scale)
    mask = None
    if entry.get("mask"):
      mask = nocs_prep.read_mask(release.resolve(data_root, entry["mask"],
                                                 frame_name=frame.omninocs_name))
    frames.append(nocs_prep.prepare_frame(out, frame, depth, mask, offsets=offsets,
                                          normalization=normalization, box_margin=box_margin))
  return release.write_metadata(out, subset, split, frames)


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> types.SimpleNamespace:
  """The command line's flags."""
  defined = types.SimpleNamespace(
      manifest=flags.DEFINE_string("manifest", None, "JSON manifest (layout in the module doc).",
                                   flag_values=flag_values),
      out=flags.DEFINE_string("out", None, "Release root to write.", flag_values=flag_values),
      data_root=flags.DEFINE_string("data_root", None,
                                    "Root of the manifest's paths (default: its folder).",
                                    flag_values=flag_values),
      downscale=flags.DEFINE_float("downscale", 1.0, "Image / NOCS-map resolution.",
                                   flag_values=flag_values),
      offsets=flags.DEFINE_string("offsets", None, "JSON with extra orientation offsets.",
                                  flag_values=flag_values),
      normalization=flags.DEFINE_enum("normalization", "diagonal", ("diagonal", "per_axis"),
                                      "NOCS convention of the maps (SPEC §2).",
                                      flag_values=flag_values),
      box_margin=flags.DEFINE_float("box_margin", nocs_prep.DEFAULT_BOX_MARGIN,
                                    "Box growth per side, fraction of the diagonal.",
                                    flag_values=flag_values))
  flags.mark_flags_as_required(["manifest", "out"], flag_values=flag_values)
  return defined


def main(argv, defined: types.SimpleNamespace) -> int:
  cli.no_arguments(argv)
  args = cli.values(defined)
  try:
    path = prepare(args.manifest, args.out, args.data_root, args.downscale, args.offsets,
                   args.normalization, args.box_margin)
  except (release.ReleaseError, ValueError, KeyError, OSError) as e:
    print(f"prepare_nocs: error: {e}", file=sys.stderr)
    return 1
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  cli.run(main, define_flags)
