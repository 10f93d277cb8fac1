"""Benchmark evaluator throughput: `benchmark.evaluate_folders` frames/s on a small release folder.

  python bench/evaluator.py [--frames=16] [--image_size=256] [--repeats=3] [--json=FILE] [--quick]

The ground truth is a synthetic release written with `data.synthetic.generate_release` (test
split, `--frames` frames at `--image_size`, NOCS maps at full resolution unless
`--nocs_downscale`); the predictions folder holds every GT object with a score, its pose
perturbed (centre N(0, 5 cm), rotation up to 10 degrees, size x U(0.9, 1.1)) and the GT NOCS map
plus noise, written with `data.release` (so both folders are the real on-disk format). Rows:

  full          evaluate_folders + finalize (metadata, PNG maps, NOCS/mask metrics, 3D IoU
                matching with the symmetric-category rotations, AP, orientation errors)
  boxes only    the same with EvalConfig(evaluate_nocs=False) (no maps read)
  read maps     reading the GT + prediction NOCS and instance PNGs alone (no metrics)
"""

import tempfile
import time
import types

from absl import flags

import benchlib


def define_flags() -> types.SimpleNamespace:
  return types.SimpleNamespace(
      frames=flags.DEFINE_integer("frames", 16, "Frames of the test split."),
      image_size=flags.DEFINE_integer("image_size", 256, "Square image size."),
      nocs_downscale=flags.DEFINE_float("nocs_downscale", 1.0, "Image / NOCS-map resolution."),
      repeats=flags.DEFINE_integer("repeats", 3, "Timed runs of each row."),
      json=flags.DEFINE_string("json", None, "Write the results here."),
      quick=flags.DEFINE_bool("quick", False, "3 frames at 64 px, one repeat (tests)."))


def write_predictions(gt_root, pred_root, rng):
  import dataclasses  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  from scipy.spatial.transform import Rotation  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.data import release  # pylint: disable=g-import-not-at-top
  count = 0
  for subset, split, path in release.metadata_files(gt_root):
    frames = []
    for frame in release.read_metadata(path, subset, split):
      objects = []
      for obj in frame.objects:
        turn = Rotation.from_rotvec(rng.normal(size=3) * np.deg2rad(10) / np.sqrt(3)).as_matrix()
        objects.append(dataclasses.replace(
            obj, rotation=turn @ obj.rotation, translation=obj.translation + rng.normal(0, 0.05, 3),
            size=obj.size * rng.uniform(0.9, 1.1, 3), score=float(rng.uniform(0.5, 1.0))))
      pred = dataclasses.replace(frame, objects=objects)
      nocs, valid = release.read_nocs(gt_root, frame)
      noisy = np.clip(nocs + rng.normal(0, 0.02, nocs.shape), 0, 1)
      release.write_frame_maps(pred_root, pred, release.raw_from_nocs(noisy, valid),
                               release.read_instances(gt_root, frame))
      frames.append(pred)
      count += 1
    release.write_metadata(pred_root, subset, split, frames)
  return count


def main(args):
  if args.quick:
    args.frames, args.image_size, args.repeats = 3, 64, 1
  benchlib.add_repo_to_path()
  import numpy as np  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import benchmark  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.data import release, synthetic  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.evaluation import evaluator  # pylint: disable=g-import-not-at-top

  with tempfile.TemporaryDirectory() as tmp:
    t0 = time.perf_counter()
    gt_root = synthetic.generate_release(f"{tmp}/gt", {"test": args.frames},
                                         (args.image_size, args.image_size),
                                         nocs_downscale=args.nocs_downscale, write_depth=False)
    gen_s = time.perf_counter() - t0
    pred_root = f"{tmp}/pred/omninocs"
    frames = write_predictions(gt_root, pred_root, np.random.default_rng(0))
    num_objects = sum(len(f.objects) for f in release.read_frames(gt_root))

    def full():
      return benchmark.evaluate_folders(pred_root, gt_root).finalize()

    def boxes_only():
      return benchmark.evaluate_folders(
          pred_root, gt_root, config=evaluator.EvalConfig(evaluate_nocs=False)).finalize()

    gt_frames = list(release.read_frames(gt_root))

    def read_maps():
      for frame in gt_frames:
        for root in (gt_root, pred_root):
          release.read_nocs(root, frame)
          release.read_instances(root, frame)

    metrics = full()
    stats = benchlib.interleaved({"full": full, "boxes only": boxes_only, "read maps": read_maps},
                                 args.repeats, warmup=0)
  rows = [{"what": k, "s": v["median_s"], "frames/s": frames / v["median_s"],
           "objects/s": num_objects / v["median_s"], "cpu_s": v["cpu_s"]}
          for k, v in stats.items()]
  benchlib.print_table(rows, title=f"Benchmark evaluator: {frames} frames ({num_objects} objects) "
                       f"at {args.image_size}px (release generated in {gen_s:.1f} s)")
  result = {"frames": frames, "objects": num_objects, "image_size": args.image_size,
            "frames_per_s": frames / stats["full"]["median_s"],
            "boxes_only_frames_per_s": frames / stats["boxes only"]["median_s"],
            "read_maps_frames_per_s": frames / stats["read maps"]["median_s"],
            "generate_s": gen_s, "stats": stats, "rows": rows,
            "sanity": {k: metrics.get(k) for k in ("num_frames", "num_gt", "num_pred")},
            "machine": benchlib.machine_info(("numpy", "cv2"))}
  benchlib.write_json(args.json, result)
  return result


if __name__ == "__main__":
  benchlib.run(main, define_flags)
