r"""Validates an OmniNOCS release-format folder and prints a report.

  python -m nocsformer_jax.tools.validate_release ROOT [--subset=NAME] [--split=NAME]
      [--no_maps] [--images=DIR] [--max_problems=N]

Prints frames, objects, categories, the NOCS convention the data matches
("diagonal" or "per_axis", see `nocsformer_jax.data.validation`), the map pixel
alignment per subset and downscale (mean offset of the NOCS points from the
block centres, in pixels: block 0, subsample -(d - 1) / 2), the instance masks
per subset (objects with a mask, point-like as projected LiDAR, without pixels;
the median fill of their projected 3D boxes: what the TFDS build records and
turns into `has_mask`, `data.validation.object_mask_fill`), and every bad
entry as `BAD <frame omninocs_name>: <what is wrong>`. With `--images=DIR` (the
TFDS build's `<manual_dir>/images`, holding `<subset>/<image_name>`) it also
decodes every source image, as the build will, and checks its size. Exit
status 1 when any entry is bad, 0 otherwise (2 for command-line errors).
"""

import types

from absl import flags

from nocsformer_jax import cli
from nocsformer_jax.data import validation


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> types.SimpleNamespace:
  """The command line's flags (ROOT is the one argument)."""
  return types.SimpleNamespace(
      subset=flags.DEFINE_string("subset", None, "Only this subset (aliases accepted).",
                                 flag_values=flag_values),
      split=flags.DEFINE_string("split", None, "Only this split (train/val/test).",
                                flag_values=flag_values),
      no_maps=flags.DEFINE_bool("no_maps", False, "Check metadata only, not the PNG maps.",
                                flag_values=flag_values),
      images=flags.DEFINE_string("images", None, "Also check the source images under "
                                 "DIR/<subset>/<image_name>.", flag_values=flag_values),
      max_problems=flags.DEFINE_integer("max_problems", None, "Print at most N bad entries.",
                                        lower_bound=0, flag_values=flag_values))


def main(argv, defined: types.SimpleNamespace) -> int:
  root = cli.one_argument(argv, "ROOT: the release root holding "
                                "<subset>_<split>_metadata.json files")
  args = cli.values(defined)
  report = validation.validate_release(root, subset=args.subset, split=args.split,
                                       check_maps=not args.no_maps, images_root=args.images)
  print(report.format(max_problems=args.max_problems))
  return 0 if report.ok else 1


if __name__ == "__main__":
  cli.run(main, define_flags)
