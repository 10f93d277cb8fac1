"""`python -m nocsformer_jax.tools.import_kitti`: KITTI labels to the release's pose convention
(hand-derived cases), and the import of two real KITTI frames (tests/data/kitti) checked
through the release readers, the official notebook's decoder, the validator and the TFDS
build. `test_whole_path_on_the_real_frames` (slow) runs tfds build, training, predict and
benchmark on them as a user would."""

import json
import logging
import os
import pathlib
import subprocess
import sys

import command_lines  # tests/helpers (conftest.py puts it on the path)
import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.data import kitti
from nocsformer_jax.data import release
from nocsformer_jax.data import validation
from nocsformer_jax.tools import import_kitti

REPO = pathlib.Path(__file__).resolve().parents[2]
FIXTURE = REPO / "tests" / "data" / "kitti"
FRAMES = ("000000", "000008")


def _label(ry=0.0, location=(1.0, 2.0, 10.0), hwl=(1.5, 1.6, 4.0), kind="Car"):
  return kitti.Label(type=kind, truncated=0.0, occluded=0, alpha=0.0, bbox=np.zeros(4),
                     dimensions=np.array(hwl), location=np.array(location), rotation_y=ry)


# -- Pose convention: hand-derived cases --------------------------------------------------


@pytest.mark.parametrize("ry,front,left", [
    (0.0, [1, 0, 0], [0, 0, 1]),  # Faces camera +X (image right); its left is away from us.
    (np.pi / 2, [0, 0, -1], [1, 0, 0]),  # Faces the camera; its left is on the image's right.
    (-np.pi / 2, [0, 0, 1], [-1, 0, 0]),  # Drives away from the camera; left is image left.
    (np.pi, [-1, 0, 0], [0, 0, -1]),
])
def test_rotation_y_to_object_axes(ry, front, left):
  rotation, _, _ = kitti.label_pose(_label(ry))
  # Columns: object +X (front), +Y (left), +Z (up) in camera coordinates; up is camera -Y.
  np.testing.assert_allclose(rotation[:, 0], front, atol=1e-12)
  np.testing.assert_allclose(rotation[:, 1], left, atol=1e-12)
  np.testing.assert_allclose(rotation[:, 2], [0, -1, 0], atol=1e-12)
  assert geometry.rotation_error(rotation) is None


def test_rotation_y_zero_is_the_fixed_axis_permutation():
  rotation, _, _ = kitti.label_pose(_label(0.0))
  np.testing.assert_array_equal(rotation, [[1, 0, 0], [0, 0, -1], [0, 1, 0]])


def test_centre_and_size():
  # h 1.5, w 1.6, l 4 at bottom centre (1, 2, 10): centre 0.75 m above it (camera -Y).
  _, translation, size = kitti.label_pose(_label(0.3))
  np.testing.assert_allclose(translation, [1.0, 1.25, 10.0])
  np.testing.assert_allclose(size, [4.0, 1.6, 1.5])  # Along front, left, up: l, w, h.
  _, moved, _ = kitti.label_pose(_label(0.3), camera_offset=[0.06, -0.001, 0.005])
  np.testing.assert_allclose(moved, [1.06, 1.249, 10.005])


def _devkit_corners(label):
  """The KITTI devkit's `computeBox3D` (object_dev/devkit/matlab), transcribed."""
  h, w, l = label.dimensions
  x = [l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2]
  y = [0, 0, 0, 0, -h, -h, -h, -h]
  z = [w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2]
  return (kitti.rotation_y_matrix(label.rotation_y) @ np.array([x, y, z])).T + label.location


@pytest.mark.parametrize("seed", range(4))
def test_box_corners_are_the_devkits(seed):
  rng = np.random.default_rng(seed)
  label = _label(rng.uniform(-np.pi, np.pi), rng.uniform(-5, 5, 3) + [0, 0, 20],
                 rng.uniform(0.5, 4, 3))
  rotation, translation, size = kitti.label_pose(label)
  ours = geometry.box_corners(rotation, translation, size)
  theirs = _devkit_corners(label)
  np.testing.assert_allclose(sorted(map(tuple, ours.round(9))), sorted(map(tuple, theirs.round(9))),
                             atol=1e-9)
  # The devkit's orientation line runs from the box centre to the front (+x, l / 2); the
  # release's front face is the object +X face.
  ry = kitti.rotation_y_matrix(label.rotation_y)
  devkit_front = ry @ [label.dimensions[2] / 2, 0, 0] + label.location - [0, label.dimensions[0] / 2, 0]
  np.testing.assert_allclose(translation + rotation @ [size[0] / 2, 0, 0], devkit_front, atol=1e-12)


