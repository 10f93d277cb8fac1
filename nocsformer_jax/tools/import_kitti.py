r"""Imports KITTI object-detection frames as an OmniNOCS release (NOCS from the LiDAR).

  python -m nocsformer_jax.tools.import_kitti KITTI_DIR OUT [--frames=000000,000008]
      [--nocs_normalization=per_axis|diagonal] [--split=train] [--image_prefix=training]
      [--symlink_images]

KITTI_DIR holds the KITTI object format, `image_2/<id>.png`, `calib/<id>.txt`,
`label_2/<id>.txt` and `velodyne/<id>.bin` (or is the KITTI object root with these
under `training/`, `--image_prefix`). Every frame with a label file is imported unless
`--frames` names some. Writes, in the layout `tfds build --manual_dir=OUT` reads:

  OUT/omninocs/kitti_<split>_metadata.json          the release (overwritten)
  OUT/omninocs/kitti/<split>/<id>_nocs.png          NOCS, full resolution, LiDAR-sparse
  OUT/omninocs/kitti/<split>/<id>_instances.png     instances at the same points
  OUT/images/kitti/<image_prefix>/image_2/<id>.png  the image (copied, or a symlink)

`image_name` is `<image_prefix>/image_2/<id>.png`, so linking the KITTI object root as
`<manual_dir>/images/kitti` serves the same release. Boxes are converted to the
release's pose convention in camera 2 (object +X front, +Y left, +Z up; translation the
box centre; intrinsics from P2, OpenCV pixel convention); NOCS are those of the LiDAR
returns inside each box, nearest return per pixel (`nocsformer_jax.data.kitti` gives
the details). Car, Van, Truck, Pedestrian, Person_sitting, Cyclist and Tram become car,
van, truck, pedestrian, person, cyclist and tram; DontCare, Misc and other types are
skipped and counted in the summary printed at the end.
"""

import collections
import os
import pathlib
import shutil
import sys
import types

from absl import app
from absl import flags
import numpy as np

from nocsformer_jax import cli
from nocsformer_jax import geometry
from nocsformer_jax.data import kitti
from nocsformer_jax.data import release
from nocsformer_jax.data import validation

RELEASE_DIR = "omninocs"
IMAGES_DIR = "images"


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> types.SimpleNamespace:
  """The command line's flags (KITTI_DIR and OUT are the arguments)."""
  return types.SimpleNamespace(
      frames=flags.DEFINE_list("frames", None, "Frame ids to import (default: every label "
                               "file).", flag_values=flag_values),
      nocs_normalization=flags.DEFINE_enum(
          "nocs_normalization", "per_axis", geometry.NORMALIZATIONS,
          "NOCS of the maps: per_axis (each extent to [0, 1]) or diagonal (paper eq. 1).",
          flag_values=flag_values),
      split=flags.DEFINE_enum("split", "train", release.SPLITS, "Release split written.",
                              flag_values=flag_values),
      image_prefix=flags.DEFINE_string(
          "image_prefix", "training", "Folder of the frames inside the KITTI object root; "
          "image_name is <image_prefix>/image_2/<id>.png.", flag_values=flag_values),
      symlink_images=flags.DEFINE_bool("symlink_images", False, "Link the images into "
                                       "OUT/images instead of copying them.",
                                       flag_values=flag_values))


def frame_folder(kitti_dir: pathlib.Path, image_prefix: str) -> pathlib.Path:
  """The folder holding image_2/, calib/, ...: KITTI_DIR or KITTI_DIR/<image_prefix>."""
  nested = kitti_dir / image_prefix
  if not (kitti_dir / "image_2").is_dir() and (nested / "image_2").is_dir():
    return nested
  return kitti_dir


def image_size(path: pathlib.Path) -> tuple[int, int]:
  """`(H, W)` of an image (header only)."""
  from PIL import Image  # pylint: disable=g-import-not-at-top
  if not path.is_file():
    raise kitti.KittiError(f"image {str(path)!r} is missing")
  with Image.open(path) as im:
    return im.height, im.width


