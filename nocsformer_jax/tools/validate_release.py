r"""Validates an OmniNOCS release-format folder and prints a report.

  python -m nocsformer_jax.tools.validate_release ROOT [--subset=NAME] [--split=NAME]
      [--no_maps] [--images=DIR] [--max_problems=N]

Prints frames, objects, categories, the NOCS convention the data matches
("diagonal" or "per_axis", see `nocsformer_jax.data.validation`), the map pixel
alignment per subset and downscale (mean offset of the NOCS points from the
block centres, in pixels: block 0, subsample -(d - 1) / 2), and every bad
entry as `BAD <frame omninocs_name>: <what is wrong>`. With `--images=DIR` (the
TFDS build's `<manual_dir>/images`, holding `<subset>/<image_name>`) it also
decodes every source image, as the build will, and checks its size. Exit
status 1 when any entry is bad, 0 otherwise (2 for command-line errors).
"""

import argparse
import sys

from nocsformer_jax.data import validation


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
      prog="python -m nocsformer_jax.tools.validate_release",
      description="Validate an OmniNOCS release-format folder (SPEC §3).")
  parser.add_argument("root", help="release root holding <subset>_<split>_metadata.json files")
  parser.add_argument("--subset", default=None, help="only this subset (aliases accepted)")
  parser.add_argument("--split", default=None, help="only this split (train/val/test)")
  parser.add_argument("--no_maps", action="store_true", help="check metadata only, not the PNG maps")
  parser.add_argument("--images", default=None, metavar="DIR",
                      help="also check the source images under DIR/<subset>/<image_name>")
  parser.add_argument("--max_problems", type=int, default=None, help="print at most N bad entries")
  args = parser.parse_args(argv)
  report = validation.validate_release(args.root, subset=args.subset, split=args.split,
                                       check_maps=not args.no_maps, images_root=args.images)
  print(report.format(max_problems=args.max_problems))
  return 0 if report.ok else 1


if __name__ == "__main__":
  sys.exit(main())