def test_camera2_from_p2():
  k2 = np.array([[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1]])
  b = np.array([0.06, -0.0004, 0.0027])
  calib = kitti.Calibration(p2=np.concatenate([k2, (k2 @ b)[:, None]], 1), r0_rect=np.eye(3),
                            velo_to_cam=np.eye(3, 4))
  k, offset = calib.camera2()
  np.testing.assert_allclose(k, k2)
  np.testing.assert_allclose(offset, b, atol=1e-15)
  # K2 (x + b) is P2 [x; 1]: the camera-2 frame is the one the intrinsics project.
  x = np.array([[1.0, 2.0, 10.0], [-3.0, 0.5, 25.0]])
  np.testing.assert_allclose((x + offset) @ k.T, np.c_[x, np.ones(2)] @ calib.p2.T)


def test_lidar_chain():
  # LiDAR x forward, y left, z up -> camera (x right, y down, z forward), no translation.
  velo_to_cam = np.array([[0., -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]])
  r0 = np.array([[1., 0, 0], [0, 0.8, -0.6], [0, 0.6, 0.8]])
  k2 = np.diag([700.0, 700.0, 1.0])
  calib = kitti.Calibration(p2=np.concatenate([k2, [[7.0], [0.0], [0.0]]], 1), r0_rect=r0,
                            velo_to_cam=velo_to_cam)
  # LiDAR (10, 1, 0.5) -> camera 0 (-1, -0.5, 10) -> rectified (-1, 5.6, 8.3) -> + b (0.01, 0, 0).
  np.testing.assert_allclose(calib.lidar_to_camera2(np.array([[10.0, 1.0, 0.5, 0.3]])),
                             [[-0.99, 0.8 * -0.5 - 0.6 * 10, 0.6 * -0.5 + 0.8 * 10]])


def test_nearest_point_wins_its_nearest_pixel():
  intrinsics = geometry.intrinsics_from_opencv([100.0, 100.0, 2.0, 2.0])  # Centre pixel (2, 2).
  # OpenCV u = 2.4 rounds to column 2, u = 2.6 to column 3; the nearest point of a pixel wins.
  points = np.array([[0.004, 0, 1], [0.006, 0, 1], [0.0, 0, 2.0], [0.0, 0, 1.5]])
  depth = kitti.sparse_depth(points, intrinsics, (5, 5))
  expected = np.zeros((5, 5))
  expected[2, 2], expected[2, 3] = 1.0, 1.0  # (0, 0, 1.5) and (0, 0, 2) lose to the u=2.4 point.
  np.testing.assert_array_equal(depth, expected)


def test_calibration_and_label_files(tmp_path):
  calib = kitti.read_calibration(FIXTURE / "training" / "calib" / "000008.txt")
  assert calib.p2[0, 0] == 721.5377 and calib.p2[0, 3] == 44.85728
  labels = kitti.read_labels(FIXTURE / "training" / "label_2" / "000008.txt")
  assert [l.type for l in labels] == ["Car"] * 6 + ["DontCare"] * 4
  np.testing.assert_allclose(labels[1].dimensions, [1.57, 1.50, 3.68])  # h, w, l
  bad = tmp_path / "bad.txt"
  bad.write_text("P2: 1 2 3\n")
  with pytest.raises(kitti.KittiError, match="P2 has 3 values"):
    kitti.read_calibration(bad)
  bad.write_text("Car 0 0 0 1 2 3\n")
  with pytest.raises(kitti.KittiError, match="7 fields, expected 15"):
    kitti.read_labels(bad)


# -- The real frames ----------------------------------------------------------------------


@pytest.fixture(scope="module", params=["per_axis", "diagonal"])
def imported(request, tmp_path_factory):
  out = tmp_path_factory.mktemp(f"kitti_{request.param}")
  assert command_lines.run(import_kitti, FIXTURE, out,
                           f"--nocs_normalization={request.param}") == 0
  return request.param, out