def import_release(kitti_dir, out, frame_ids=None, *, normalization: str = "per_axis",
                   split: str = "train", image_prefix: str = "training",
                   symlink_images: bool = False) -> dict:
  """Imports the frames (module doc); returns the summary `main` prints.

  Returns:
    `{"frames": [ImportedFrame], "skipped": Counter of KITTI types, "metadata": path}`.
  """
  folder = frame_folder(pathlib.Path(kitti_dir), image_prefix)
  out = pathlib.Path(out)
  root = out / RELEASE_DIR
  if frame_ids is None:
    frame_ids = sorted(p.stem for p in (folder / "label_2").glob("*.txt"))
  if not frame_ids:
    raise kitti.KittiError(f"no frames: {str(folder / 'label_2')!r} holds no label files")
  imported, skipped = [], collections.Counter()
  for frame_id in frame_ids:
    image = folder / "image_2" / f"{frame_id}.png"
    image_name = f"{image_prefix}/image_2/{frame_id}.png"
    result = kitti.import_frame(
        kitti.read_calibration(folder / "calib" / f"{frame_id}.txt"),
        kitti.read_labels(folder / "label_2" / f"{frame_id}.txt"),
        kitti.read_velodyne(folder / "velodyne" / f"{frame_id}.bin"), image_size(image),
        image_name=image_name, omninocs_name=f"{kitti.SUBSET}/{split}/{frame_id}",
        split=split, normalization=normalization)
    problems = validation.check_frame_metadata(result.frame)
    if problems:
      raise kitti.KittiError(f"frame {frame_id}: " + "; ".join(problems))
    release.write_frame_maps(root, result.frame, result.nocs_raw, result.instances)
    target = release.resolve(out / IMAGES_DIR / kitti.SUBSET, image_name)
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.is_symlink() or target.exists():
      target.unlink()
    if symlink_images:
      os.symlink(image.resolve(), target)
    else:
      shutil.copyfile(image, target)
    imported.append(result)
    skipped.update(result.skipped)
  metadata = release.write_metadata(root, kitti.SUBSET, split, [r.frame for r in imported])
  return {"frames": imported, "skipped": skipped, "metadata": metadata}


def summary(result: dict) -> str:
  """The lines `main` prints: frames, objects per category, skipped labels, NOCS pixels."""
  frames = result["frames"]
  per_category, pixels, without = collections.Counter(), 0, []
  for r in frames:
    valid = r.nocs_raw[..., 3] != 0
    pixels += int(valid.sum())
    for obj in r.frame.objects:
      per_category[obj.category] += 1
      if not np.any(valid & (r.instances == obj.object_id)):
        without.append(f"{r.frame.omninocs_name}#{obj.object_id}")
  lines = [f"wrote {len(frames)} frame(s), {sum(per_category.values())} object(s) to "
           f"{result['metadata']}",
           "  categories: " + (", ".join(f"{k} {v}" for k, v in sorted(per_category.items()))
                               or "none"),
           "  skipped labels: " + (", ".join(f"{k} {v}" for k, v in
                                             sorted(result["skipped"].items())) or "none"),
           f"  NOCS pixels: {pixels}"]
  if without:
    lines.append(f"  objects without a LiDAR return (kept as box labels): {len(without)} "
                 f"({', '.join(without[:5])}{' ...' if len(without) > 5 else ''})")
  return "\n".join(lines)


def main(argv, defined: types.SimpleNamespace) -> int:
  if len(argv) != 3:
    raise app.UsageError("give KITTI_DIR (image_2/, calib/, label_2/, velodyne/) and OUT")
  args = cli.values(defined)
  frames = [f for f in args.frames if f] if args.frames is not None else None
  try:
    result = import_release(argv[1], argv[2], frames, normalization=args.nocs_normalization,
                            split=args.split, image_prefix=args.image_prefix,
                            symlink_images=args.symlink_images)
  except (release.ReleaseError, OSError) as e:
    print(f"import_kitti: error: {e}", file=sys.stderr)
    return 1
  print(summary(result))
  return 0


if __name__ == "__main__":
  cli.run(main, define_flags)
