r"""Imports KITTI object-detection frames as an OmniNOCS release (NOCS from the LiDAR).

  python -m nocsformer_jax.tools.import_kitti KITTI_DIR OUT [--frames=000000,000008]
      [--nocs_normalization=per_axis|diagonal] [--split=train] [--image_prefix=training]
      [--symlink_images] [--overlays]

KITTI_DIR holds the KITTI object format, `image_2/<id>.png`, `calib/<id>.txt`,
`label_2/<id>.txt` and `velodyne/<id>.bin` (or is the KITTI object root with these
under `training/`, `--image_prefix`). Every frame with a label file is imported unless
`--frames` names some. Writes, in the layout `tfds build --manual_dir=OUT` reads:

  OUT/omninocs/kitti_<split>_metadata.json          the release (overwritten)
  OUT/omninocs/kitti/<split>/<id>_nocs.png          NOCS, full resolution, LiDAR-sparse
  OUT/omninocs/kitti/<split>/<id>_instances.png     instances at the same points
  OUT/images/kitti/<image_prefix>/image_2/<id>.png  the image (copied, or a symlink)
  OUT/boxes/<split>/<id>.json                       the labelled 2D boxes, in the box file
                                                    format of `nocsformer_jax.predict`
  OUT/overlays/<split>/<id>.png                     with --overlays: the image with the 3D
                                                    boxes (front face magenta, axes X red,
                                                    Y green, Z blue) and the NOCS points

`image_name` is `<image_prefix>/image_2/<id>.png`, so linking the KITTI object root as
`<manual_dir>/images/kitti` serves the same release. Boxes are converted to the
release's pose convention in camera 2 (object +X front, +Y left, +Z up; translation the
box centre; intrinsics from P2, OpenCV pixel convention); NOCS are those of the LiDAR
returns inside each box, nearest return per pixel (`nocsformer_jax.data.kitti` gives
the details). Car, Van, Truck, Pedestrian, Person_sitting, Cyclist and Tram become car,
van, truck, pedestrian, person, cyclist and tram; DontCare, Misc and other types are
skipped and counted in the summary printed at the end.

The box files list `{"box2d", "category", "object_id"}` per imported object: KITTI's 2D box
in the library's box convention (the whole image is `(0, 0, W, H)`): KITTI's boxes give
the first and last pixel column and row they cover (those of truncated objects end at
`W - 1`, `H - 1`), so `(x1, y1, x2 + 1, y2 + 1)`, clipped to the image; with the object's
release id, so `predict --boxes=OUT/boxes/<split>/<id>.json --subset=kitti
--split=<split> --name_prefix=kitti/<split>/` writes predictions `benchmark` pairs with
the release's objects.
"""

import collections
import json
import os
import pathlib
import shutil
import sys
import types

from absl import app
from absl import flags
import cv2
import numpy as np

from nocsformer_jax import cli
from nocsformer_jax import geometry
from nocsformer_jax import visualization
from nocsformer_jax.data import kitti
from nocsformer_jax.data import release
from nocsformer_jax.data import validation

RELEASE_DIR = "omninocs"
IMAGES_DIR = "images"
BOXES_DIR = "boxes"
OVERLAYS_DIR = "overlays"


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
                                       flag_values=flag_values),
      overlays=flags.DEFINE_bool("overlays", False, "Also draw each frame's boxes and NOCS "
                                 "points into OUT/overlays/<split>/<id>.png.",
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


def read_rgb(path: pathlib.Path) -> np.ndarray:
  """`(H, W, 3)` uint8 RGB of an image (palette and grey PNGs converted)."""
  from PIL import Image  # pylint: disable=g-import-not-at-top
  with Image.open(path) as im:
    return np.asarray(im.convert("RGB"), np.uint8)


def overlay(image_rgb: np.ndarray, result: kitti.ImportedFrame, point_radius: int = 2
            ) -> np.ndarray:
  """The image with the frame's 3D boxes, object axes and NOCS points (coloured by NOCS)."""
  frame = result.frame
  out = np.ascontiguousarray((0.75 * np.asarray(image_rgb, np.float64)).astype(np.uint8))
  for obj in frame.objects:
    out = visualization.draw_box(out, obj.rotation, obj.translation, obj.size,
                                 frame.intrinsics, thickness=2)
    out = visualization.draw_axes(out, obj.rotation, obj.translation,
                                  0.5 * float(np.min(obj.size)), frame.intrinsics)
  nocs, valid = release.nocs_from_raw(result.nocs_raw)
  rows, cols = np.nonzero(valid)
  for i, j, color in zip(rows, cols, visualization.nocs_to_rgb(nocs[rows, cols])):
    cv2.circle(out, (int(j), int(i)), point_radius, tuple(int(c) for c in color), -1)
  for obj in frame.objects:
    pixels = int(np.count_nonzero(valid & (result.instances == obj.object_id)))
    u, v = geometry.project(obj.translation[None], frame.intrinsics)[0]
    visualization.put_label(out, f"{obj.object_id} {obj.category} ({pixels})",
                            (int(u) - 30, int(v) - 10))
  return out


def write_boxes(path: pathlib.Path, result: kitti.ImportedFrame) -> None:
  """The frame's labelled 2D boxes as a `predict --boxes` file (module doc)."""
  h, w = result.frame.image_size
  limit = np.array([w, h, w, h], np.float64)
  boxes = [{"box2d": np.clip(box + [0., 0., 1., 1.], 0, limit).tolist(),
            "category": obj.category, "object_id": obj.object_id}
           for obj, box in zip(result.frame.objects, result.boxes2d)]
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_text(json.dumps(boxes, indent=1) + "\n")


def import_release(kitti_dir, out, frame_ids=None, *, normalization: str = "per_axis",
                   split: str = "train", image_prefix: str = "training",
                   symlink_images: bool = False, overlays: bool = False) -> dict:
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
    write_boxes(out / BOXES_DIR / split / f"{frame_id}.json", result)
    if overlays:
      path = out / OVERLAYS_DIR / split / f"{frame_id}.png"
      path.parent.mkdir(parents=True, exist_ok=True)
      visualization.write_png(path, overlay(read_rgb(image), result))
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
                            symlink_images=args.symlink_images, overlays=args.overlays)
  except (release.ReleaseError, OSError) as e:
    print(f"import_kitti: error: {e}", file=sys.stderr)
    return 1
  print(summary(result))
  return 0


if __name__ == "__main__":
  cli.run(main, define_flags)
