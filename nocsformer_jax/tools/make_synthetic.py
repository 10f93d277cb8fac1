r"""Writes a synthetic release-format dataset (plus its RGB images and depth).

  python -m nocsformer_jax.tools.make_synthetic --out=DIR [--seed=0] [--num_frames=100]
      [--image_size=256 | --image_size=192x256] [--nocs_downscale=1]
      [--num_train=N --num_val=N --num_test=N] [--min_objects=3 --max_objects=6]
      [--normalization=diagonal|per_axis] [--map_alignment=block|subsample]
      [--lidar_splits=train [--lidar_line_spacing=8 --lidar_point_spacing=3
       --lidar_dropout=0.1]] [--symmetric_labels=arbitrary|as_rendered]

`--num_frames` is split 80/10/10 into train/val/test (each of val/test at
least 1 when num_frames >= 3); `--num_train/--num_val/--num_test` override.
Layout (see `nocsformer_jax.data.synthetic`):

  DIR/omninocs/              release root (synthetic_<split>_metadata.json + maps)
  DIR/images/synthetic/      RGB images; metadata image_name is relative to it
  DIR/depth/synthetic/       16-bit depth PNGs in millimetres, same names

Frames are deterministic per (seed, split, index).
"""

import argparse
import sys
import time

from nocsformer_jax import geometry
from nocsformer_jax.data import synthetic


def split_counts(num_frames: int) -> dict[str, int]:
  """80/10/10 train/val/test split of `num_frames`."""
  held = max(1, round(0.1 * num_frames)) if num_frames >= 3 else 0
  return {"train": num_frames - 2 * held, "val": held, "test": held}


def _image_size(text: str) -> tuple[int, int]:
  parts = text.lower().replace(",", "x").split("x")
  try:
    values = [int(p) for p in parts]
  except ValueError:
    raise argparse.ArgumentTypeError(f"image size {text!r} is not N or HxW") from None
  if len(values) == 1:
    values = values * 2
  if len(values) != 2 or min(values) < 8:
    raise argparse.ArgumentTypeError(f"image size {text!r} must be N or HxW with sides >= 8")
  return values[0], values[1]


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m nocsformer_jax.tools.make_synthetic",
                                   description=__doc__.split("\n\n")[0])
  parser.add_argument("--out", required=True, help="output folder")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--num_frames", type=int, default=100, help="total frames (80/10/10)")
  parser.add_argument("--num_train", type=int, default=None)
  parser.add_argument("--num_val", type=int, default=None)
  parser.add_argument("--num_test", type=int, default=None)
  parser.add_argument("--image_size", type=_image_size, default=(256, 256), help="N or HxW")
  parser.add_argument("--nocs_downscale", type=float, default=1.0)
  parser.add_argument("--min_objects", type=int, default=3)
  parser.add_argument("--max_objects", type=int, default=6)
  parser.add_argument("--no_depth", action="store_true", help="do not write depth PNGs")
  parser.add_argument("--normalization", default="diagonal", choices=geometry.NORMALIZATIONS,
                      help="NOCS convention of the maps (SPEC §2)")
  parser.add_argument("--map_alignment", default="block", choices=geometry.MAP_ALIGNMENTS,
                      help="where map pixels sit at --nocs_downscale > 1: block-centred or a "
                           "[::d] subsample (geometry.cameras)")
  parser.add_argument("--lidar_splits", default="",
                      help="comma-separated splits whose NOCS are LiDAR-sparse (masks dense), "
                           "e.g. train (synthetic.LidarPattern)")
  default = synthetic.LidarPattern()
  parser.add_argument("--lidar_line_spacing", type=float, default=default.line_spacing_px,
                      help="px between scan lines at the principal point")
  parser.add_argument("--lidar_point_spacing", type=float, default=default.point_spacing_px,
                      help="px between points along a line at the principal point")
  parser.add_argument("--lidar_dropout", type=float, default=default.dropout,
                      help="share of the returns lost")
  parser.add_argument("--symmetric_labels", default="arbitrary",
                      choices=synthetic.SYMMETRIC_LABELS,
                      help="arbitrary: a symmetric object's label frame is its rendered frame "
                           "turned by a random symmetry (like real annotations); as_rendered")
  args = parser.parse_args(argv)
  lidar_splits = tuple(s for s in args.lidar_splits.split(",") if s)
  if args.lidar_line_spacing <= 0 or args.lidar_point_spacing <= 0 or not (
      0 <= args.lidar_dropout < 1):
    parser.error("LiDAR spacings must be > 0 and --lidar_dropout in [0, 1)")
  counts = split_counts(args.num_frames)
  for split in counts:
    override = getattr(args, f"num_{split}")
    if override is not None:
      counts[split] = override
  if min(counts.values()) < 0 or args.min_objects < 0 or args.max_objects < args.min_objects:
    parser.error("frame and object counts must be >= 0 and max_objects >= min_objects")
  start = time.perf_counter()
  root = synthetic.generate_release(
      args.out, counts, image_size=args.image_size, seed=args.seed,
      nocs_downscale=args.nocs_downscale, num_objects=(args.min_objects, args.max_objects),
      write_depth=not args.no_depth, normalization=args.normalization,
      map_alignment=args.map_alignment, lidar_splits=lidar_splits,
      lidar=synthetic.LidarPattern(args.lidar_line_spacing, args.lidar_point_spacing,
                                   args.lidar_dropout),
      symmetric_labels=args.symmetric_labels)
  total = sum(counts.values())
  elapsed = time.perf_counter() - start
  print(f"wrote {total} frames ({counts}) in {elapsed:.1f} s "
        f"({total / max(elapsed, 1e-9):.1f} frames/s) to {root}; "
        f"images in {synthetic.images_root(args.out)}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
