r"""The OmniNOCS benchmark: scores a prediction folder against a GT folder.

    python -m nocsformer_jax.benchmark --predictions=DIR --ground_truth=DIR \
        --output=metrics.json [--subset=NAME] [--split=NAME] [--protocol=NAME]

Both folders are in the release format (SPEC §3); predictions add `score`
per object (and may carry `box2d`). Frames are matched by `omninocs_name`
within the same `<subset>_<split>` metadata file; every GT frame needs a
prediction. Predictions are validated as they stream in, with errors naming
the frame (missing frames, empty categories, invalid rotations, missing
scores, map sizes that differ from the GT's). A GT object whose instance pixels
are point-like (projected LiDAR) or absent gets no mask IoU, as its TFDS example
gets `has_mask = False` (`data.validation.object_mask_fill`); its NOCS are still
scored. Memory does not grow with the number of frames: one metadata file and
one frame's maps are held at a time, metrics accumulate as per-category sums and
counts; only the AP lists (one `(score, tp)` per prediction) grow, which AP needs,
and under `--protocol=nuscenes_localization` one `(score, errors)` per prediction,
which nuScenes' true-positive errors need.

Metric definitions and keys: SPEC §5 and `nocsformer_jax.evaluation`.
`ap3d_legacy@*` reproduce the original NOCS code's 3D IoU (with its min/max
axis bug) for comparison with published NOCS-Real275 tables only; see
`evaluation.box_metrics`. `--protocol=omni3d` adds Omni3D's AP3D as omni3d's
evaluator computes it (`evaluation.omni3d`, the `omni3d` key; docs/omni3d_benchmark.md).

Imports only `geometry/`, `data/` and `evaluation/` (SPEC §8).
"""

import json
import math
import pathlib
import sys
import types
from typing import Any, Iterable, Sequence

from absl import flags
import numpy as np

from nocsformer_jax import cli
from nocsformer_jax.data import release
from nocsformer_jax.data import validation
from nocsformer_jax.evaluation import evaluator
from nocsformer_jax.evaluation import omni3d
from nocsformer_jax.evaluation import protocols

def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> types.SimpleNamespace:
  """The command line's flags."""
  defined = types.SimpleNamespace(
      predictions=flags.DEFINE_string("predictions", None, "Prediction release folder.",
                                      flag_values=flag_values),
      ground_truth=flags.DEFINE_string("ground_truth", None, "Ground-truth release folder.",
                                       flag_values=flag_values),
      output=flags.DEFINE_string("output", "metrics.json", "Where to write the metrics JSON.",
                                 flag_values=flag_values),
      subset=flags.DEFINE_string("subset", None, "Only this subset (name or alias).",
                                 flag_values=flag_values),
      split=flags.DEFINE_string("split", None, "Only this split (train/val/test).",
                                flag_values=flag_values),
      protocol=flags.DEFINE_enum(
          "protocol", None, sorted(protocols.PROTOCOLS),
          "A paper protocol (subsets, split, classes); --subset/--split override it.",
          flag_values=flag_values),
      evaluate_nocs=flags.DEFINE_bool(
          "evaluate_nocs", True, "Score NOCS / mask maps (False: boxes only; maps are not read).",
          flag_values=flag_values),
      subsets_without_masks=flags.DEFINE_list(
          "subsets_without_masks", [], "Subsets whose instance maps are not mask annotations "
          "(no mask IoU there).", flag_values=flag_values),
      allow_extra_predictions=flags.DEFINE_bool(
          "allow_extra_predictions", False, "Ignore prediction frames that have no GT frame.",
          flag_values=flag_values))
  flags.mark_flags_as_required(["predictions", "ground_truth"], flag_values=flag_values)
  return defined


TABLE_COLUMNS = ("num_gt", "nocs_mae", "nocs_psnr", "nocs_mae_sym", "mask_iou", "ap3d@25", "ap3d@50",
                 "ap3d_legacy@50", "iou3d_mean", "mATE", "mASE", "mAOE", "gravity_acc@5",
                 "heading_acc@10")


def _read_maps(root: Any, frame: release.Frame, has_masks: bool,
               measure_masks: bool = False) -> evaluator.FrameMaps:
  """The frame's maps; with `measure_masks` (the GT), its objects whose instance pixels
  are no mask (point-like or absent, as the TFDS build decides `has_mask`:
  `validation.object_mask_fill`) are left out of the mask IoU."""
  nocs, valid = release.read_nocs(root, frame)
  instances = release.read_instances(root, frame)
  if instances.shape != nocs.shape[:2]:
    raise release.ReleaseError(
        f"frame {frame.omninocs_name!r}: instances map {instances.shape} and NOCS map "
        f"{nocs.shape[:2]} differ in size (under {str(root)!r})")
  no_masks = frozenset(
      obj.object_id for obj in (frame.objects if measure_masks else ())
      if not validation.object_mask_fill(instances == obj.object_id, obj, frame.intrinsics,
                                         frame.nocs_image_downscale).has_mask)
  return evaluator.FrameMaps(nocs, valid, instances, has_masks, no_masks)