def _object_points(root, entry, frame):
  """Per object: (NOCS (N, 3), OpenCV pixel centres (N, 2) = (j, i)) of its valid pixels."""
  nocs, valid = release.read_nocs(root, frame)
  instances = release.read_instances(root, frame)
  out = {}
  for obj in frame.objects:
    rows, cols = np.nonzero(valid & (instances == obj.object_id))
    out[obj.object_id] = (nocs[rows, cols].astype(np.float64),
                          np.stack([cols, rows], -1).astype(np.float64))
  return out


def test_real_frames_nocs_range_and_reprojection(imported):
  normalization, out = imported
  root = out / "omninocs"
  entries = json.loads((root / "kitti_train_metadata.json").read_text())
  frames = list(release.read_frames(root))
  assert [f.omninocs_name for f in frames] == [f"kitti/train/{i}" for i in FRAMES]
  counts = {}
  for entry, frame in zip(entries, frames):
    assert entry["nocs_image_downscale"] == 1.0
    assert entry["image_name"] == f"training/image_2/{frame.omninocs_name[-6:]}.png"
    p2 = kitti.read_calibration(FIXTURE / "training" / "calib" /
                                f"{frame.omninocs_name[-6:]}.txt").p2
    # Intrinsics as the calibration has them (OpenCV convention).
    assert entry["intrinsics"] == {"fx": p2[0, 0], "fy": p2[1, 1], "cx": p2[0, 2], "cy": p2[1, 2]}
    for obj in frame.objects:
      nocs, pixels = _object_points(root, entry, frame)[obj.object_id]
      counts[f"{frame.omninocs_name[-6:]}#{obj.object_id}"] = len(nocs)
      assert nocs.min() >= 0 and nocs.max() <= 1
      if normalization == "diagonal":  # Inside the unit-diagonal box 0.5 +- s / (2 |s|).
        half = obj.size / (2 * np.linalg.norm(obj.size))
        assert np.all(np.abs(nocs - 0.5) <= half + 1e-4)
      else:  # Points on the object's sides reach the faces of the unit cube.
        assert np.all(nocs.max(0) - nocs.min(0) > 0.4)
      # NOCS -> object frame (written size, normalisation) -> camera (R, t) -> pixel, with
      # the metadata's OpenCV intrinsics: lands on the pixel's OpenCV centre (j, i).
      points = geometry.camera_from_nocs(nocs, obj.rotation, obj.translation, obj.size,
                                         normalization)
      uv = geometry.project(points, entry["intrinsics"])
      error = np.linalg.norm(uv - pixels, axis=-1)
      assert error.mean() < 0.05 and error.max() < 0.1, (obj.object_id, error.mean(), error.max())
  # Every object has LiDAR returns (the pedestrian of 000000: its gt-database points).
  assert min(counts.values()) >= 50 and len(counts) == 7, counts


def test_real_frames_boxes_match_the_2d_labels(imported):
  # Camera-2 poses and intrinsics: the projected 3D boxes of the objects the image shows
  # whole fit KITTI's own 2D boxes (drawn separately by the annotators). Cars' edges within
  # 2 px (without camera 2's offset b they are 2 to 6 px left); the pedestrian's 3D box
  # holds its stride: IoU only.
  _, out = imported
  car_edges = []
  for frame in release.read_frames(out / "omninocs"):
    h, w = frame.image_size
    labels = [l for l in kitti.read_labels(FIXTURE / "training" / "label_2" /
                                           f"{frame.omninocs_name[-6:]}.txt") if l.category]
    for obj, label in zip(frame.objects, labels):
      if label.truncated > 0:
        continue
      uv = geometry.project(geometry.box_corners(obj.rotation, obj.translation, obj.size),
                            frame.intrinsics) - geometry.OPENCV_PRINCIPAL_POINT_SHIFT
      projected = np.clip(np.r_[uv.min(0), uv.max(0)], 0, [w - 1, h - 1, w - 1, h - 1])
      x1, y1 = np.maximum(projected[:2], label.bbox[:2])
      x2, y2 = np.minimum(projected[2:], label.bbox[2:])
      inter = max(x2 - x1, 0) * max(y2 - y1, 0)
      area = lambda b: (b[2] - b[0]) * (b[3] - b[1])
      iou = inter / (area(projected) + area(label.bbox) - inter)
      assert iou > 0.85, (frame.omninocs_name, obj.object_id, iou, projected, label.bbox)
      if obj.category == "car":
        car_edges.append(projected - label.bbox)
  car_edges = np.array(car_edges)
  assert len(car_edges) == 4 and np.abs(car_edges).max() < 2.0, car_edges
  assert abs(car_edges[:, [0, 2]].mean()) < 0.5, car_edges


