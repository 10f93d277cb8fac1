r"""A run's NOCS error on an eval split, split along and across each cell's camera ray.

  python -m nocsformer_jax.tools.nocs_ray_error WORKDIR [--step=N] [--data_dir=D] [--split=val]

The reprojection loss (`losses.reprojection_loss`) constrains a predicted NOCS
only across the ray of its pixel: moving the point along the ray does not
move its projection. This splits the error `n_pred - n_gt` on the RoI cells
with ground-truth NOCS into the component along the cell's ray (expressed in
the object frame with the GT rotation, which is NOCS space up to scale) and
the rest, and prints their RMS and the share of the squared error along the
ray: what the loss can and cannot fix (README "Sparse NOCS").
"""

import sys
import types

from absl import flags
import numpy as np

from nocsformer_jax import cli
from nocsformer_jax import geometry


def ray_error_components(nocs_pred, nocs_gt, known, boxes, intrinsics, rotation):
  """Per known cell: (error along the ray, |error across the ray|, mean |error| per coordinate).

  Args:
    nocs_pred, nocs_gt: `(B, R, S, S, 3)`.
    known: `(B, R, S, S)` bool, cells to score.
    boxes: `(B, R, 4)` model-input boxes; intrinsics `(B, 4)` of the model input.
    rotation: `(B, R, 3, 3)` GT egocentric rotation (object -> camera).

  Returns:
    Three `(N,)` arrays over the known cells.
  """
  b, r, s = nocs_pred.shape[:3]
  uv = geometry.roi_grid_centers(np.asarray(boxes, np.float64), s).reshape(b, r, s * s, 2)
  k = np.asarray(intrinsics, np.float64)[:, None, :]  # (B, 1, 4) for the (B, R, S*S) cells.
  ray = geometry.unproject(uv, np.ones((b, r, s * s)), k).reshape(b, r, s, s, 3)  # z = 1
  ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
  ray_obj = np.einsum("brji,brxyj->brxyi", np.asarray(rotation, np.float64), ray)  # R^T d
  error = np.asarray(nocs_pred, np.float64) - np.asarray(nocs_gt, np.float64)
  along = np.sum(error * ray_obj, -1)
  across = np.linalg.norm(error - along[..., None] * ray_obj, axis=-1)
  known = np.asarray(known, bool)
  return along[known], across[known], np.abs(error).mean(-1)[known]


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> types.SimpleNamespace:
  """The command line's flags (WORKDIR is the one argument)."""
  return types.SimpleNamespace(
      step=flags.DEFINE_integer("step", None, "Checkpoint step (default: the latest).",
                                flag_values=flag_values),
      data_dir=flags.DEFINE_string("data_dir", None, "TFDS data_dir (default: the run's).",
                                   flag_values=flag_values),
      split=flags.DEFINE_string("split", "val", "Eval split.", flag_values=flag_values))


def main(argv, defined: types.SimpleNamespace) -> int:
  workdir, args = cli.one_argument(argv, "WORKDIR: the run's --workdir"), cli.values(defined)
  import jax  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import inference  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import input_pipeline  # pylint: disable=g-import-not-at-top
  try:
    config = inference.load_config(workdir)
    model, params, step = inference.restore_params(config, workdir, args.step)
  except inference.PredictError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if args.data_dir:
    with config.unlocked():
      config.data.data_dir = args.data_dir
  apply = jax.jit(lambda p, b: model.apply({"params": p}, b["image"], b["boxes"],
                                           b["box_valid"], b["intrinsics"], train=False)["nocs"])
  iterator = input_pipeline.create_eval_iterator(config, split=args.split)
  parts = []
  for _ in range(iterator.num_steps):
    batch = next(iterator)
    nocs = np.asarray(apply(params, {k: batch[k] for k in ("image", "boxes", "box_valid",
                                                             "intrinsics")}))
    valid = batch["box_valid"] & batch["image_valid"][:, None]
    parts.append(ray_error_components(nocs, batch["nocs"], batch["nocs_valid"]
                                      & valid[..., None, None], batch["boxes"],
                                      batch["intrinsics"], batch["rotation"]))
  along, across, l1 = (np.concatenate(p) for p in zip(*parts))
  sq_along, sq_across = np.sum(along ** 2), np.sum(across ** 2)
  print(f"{workdir} step {step}, {args.split}: {len(l1)} cells; mean |error| per "
        f"coordinate {l1.mean():.4f}; RMS along the ray {np.sqrt(np.mean(along ** 2)):.4f}, "
        f"across {np.sqrt(np.mean(across ** 2)):.4f}; squared error along the ray "
        f"{sq_along / max(sq_along + sq_across, 1e-30):.1%}")
  return 0


if __name__ == "__main__":
  cli.run(main, define_flags)