def _camera(root: Any, frame: release.Frame, maps: evaluator.FrameMaps | None) -> omni3d.Camera:
  """The frame's full-resolution camera; without `image_size` in the metadata, the size of
  its maps times `nocs_image_downscale`."""
  size = frame.image_size
  if size is None:
    h, w = maps.shape if maps is not None else release.read_instances(root, frame).shape[:2]
    size = (int(round(h * frame.nocs_image_downscale)), int(round(w * frame.nocs_image_downscale)))
  return omni3d.Camera(np.asarray(frame.intrinsics, np.float64), size)


def evaluate_folders(predictions: Any, ground_truth: Any, *, subset: str | None = None,
                     split: str | None = None, subsets: Sequence[str] | None = None,
                     config: evaluator.EvalConfig | None = None,
                     subsets_without_masks: Iterable[str] = (),
                     allow_extra_predictions: bool = False) -> evaluator.MetricsAccumulator:
  """Streams the GT folder and accumulates the metrics of the predictions.

  Args:
    predictions, ground_truth: release-format folders.
    subset, split: restrict to one subset / split.
    subsets: restrict to these subsets (a protocol's list); None = all.
    config: what to compute (default `EvalConfig()`).
    subsets_without_masks: subsets whose GT instance maps are not masks.
    allow_extra_predictions: ignore prediction frames without GT.

  Raises:
    release.ReleaseError: naming the frame / file (missing prediction frames
      or metadata files, invalid predictions, mismatched map sizes).
  """
  config = config if config is not None else evaluator.EvalConfig()
  wanted = None if subsets is None else {release.canonical_subset(s) for s in subsets}
  no_masks = {release.canonical_subset(s) for s in subsets_without_masks}
  acc = evaluator.MetricsAccumulator(config)
  files = release.metadata_files(ground_truth, subset, split)
  files = [f for f in files if wanted is None or f[0] in wanted]
  if not files:
    raise release.ReleaseError(
        f"ground truth {str(ground_truth)!r} has no metadata file for subset={subset!r} "
        f"split={split!r}" + (f" subsets={sorted(wanted)}" if wanted is not None else ""))
  for file_subset, file_split, gt_path in files:
    gt_frames = release.read_metadata(gt_path, file_subset, file_split)
    pred_path = pathlib.Path(predictions) / gt_path.name
    if not pred_path.is_file():
      pred_path = release.metadata_path(predictions, file_subset, file_split) if (
          file_subset in release.SUBSETS) else pred_path
    if not pred_path.is_file():
      first = gt_frames[0].omninocs_name if gt_frames else None
      raise release.ReleaseError(
          f"frame {first!r}: prediction metadata {str(pred_path)!r} is missing "
          f"(ground truth {gt_path.name} has {len(gt_frames)} frames)")
    pred_frames: dict[str, release.Frame] = {}
    for frame in release.read_metadata(pred_path, file_subset, file_split):
      if frame.omninocs_name in pred_frames:
        raise release.ReleaseError(f"frame {frame.omninocs_name!r}: appears twice in "
                                   f"{str(pred_path)!r}")
      pred_frames[frame.omninocs_name] = frame
    for gt_frame in gt_frames:
      name = gt_frame.omninocs_name
      pred_frame = pred_frames.pop(name, None)
      if pred_frame is None:
        raise release.ReleaseError(
            f"frame {name!r}: missing from the predictions ({str(pred_path)!r})")
      gt_maps = pred_maps = None
      if config.evaluate_nocs:
        gt_maps = _read_maps(ground_truth, gt_frame, file_subset not in no_masks,
                             measure_masks=True)
        pred_maps = _read_maps(predictions, pred_frame, True)
      camera = _camera(ground_truth, gt_frame, gt_maps) if config.omni3d else None
      acc.add_frame(gt_frame.objects, pred_frame.objects, gt_maps, pred_maps, frame_name=name,
                    require_score=True, subset=file_subset, split=file_split, camera=camera)
    if pred_frames and not allow_extra_predictions:
      extra = sorted(pred_frames)
      raise release.ReleaseError(
          f"frame {extra[0]!r}: prediction has no ground-truth frame in {gt_path.name} "
          f"({len(extra)} such frames; --allow_extra_predictions ignores them)")
  return acc