def test_real_frames_instances_and_notebook_decoder(imported):
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  _, out = imported
  root = out / "omninocs"
  for frame in release.read_frames(root):
    # The official notebook's decoder: tf.io.decode_png(dtype=uint16), file channel order.
    nocs_file = tf.io.decode_png((root / f"{frame.omninocs_name}_nocs.png").read_bytes(),
                                 dtype=tf.uint16).numpy()
    inst_file = tf.io.decode_png((root / f"{frame.omninocs_name}_instances.png").read_bytes(),
                                 dtype=tf.uint16).numpy()
    assert nocs_file.shape == (*frame.image_size, 4) and inst_file.shape == (*frame.image_size, 1)
    np.testing.assert_array_equal(nocs_file, release.read_nocs_raw(root, frame))
    instances = inst_file[..., 0]
    ids = {o.object_id for o in frame.objects}
    assert set(np.unique(instances)) <= ids | {0, release.UNKNOWN_ID}
    valid = nocs_file[..., 3] != 0
    # NOCS exactly on the object returns; no background inside the DontCare regions.
    np.testing.assert_array_equal(valid, np.isin(instances, list(ids)))
    labels = kitti.read_labels(FIXTURE / "training" / "label_2" / f"{frame.omninocs_name[-6:]}.txt")
    for label in labels:
      if label.type == "DontCare":
        x1, y1, x2, y2 = label.bbox
        window = instances[int(np.ceil(y1)):int(y2) + 1, int(np.ceil(x1)):int(x2) + 1]
        assert not np.any(window == 0)
  # Images where tfds build --manual_dir=OUT looks for them, and the predict box files.
  for frame_id in FRAMES:
    assert (out / "images" / "kitti" / "training" / "image_2" / f"{frame_id}.png").read_bytes() == (
        FIXTURE / "training" / "image_2" / f"{frame_id}.png").read_bytes()
    boxes = json.loads((out / "boxes" / "train" / f"{frame_id}.json").read_text())
    assert [b["object_id"] for b in boxes] == list(range(1, len(boxes) + 1))
  np.testing.assert_allclose(
      json.loads((out / "boxes" / "train" / "000008.json").read_text())[0]["box2d"],
      [0.0, 192.37, 403.31, 375.0])  # KITTI's 0.00 .. 402.31 (last column), clipped at H.


def test_validator_measures_what_was_written(imported):
  normalization, out = imported
  report = validation.validate_release(out / "omninocs", images_root=out / "images")
  assert report.ok, report.format()
  assert report.num_images_checked == 2 and report.num_objects == 7
  assert report.convention == normalization
  tally = report.subset_alignment["kitti"]
  assert tally.convention == "block"
  assert max(abs(v) for v in tally.mean_offset(1.0)) < 0.05, tally.mean_offset(1.0)
  assert report.subset_masks["kitti"].summary().startswith("7 objects: 0 with a mask, 7 point-like")


def test_tfds_build_of_the_import_drops_no_frame(imported, tmp_path, caplog):
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.data import conventions  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.tfds.omninocs import omninocs_dataset_builder as ob  # pylint: disable=g-import-not-at-top
  normalization, out = imported
  builder = ob.Builder(config="kitti", data_dir=str(tmp_path / "data"))
  with caplog.at_level(logging.WARNING, logger=ob._LOG.name):  # pylint: disable=protected-access
    builder.download_and_prepare(
        download_config=tfds.download.DownloadConfig(manual_dir=str(out)))
  assert not [r for r in caplog.records if "skip" in r.getMessage()], caplog.text
  assert {k: v.num_examples for k, v in builder.info.splits.items()} == {"train": 2}
  examples = list(tfds.as_numpy(builder.as_dataset("train")))
  assert sorted(len(ex["objects"]["object_id"]) for ex in examples) == [1, 6]
  assert conventions.recorded_convention(builder.info.metadata)["convention"] == normalization
  # LiDAR points are no mask: every object is kept with has_mask False (its NOCS train).
  assert not any(ex["objects"]["has_mask"].any() for ex in examples)
  masks = dict(builder.info.metadata.items())[conventions.MASKS_METADATA_KEY]["subsets"]["kitti"]
  assert (masks["objects"], masks["with_mask"], masks["point_like"]) == (7, 0, 7)


