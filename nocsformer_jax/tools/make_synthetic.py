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

import time
import types

from absl import app
from absl import flags

from nocsformer_jax import cli
from nocsformer_jax import geometry
from nocsformer_jax.data import synthetic


def split_counts(num_frames: int) -> dict[str, int]:
  """80/10/10 train/val/test split of `num_frames`."""
  held = max(1, round(0.1 * num_frames)) if num_frames >= 3 else 0
  return {"train": num_frames - 2 * held, "val": held, "test": held}


class ImageSizeParser(flags.ArgumentParser):
  """`--image_size`: `N` (square) or `HxW`, sides >= 8 -> `(H, W)`."""

  def parse(self, argument):
    parts = str(argument).lower().replace(",", "x").split("x")
    try:
      values = [int(p) for p in parts]
    except ValueError:
      raise ValueError(f"image size {argument!r} is not N or HxW") from None
    if len(values) == 1:
      values = values * 2
    if len(values) != 2 or min(values) < 8:
      raise ValueError(f"image size {argument!r} must be N or HxW with sides >= 8")
    return values[0], values[1]

  def flag_type(self):
    return "image size"


class ImageSizeSerializer(flags.ArgumentSerializer):
  """`(H, W)` -> `HxW`, the form `ImageSizeParser` reads back."""

  def serialize(self, value):
    return "x".join(str(side) for side in value)


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> types.SimpleNamespace:
  """The command line's flags."""
  lidar = synthetic.LidarPattern()
  defined = types.SimpleNamespace(
      out=flags.DEFINE_string("out", None, "Output folder.", flag_values=flag_values),
      seed=flags.DEFINE_integer("seed", 0, "Seed of the scenes.", flag_values=flag_values),
      num_frames=flags.DEFINE_integer("num_frames", 100, "Total frames (80/10/10).",
                                      flag_values=flag_values),
      num_train=flags.DEFINE_integer("num_train", None, "Train frames (overrides the split).",
                                     flag_values=flag_values),
      num_val=flags.DEFINE_integer("num_val", None, "Val frames (overrides the split).",
                                   flag_values=flag_values),
      num_test=flags.DEFINE_integer("num_test", None, "Test frames (overrides the split).",
                                    flag_values=flag_values),
      image_size=flags.DEFINE(ImageSizeParser(), "image_size", "256x256", "N or HxW.",
                              flag_values=flag_values, serializer=ImageSizeSerializer()),
      nocs_downscale=flags.DEFINE_float("nocs_downscale", 1.0, "Image / NOCS-map resolution.",
                                        flag_values=flag_values),
      min_objects=flags.DEFINE_integer("min_objects", 3, "Fewest objects per frame.",
                                       flag_values=flag_values),
      max_objects=flags.DEFINE_integer("max_objects", 6, "Most objects per frame.",
                                       flag_values=flag_values),
      no_depth=flags.DEFINE_bool("no_depth", False, "Do not write depth PNGs.",
                                 flag_values=flag_values),
      normalization=flags.DEFINE_enum("normalization", "diagonal", geometry.NORMALIZATIONS,
                                      "NOCS convention of the maps (SPEC §2).",
                                      flag_values=flag_values),
      map_alignment=flags.DEFINE_enum(
          "map_alignment", "block", geometry.MAP_ALIGNMENTS,
          "Where map pixels sit at --nocs_downscale > 1: block-centred or a [::d] subsample "
          "(geometry.cameras).", flag_values=flag_values),
      lidar_splits=flags.DEFINE_list(
          "lidar_splits", [], "Splits whose NOCS are LiDAR-sparse (masks dense), e.g. train "
          "(synthetic.LidarPattern).", flag_values=flag_values),
      lidar_line_spacing=flags.DEFINE_float(
          "lidar_line_spacing", lidar.line_spacing_px,
          "Pixels between scan lines at the principal point.", flag_values=flag_values),
      lidar_point_spacing=flags.DEFINE_float(
          "lidar_point_spacing", lidar.point_spacing_px,
          "Pixels between points along a line at the principal point.", flag_values=flag_values),
      lidar_dropout=flags.DEFINE_float("lidar_dropout", lidar.dropout,
                                       "Share of the returns lost.", flag_values=flag_values),
      symmetric_labels=flags.DEFINE_enum(
          "symmetric_labels", "arbitrary", synthetic.SYMMETRIC_LABELS,
          "arbitrary: a symmetric object's label frame is its rendered frame turned by a random "
          "symmetry (like real annotations); as_rendered: the rendered frame.",
          flag_values=flag_values))
  flags.mark_flag_as_required("out", flag_values=flag_values)
  return defined


def main(argv, defined: types.SimpleNamespace) -> int:
  cli.no_arguments(argv)
  args = cli.values(defined)
  if args.lidar_line_spacing <= 0 or args.lidar_point_spacing <= 0 or not (
      0 <= args.lidar_dropout < 1):
    raise app.UsageError("LiDAR spacings must be > 0 and --lidar_dropout in [0, 1)")
  counts = split_counts(args.num_frames)
  for split in counts:
    override = getattr(args, f"num_{split}")
    if override is not None:
      counts[split] = override
  if min(counts.values()) < 0 or args.min_objects < 0 or args.max_objects < args.min_objects:
    raise app.UsageError("frame and object counts must be >= 0 and max_objects >= min_objects")
  start = time.perf_counter()
  root = synthetic.generate_release(
      args.out, counts, image_size=args.image_size, seed=args.seed,
      nocs_downscale=args.nocs_downscale, num_objects=(args.min_objects, args.max_objects),
      write_depth=not args.no_depth, normalization=args.normalization,
      map_alignment=args.map_alignment, lidar_splits=tuple(s for s in args.lidar_splits if s),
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
  cli.run(main, define_flags)