def _json_value(v: Any) -> Any:
  if isinstance(v, dict):
    return {k: _json_value(x) for k, x in v.items()}
  if isinstance(v, (list, tuple)):
    return [_json_value(x) for x in v]
  if isinstance(v, float) and not math.isfinite(v):
    return None
  return v


def write_metrics(metrics: dict, path: Any) -> pathlib.Path:
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  with open(path, "w", encoding="utf-8") as f:
    json.dump(_json_value(metrics), f, indent=2)
  return path


def format_table(metrics: dict, columns: Sequence[str] = TABLE_COLUMNS) -> str:
  """A per-category text table with a final mean-of-categories row."""
  def cell(v):
    if v is None:
      return "-"
    if isinstance(v, int):
      return str(v)
    return f"{v:.4g}"
  per = metrics.get("per_category", {})
  rows = [[c] + [cell(per[c].get(k)) for k in columns] for c in sorted(per)]
  mean = ["MEAN"] + [cell(metrics.get("num_gt") if k == "num_gt" else metrics.get(k))
                     for k in columns]
  header = ["category"] + list(columns)
  widths = [max(len(r[i]) for r in [header, mean] + rows) for i in range(len(header))]

  def line(r):
    cells = (x.ljust(w) if i == 0 else x.rjust(w) for i, (x, w) in enumerate(zip(r, widths)))
    return "  ".join(cells)

  rule = "-" * len(line(header))
  return "\n".join([line(header), rule] + [line(r) for r in rows] + [rule, line(mean)])


OMNI3D_COLUMNS = ("AP3D", "AP3D@15", "AP3D@25", "AP3D@50", "AP3D-N", "AP3D-M", "AP3D-F")


def format_omni3d_table(result: dict) -> str:
  """Omni3D's two tables in one (`evaluation.omni3d`): a row per subset, then Omni3D_In,
  Omni3D_Out and Omni3D; "nan" where omni3d prints NaN, with the mean over the categories
  that have data in brackets."""
  def cell(v, present=None):
    text = "nan" if v is None else f"{v:.2f}"
    return text + ("" if v is not None or present is None else f" ({present:.2f})")

  rows = [[name] + [cell(row.get(k), row.get("AP3D_present") if k == "AP3D" else None)
                    for k in OMNI3D_COLUMNS] for name, row in result["per_subset"].items()]
  rows.append(["Omni3D_In", cell(result["AP3D_in"], result["AP3D_in_present"])] +
              [""] * (len(OMNI3D_COLUMNS) - 1))
  rows.append(["Omni3D_Out", cell(result["AP3D_out"], result["AP3D_out_present"])] +
              [""] * (len(OMNI3D_COLUMNS) - 1))
  rows.append(["Omni3D", cell(result["AP3D"], result["AP3D_present"])] +
              [cell(result.get(k)) for k in OMNI3D_COLUMNS[1:]])
  header = ["omni3d"] + list(OMNI3D_COLUMNS)
  widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]

  def line(r):
    return "  ".join(x.ljust(w) if i == 0 else x.rjust(w)
                     for i, (x, w) in enumerate(zip(r, widths)))

  return "\n".join([line(header), "-" * len(line(header))] + [line(r) for r in rows])


def main(argv: Sequence[str], defined: types.SimpleNamespace) -> int:
  cli.no_arguments(argv)
  args = cli.values(defined)
  subsets, split, config = None, args.split, evaluator.EvalConfig(
      evaluate_nocs=args.evaluate_nocs)
  protocol = None
  if args.protocol:
    protocol = protocols.get_protocol(args.protocol)
    subsets = protocol.subsets if args.subset is None else None
    split = split if split is not None else protocol.split
    config = protocol.eval_config(evaluate_nocs=args.evaluate_nocs)
  try:
    acc = evaluate_folders(args.predictions, args.ground_truth,
                           subset=args.subset, split=split, subsets=subsets, config=config,
                           subsets_without_masks=args.subsets_without_masks,
                           allow_extra_predictions=args.allow_extra_predictions)
  except release.ReleaseError as e:
    print(f"benchmark: error: {e}", file=sys.stderr)
    return 1
  metrics = acc.finalize()
  metrics["evaluated"] = {
      "predictions": str(args.predictions), "ground_truth": str(args.ground_truth),
      "subset": args.subset, "split": split, "protocol": args.protocol,
      "categories": list(config.categories) if config.categories is not None else None,
  }
  print(format_table(metrics))
  if "omni3d" in metrics:
    print(format_omni3d_table(metrics["omni3d"]))
  path = write_metrics(metrics, args.output)
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  cli.run(main, define_flags)
