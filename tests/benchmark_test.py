"""The benchmark CLI end to end on tiny release folders written with release.py."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from nocsformer_jax import benchmark
from nocsformer_jax import geometry
from nocsformer_jax.data import release
from nocsformer_jax.evaluation import protocols

import point_maps  # tests/helpers: instance maps that are points.

_CATS = ("car", "chair", "bottle", "mug")


def _write_release(root, rng, num_frames=3, scored=False, subset="synthetic", split="test"):
  """A GT (or oracle-prediction) folder: boxes + rectangle masks + random NOCS."""
  frames = []
  for f in range(num_frames):
    n = 2 + f % 2
    rots = geometry.random_rotations(rng, n)
    objects = [release.ObjectAnnotation(
        object_id=i + 1, category=_CATS[(f + i) % len(_CATS)], rotation=rots[i],
        translation=np.array([2.5 * i - 2.0, 0.2, 7.0 + f]), size=rng.uniform(0.5, 2.0, 3),
        score=1.0 if scored else None) for i in range(n)]
    frame = release.Frame(image_name=f"img/{f:03d}.png", omninocs_name=f"{subset}/{f:03d}",
                          nocs_image_downscale=2.0, intrinsics=np.array([50.0, 50.0, 16, 12]),
                          objects=objects)
    instances = np.zeros((12, 16), np.uint16)
    for i in range(n):
      instances[2:8, 1 + 5 * i:5 + 5 * i] = i + 1
    instances[-1, :] = release.UNKNOWN_ID
    valid = (instances != 0) & (instances != release.UNKNOWN_ID)
    raw = release.raw_from_nocs(rng.uniform(0, 1, (12, 16, 3)), valid)
    release.write_frame_maps(root, frame, raw, instances)
    frames.append(frame)
  release.write_metadata(root, subset, split, frames)
  return frames


@pytest.fixture
def folders(tmp_path):
  gt, pred = tmp_path / "gt", tmp_path / "pred"
  _write_release(gt, np.random.default_rng(0))
  _write_release(pred, np.random.default_rng(0), scored=True)  # Same seed: the oracle.
  return gt, pred


def _run_cli(*args):
  return subprocess.run([sys.executable, "-m", "nocsformer_jax.benchmark", *args],
                        capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_cli_oracle(folders, tmp_path):
  gt, pred = folders
  out = tmp_path / "out" / "metrics.json"
  proc = _run_cli(f"--predictions={pred}", f"--ground_truth={gt}", f"--output={out}",
                  "--subset=synth", "--split=test")
  assert proc.returncode == 0, proc.stderr
  assert "MEAN" in proc.stdout and "bottle" in proc.stdout  # The per-category table.
  m = json.loads(out.read_text())
  assert m["num_frames"] == 3 and m["num_gt"] == 7
  assert m["nocs_mae"] == 0.0 and m["nocs_psnr"] == pytest.approx(100.0)
  assert m["mask_iou"] == 1.0 and m["skipped"] == 0
  for key in ("ap3d@25", "ap3d@50", "ap3d_legacy@25", "ap3d_legacy@50"):
    assert m[key] == pytest.approx(1.0)
  assert m["mATE"] == pytest.approx(0.0, abs=1e-9) and m["mAOE"] == pytest.approx(0.0, abs=1e-6)
  assert m["heading_acc@5"] == 100.0 and m["gravity_acc@1"] == 100.0
  assert set(m["per_category"]) == set(_CATS)


@pytest.mark.slow
def test_cli_missing_prediction_frame(folders, tmp_path):
  gt, pred = folders
  frames = release.read_metadata(pred / "synthetic_test_metadata.json")
  release.write_metadata(pred, "synthetic", "test", frames[:1] + frames[2:])
  proc = _run_cli(f"--predictions={pred}", f"--ground_truth={gt}",
                  f"--output={tmp_path / 'm.json'}")
  assert proc.returncode == 1
  assert "frame 'synthetic/001': missing from the predictions" in proc.stderr


@pytest.mark.slow
def test_cli_bad_rotation(folders, tmp_path):
  gt, pred = folders
  frames = release.read_metadata(pred / "synthetic_test_metadata.json")
  frames[2].objects[1] = dataclasses.replace(frames[2].objects[1],
                                             rotation=np.diag([1.0, 1.0, -1.0]))
  release.write_metadata(pred, "synthetic", "test", frames)
  proc = _run_cli(f"--predictions={pred}", f"--ground_truth={gt}",
                  f"--output={tmp_path / 'm.json'}")
  assert proc.returncode == 1
  assert "frame 'synthetic/002': prediction object 2: invalid rotation" in proc.stderr
  assert "det" in proc.stderr


def test_evaluate_folders_errors(folders, tmp_path):
  gt, pred = folders
  frames = release.read_metadata(pred / "synthetic_test_metadata.json")
  # A prediction map of another size.
  nocs = release.read_nocs_raw(pred, frames[0])[:-2]
  inst = release.read_instances(pred, frames[0])[:-2]
  release.write_frame_maps(pred, frames[0], nocs, inst)
  with pytest.raises(release.ReleaseError, match=r"frame 'synthetic/000'.*\(10, 16\).*\(12, 16\)"):
    benchmark.evaluate_folders(pred, gt)
  # Boxes only: the maps are not read.
  acc = benchmark.evaluate_folders(pred, gt, config=benchmark.evaluator.EvalConfig(
      evaluate_nocs=False))
  assert acc.finalize()["ap3d@50"] == pytest.approx(1.0)
  # A prediction of another category than its GT box's, and an extra prediction frame.
  original = frames[1].objects[0].category
  frames[1].objects[0] = dataclasses.replace(frames[1].objects[0], category="unicorn")
  release.write_metadata(pred, "synthetic", "test", frames)
  with pytest.raises(release.ReleaseError, match=r"'synthetic/001'.*category 'unicorn'"):
    benchmark.evaluate_folders(pred, gt, config=benchmark.evaluator.EvalConfig(
        evaluate_nocs=False))
  frames[1].objects[0] = dataclasses.replace(frames[1].objects[0], category=original)
  extra = dataclasses.replace(frames[0], omninocs_name="synthetic/999")
  release.write_metadata(pred, "synthetic", "test", frames + [extra])
  config = benchmark.evaluator.EvalConfig(evaluate_nocs=False)
  with pytest.raises(release.ReleaseError, match=r"'synthetic/999': prediction has no"):
    benchmark.evaluate_folders(pred, gt, config=config)
  benchmark.evaluate_folders(pred, gt, config=config, allow_extra_predictions=True)
  with pytest.raises(release.ReleaseError, match="no metadata file"):
    benchmark.evaluate_folders(pred, gt, split="val")


def test_gt_objects_with_point_like_pixels_get_no_mask_iou(folders):
  # A GT instance map that holds points for one object (projected LiDAR): measured as the
  # TFDS build measures it, left out of the mask IoU; its NOCS still scored.
  gt, pred = folders
  frames = release.read_metadata(gt / "synthetic_test_metadata.json")
  inst = release.read_instances(gt, frames[0])
  obj = frames[0].objects[0]
  inst[(inst == obj.object_id) & ~point_maps.every_nth_pixel(inst == obj.object_id, 2)] = 0
  release.write_frame_maps(gt, frames[0], release.read_nocs_raw(gt, frames[0]), inst)
  out = benchmark.evaluate_folders(pred, gt).finalize()
  assert out["mask_iou"] == 1.0 and out["nocs_mae"] == 0.0 and out["skipped"] == 0
  rows = out["per_category"].values()
  assert sum(r["num_mask_instances"] for r in rows) == out["num_gt"] - 1
  assert sum(r["num_nocs_instances"] for r in rows) == out["num_gt"]


def test_format_table_lists_categories():
  metrics = {"num_gt": 3, "nocs_mae": 0.25, "per_category": {
      "car": {"num_gt": 2, "nocs_mae": 0.2}, "mug": {"num_gt": 1, "nocs_mae": 0.3}}}
  text = benchmark.format_table(metrics, ("num_gt", "nocs_mae"))
  lines = text.splitlines()
  assert lines[0].split() == ["category", "num_gt", "nocs_mae"]
  assert lines[2].split() == ["car", "2", "0.2"] and lines[-1].split() == ["MEAN", "3", "0.25"]


def test_omni3d_protocol(tmp_path):
  """`--protocol=omni3d`'s evaluation: the Omni3D subsets of a folder, the `omni3d` key."""
  gt, pred = tmp_path / "gt", tmp_path / "pred"
  for root, scored in ((gt, False), (pred, True)):  # The oracle; one subset Omni3D lacks.
    _write_release(root, np.random.default_rng(0), scored=scored, subset="kitti")
    _write_release(root, np.random.default_rng(1), scored=scored, subset="vkitti")
  protocol = protocols.get_protocol("omni3d")
  acc = benchmark.evaluate_folders(pred, gt, subsets=protocol.subsets, split=protocol.split,
                                   config=protocol.eval_config(evaluate_nocs=False))
  result = acc.finalize()["omni3d"]
  assert list(result["per_subset"]) == ["kitti"]  # vkitti is no Omni3D test subset.
  # Only "car" is a KITTI category of these; the others of KITTI's list have no data.
  assert list(result["per_category"]) == ["car", "pedestrian", "truck", "van", "cyclist"]
  assert result["per_category"]["car"]["AP3D"] == pytest.approx(100.0)
  assert result["AP3D"] is None and result["AP3D_present"] == pytest.approx(100.0)
  assert result["per_subset"]["kitti"]["missing"] == ["cyclist", "pedestrian", "truck", "van"]
  lines = benchmark.format_omni3d_table(result).splitlines()
  assert lines[2].split()[:3] == ["kitti", "nan", "(100.00)"]
  assert lines[-1].split()[:4] == ["Omni3D", "nan", "(100.00)", "100.00"]