def test_cli(tmp_path, capsys):
  out = tmp_path / "out"
  assert command_lines.run(import_kitti, FIXTURE / "training", out, "--frames=000008",
                           "--split=val", "--symlink_images", "--overlays") == 0
  printed = capsys.readouterr().out
  assert "1 frame(s), 6 object(s)" in printed and "skipped labels: DontCare 4" in printed
  assert (out / "omninocs" / "kitti_val_metadata.json").is_file()
  assert (out / "images" / "kitti" / "training" / "image_2" / "000008.png").is_symlink()
  assert (out / "overlays" / "val" / "000008.png").is_file()
  assert command_lines.run(import_kitti, FIXTURE) == 2
  assert command_lines.run(import_kitti, FIXTURE, out, "--frames=999999") == 1
  assert "999999.txt' is missing" in capsys.readouterr().err


# -- The whole path ------------------------------------------------------------------------


def _run(*args, timeout=600):
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3", CUDA_VISIBLE_DEVICES="",
             PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
  result = subprocess.run(list(map(str, args)), cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout, check=False)
  assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
  return result


@pytest.mark.slow
def test_whole_path_on_the_real_frames(tmp_path):
  """import -> tfds build --manual_dir -> train (tiny, 4 steps) -> predict -> benchmark."""
  manual, data, work, pred = (tmp_path / n for n in ("manual", "data", "run", "pred"))
  python = sys.executable
  _run(python, "-m", "nocsformer_jax.tools.import_kitti", FIXTURE, manual)
  _run(python, "-m", "nocsformer_jax.tools.import_kitti", FIXTURE, manual, "--split=val",
       "--frames=000008")
  _run(pathlib.Path(python).with_name("tfds"), "build", "datasets/omninocs", "--config=kitti",
       f"--manual_dir={manual}", f"--data_dir={data}")
  _run(python, "-m", "nocsformer_jax.main", "--config=configs/omninocs.py:tiny",
       f"--workdir={work}", "--mode=train_and_eval", "--config.data.name=omninocs/kitti",
       f"--config.data.data_dir={data}", "--config.data.build_if_missing=False",
       "--config.data.nocs_normalization=auto", "--config.data.map_alignment=auto")
  assert json.loads((work / "config.json").read_text())["data"]["nocs_normalization"] == "per_axis"
  calib = kitti.read_calibration(FIXTURE / "training" / "calib" / "000008.txt")
  fx, fy, cx, cy = calib.p2[0, 0], calib.p2[1, 1], calib.p2[0, 2], calib.p2[1, 2]
  _run(python, "-m", "nocsformer_jax.predict", f"--checkpoint={work}",
       f"--image={FIXTURE / 'training' / 'image_2' / '000008.png'}",
       f"--boxes={manual / 'boxes' / 'val' / '000008.json'}", f"--intrinsics={fx},{fy},{cx},{cy}",
       "--subset=kitti", "--split=val", "--name_prefix=kitti/val/", f"--out={pred}")
  _run(python, "-m", "nocsformer_jax.benchmark", f"--predictions={pred / 'release'}",
       f"--ground_truth={manual / 'omninocs'}", "--subset=kitti", "--split=val",
       "--subsets_without_masks=kitti", f"--output={tmp_path / 'metrics.json'}")
  metrics = json.loads((tmp_path / "metrics.json").read_text())
  assert metrics["num_frames"] == 1 and metrics["num_gt"] == metrics["num_pairs"] == 6, metrics
  assert np.isfinite(metrics["nocs_mae"]) and np.isfinite(metrics["mATE"])
