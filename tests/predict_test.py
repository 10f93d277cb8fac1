"""nocsformer_jax.predict: box files and the command line end to end.

The checkpoint is `inference_test`'s tiny random-weight NOCSformer; the CLI runs
on real photographs shipped with scikit-image.
"""

import json
import pathlib
import shutil
import subprocess
import sys

import command_lines  # tests/helpers (conftest.py puts it on the path)
import numpy as np
import plyfile
import pytest
import skimage.data

from nocsformer_jax import geometry
from nocsformer_jax import predict
from nocsformer_jax import visualization
from nocsformer_jax.data import release

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
# The saved tiny workdir (module-scoped fixture) and its step.
from inference_test import STEP, workdir  # noqa: F401  pylint: disable=g-import-not-at-top,wrong-import-position,unused-import

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _photos(tmp_path):
  """Two real photographs of different sizes (451x300 cat, 512x512 astronaut) as PNGs."""
  folder = tmp_path / "images"
  folder.mkdir()
  cat, astronaut = skimage.data.chelsea(), skimage.data.astronaut()
  visualization.write_png(folder / "000001.png", cat)
  visualization.write_png(folder / "astronaut.png", astronaut)
  return folder, cat, astronaut



# -- Box files --------------------------------------------------------------------------


def _write(path, data):
  path.write_text(json.dumps(data))
  return path


def test_box_file_formats(tmp_path):
  box2d = _write(tmp_path / "a.json", [{"box2d": [1, 2, 30, 40], "category": "Mug", "score": 0.9},
                                       [5, 6, 7, 8]])
  queries, _ = predict.load_boxes(box2d)
  np.testing.assert_array_equal(queries[0].box2d, [1, 2, 30, 40])
  assert (queries[0].category, queries[0].score) == ("Mug", 0.9)
  np.testing.assert_array_equal(queries[1].box2d, [5, 6, 7, 8])
  assert queries[1].category is None and queries[1].score is None
  coco = _write(tmp_path / "b.json", [{"bbox": [10, 20, 5, 6], "image_id": 42, "category_id": 3,
                                       "score": 0.5}])
  queries, _ = predict.load_boxes(coco)
  np.testing.assert_array_equal(queries[0].box2d, [10, 20, 15, 26])  # xywh -> xyxy.
  assert queries[0].image_key == 42 and queries[0].category is None
  dataset = _write(tmp_path / "c.json", {
      "images": [{"id": 7, "file_name": "dir/cat.jpg"}],
      "categories": [{"id": 3, "name": "laptop"}],
      "annotations": [{"bbox": [0, 0, 4, 4], "image_id": 7, "category_id": 3}]})
  queries, names = predict.load_boxes(dataset)
  assert queries[0].category == "laptop" and names == {7: "dir/cat.jpg"}
  # Matching to a folder of images: file_name via the COCO images table, numeric stems.
  images = [tmp_path / "cat.jpg", tmp_path / "000042.png"]
  per_image = predict.assign_boxes(queries, images, tmp_path, names, single=False)
  assert len(per_image[images[0]]) == 1 and not per_image[images[1]]
  per_image = predict.assign_boxes(predict.load_boxes(coco)[0], images, tmp_path, {}, False)
  assert len(per_image[images[1]]) == 1
  mapping = _write(tmp_path / "d.json", {"cat": [[1, 1, 3, 3]], "000042.png": [[2, 2, 4, 4]]})
  queries, names = predict.load_boxes(mapping)
  per_image = predict.assign_boxes(queries, images, tmp_path, names, single=False)
  assert [len(v) for v in per_image.values()] == [1, 1]
  with pytest.raises(predict.PredictError, match="match no|no image key"):
    predict.assign_boxes(predict.load_boxes(coco)[0], images[:1], tmp_path, {}, single=False)
  # A single image takes every box of a file with one (or no) image id.
  per_image = predict.assign_boxes(predict.load_boxes(coco)[0], images[:1], tmp_path, {}, True)
  assert len(per_image[images[0]]) == 1


@pytest.mark.parametrize("content, message", [
    ([], "no boxes"),
    ({"annotations": []}, "no boxes"),
    ([[1, 2, 3]], "expected 4 numbers"),
    ([{"box": [1, 2, 3, 4]}], "neither"),
    ([{"box2d": [1, 2, 3, "x"]}], "expected 4 numbers"),
    ([{"box2d": [1, 2, 3, 4], "score": "high"}], "score"),
    ("boxes", "expected a JSON list"),
])
def test_malformed_box_files_are_refused(tmp_path, content, message):
  with pytest.raises(predict.PredictError, match=message):
    predict.load_boxes(_write(tmp_path / "boxes.json", content))
  bad = tmp_path / "bad.json"
  bad.write_text("[[1, 2, 3, 4]")
  with pytest.raises(predict.PredictError, match="not valid JSON"):
    predict.load_boxes(bad)


# -- CLI -------------------------------------------------------------------------------------


def _run(*args, timeout=240):
  return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                        cwd=ROOT, timeout=timeout, check=False)


@pytest.mark.slow
def test_cli_end_to_end_on_real_photographs(workdir, tmp_path):
  folder, cat, astronaut = _photos(tmp_path)
  # COCO detections; image_id 1 matches the numeric stem 000001, "astronaut" the stem.
  boxes = _write(tmp_path / "boxes.json", [
      {"bbox": [120, 30, 200, 240], "image_id": 1, "category": "chair", "score": 0.8},
      {"bbox": [-10, 100, 130, 190], "image_id": 1},  # Reaches past the border: clipped.
      {"bbox": [150, 20, 200, 230], "image_id": "astronaut", "category": "Zebra"},
  ])
  depth = tmp_path / "depth"
  depth.mkdir()
  for name, image in (("000001", cat), ("astronaut", astronaut)):
    rows = np.arange(image.shape[0], dtype=np.float64)[:, None]
    np.save(depth / f"{name}.npy", np.broadcast_to(2.5 + 0.002 * rows, image.shape[:2]))
  out = tmp_path / "out"
  result = _run("nocsformer_jax.predict", f"--checkpoint={workdir[0]}", f"--image={folder}",
                f"--boxes={boxes}", f"--out={out}", "--pose_solver=umeyama", f"--depth={depth}")
  assert result.returncode == 0, result.stderr[-3000:]
  # The assumed camera is printed; clipping is warned about; a name no table knows is kept.
  assert "assuming a horizontal field of view of 60 degrees" in result.stdout
  assert "clipped" in result.stderr and "Zebra" not in result.stderr

  summary = json.loads((out / "summary.json").read_text())
  assert summary["step"] == STEP and summary["pose_solver"] == "umeyama"
  # The test model's backbone is tiny, random and frozen: the summary says so.
  assert summary["backbone"] == "random and frozen: never initialised from pretrained weights"
  # Two images of different sizes, both in the bucket of 4 boxes: one model compilation.
  assert summary["trace_counts"] == {"model": 1, "resize": 2}
  by_name = {im["omninocs_name"]: im for im in summary["images"]}
  assert sorted(by_name) == ["000001", "astronaut"]
  assert [o["category"] for o in by_name["000001"]["objects"]] == ["chair", "box"]
  assert [o["category"] for o in by_name["astronaut"]["objects"]] == ["zebra"]
  assert by_name["astronaut"]["objects"][0]["input_category"] == "Zebra"
  np.testing.assert_allclose(by_name["000001"]["objects"][1]["box2d"], [0, 100, 120, 290])
  # Reported as given, in the OpenCV convention: the image centre is ((W - 1) / 2, (H - 1) / 2).
  np.testing.assert_allclose(by_name["000001"]["intrinsics"],
                             [*geometry.intrinsics_from_fov(451, 300, 60.0)[:2], 225.0, 149.5])

  # Release-format predictions pass the validator and read back.
  check = _run("nocsformer_jax.tools.validate_release", str(out / "release"))
  assert check.returncode == 0, check.stdout + check.stderr
  frames = {f.omninocs_name: f for f in release.read_frames(out / "release")}
  assert set(frames) == {"000001", "astronaut"}
  cat_frame = frames["000001"]
  assert cat_frame.subset == "synthetic" and cat_frame.split == "test"
  assert cat_frame.image_size == (300, 451) and cat_frame.nocs_image_downscale == 1.0
  assert [o.object_id for o in cat_frame.objects] == [1, 2]
  assert cat_frame.objects[0].score == pytest.approx(by_name["000001"]["objects"][0]["score"])
  instances = release.read_instances(out / "release", cat_frame)
  nocs, valid = release.read_nocs(out / "release", cat_frame)
  assert instances.shape == (300, 451) and nocs.shape == (300, 451, 3)
  np.testing.assert_array_equal(valid, instances > 0)
  assert set(np.unique(instances)) <= {0, 1, 2} and (instances > 0).any()

  checked = 0
  for name, image in (("000001", cat), ("astronaut", astronaut)):
    entry = by_name[name]
    # PLY clouds load with plyfile; the per-image cloud is the union of the objects'.
    total = 0
    for obj in entry["objects"]:
      # One folder per image: `a.png`'s object 1 and `a_1.png`'s whole cloud cannot collide.
      assert obj["point_cloud"] == f"point_clouds/{name}/object_{obj['object_id']}.ply"
      vertex = plyfile.PlyData.read(str(out / obj["point_cloud"]))["vertex"]
      assert len(vertex) == obj["num_points"] > 0
      total += len(vertex)
      points = np.stack([vertex["x"], vertex["y"], vertex["z"]], -1)
      assert np.all(np.isfinite(points)) and np.all(points[:, 2] > 0)  # Metric, in front.
    assert len(plyfile.PlyData.read(str(out / entry["point_cloud"]))["vertex"]) == total
    # Drawn box corners land where geometry.project says.
    overlay = release.cv2.cvtColor(release.cv2.imread(str(out / entry["overlay"])),
                                   release.cv2.COLOR_BGR2RGB)
    assert overlay.shape == image.shape
    k = geometry.intrinsics_from_opencv(np.asarray(entry["intrinsics"]))  # Summary: OpenCV's.
    for obj in entry["objects"]:
      corners = np.asarray(obj["corners"])
      np.testing.assert_allclose(corners, geometry.box_corners(
          np.asarray(obj["rotation"]), np.asarray(obj["translation"]), np.asarray(obj["size"])))
      assert obj["pose_valid"] and obj["pose_source"] == "umeyama"
      if np.any(corners[:, 2] <= 0):
        continue  # Random weights can put a box around the camera: not drawn.
      for row, col in geometry.pixel_index(geometry.project(corners, k)):
        if 0 <= row < image.shape[0] and 0 <= col < image.shape[1]:
          color = tuple(int(c) for c in overlay[row, col])
          assert color in {(255, 255, 0), (255, 0, 255), *visualization.AXIS_COLORS}, (row, col)
          checked += 1
  # Not vacuous: the (barely trained) test model's boxes often reach outside the
  # photographs, so require the corners of at least half a box.
  assert checked >= 4


def _cli(tmp_path, capsys, **flags):
  status = command_lines.run(predict, *(f"--{k}={v}" for k, v in flags.items()))
  return status, capsys.readouterr().err


def _write_bytes(path, data: bytes):
  path.write_bytes(data)
  return path


def _save_npy(path, array):
  np.save(path, array)
  return path


def _other_model_workdir(workdir, out):
  """A copy of the test run whose config.json describes another model (wider NOCS head)."""
  shutil.copytree(workdir, out)
  config = json.loads((out / "config.json").read_text())
  config["model"]["nocs_head"]["width"] *= 2
  (out / "config.json").write_text(json.dumps(config))
  return out


@pytest.mark.slow
def test_cli_bad_inputs_exit_nonzero_naming_the_problem(workdir, tmp_path, capsys):
  folder, _, _ = _photos(tmp_path)
  image = folder / "000001.png"  # 451 x 300.
  good = _write(tmp_path / "good.json", [[10, 10, 100, 100]])
  ckpt = workdir[0]
  base = {"checkpoint": ckpt, "image": image, "boxes": good, "out": tmp_path / "out"}
  cases = [
      (dict(image=tmp_path / "missing.png"), "missing.png' does not exist"),
      (dict(boxes=_write(tmp_path / "outside.json", [[500, 10, 600, 100]])),
       "outside the 451x300 image"),
      (dict(boxes=_write(tmp_path / "degenerate.json", [[50, 10, 20, 100]])), "degenerate"),
      (dict(boxes=_write(tmp_path / "empty.json", [])), "has no boxes"),
      (dict(boxes=_write(tmp_path / "malformed.json", [{"bbox": [1, 2]}])),
       "malformed.json entry 0 bbox: expected 4 numbers"),
      (dict(boxes=tmp_path / "nothere.json"), "nothere.json' does not exist"),
      (dict(boxes=_write(tmp_path / "id.json", [{"box2d": [1, 2, 30, 40], "object_id": 0}])),
       "id.json entry 0: object_id 0 is not an integer in 1..65534"),
      (dict(boxes=_write(tmp_path / "some_ids.json", [{"box2d": [1, 2, 30, 40], "object_id": 5},
                                                      [2, 3, 40, 50]])),
       "1 of its 2 boxes have an object_id"),
      (dict(boxes=_write(tmp_path / "twice.json", [{"box2d": [1, 2, 30, 40], "object_id": 5},
                                                   {"box2d": [2, 3, 40, 50], "object_id": 5}])),
       "object_id used by several boxes: [5]"),
      (dict(checkpoint=tmp_path / "no_such_workdir"), "no_such_workdir' does not exist"),
      (dict(checkpoint=ckpt / "checkpoints" / "123"), "123' does not exist"),
      (dict(checkpoint=tmp_path), "no config.json"),
      (dict(intrinsics="400,400,abc"), "bad --intrinsics '400,400,abc'"),
      (dict(intrinsics="400,400,200"), "expected fx,fy,cx,cy"),
      (dict(intrinsics="-1,400,200,150"), "fx, fy > 0"),
      (dict(pose_solver="umeyama"), "needs --depth"),
      (dict(depth=tmp_path / "d.npy", pose_solver="umeyama"), "d.npy' does not exist"),
      (dict(subset="mydata"), "unknown subset 'mydata'"),
      (dict(default_category=" "), "--default_category ' ' is empty"),
      (dict(depth=_write_bytes(tmp_path / "corrupt.npy", b"\x93NUMPY garbage"),
            pose_solver="umeyama"), "corrupt.npy' is not a readable .npy array"),
      (dict(depth=_save_npy(tmp_path / "names.npy", np.array([["a"] * 451] * 300)),
            pose_solver="umeyama"), "names.npy' holds <U1, not numbers"),
      (dict(depth_scale=0), "--depth_scale 0.0 must be finite and > 0"),
      (dict(intrinsics=_write_bytes(tmp_path / "k.bin", b"\xff\xfe\x00\x81")),
       "k.bin' cannot be read as text"),
      (dict(intrinsics=_write(tmp_path / "k_transposed.json",
                              [[400, 0, 0], [0, 400, 0], [225, 150, 1]])), "(transposed?)"),
      (dict(name_prefix="../elsewhere/"), "--name_prefix '../elsewhere/' must be a relative"),
      (dict(out=_write(tmp_path / "a_file", [])), "a_file' exists and is not a folder"),
      # Flag values that do not parse, in absl's words.
      (dict(pose_solver="magic"), "flag --pose_solver=magic: value should be one of"),
      (dict(step="last"), "flag --step=last: invalid literal for int()"),
  ]
  for override, message in cases:
    status, err = _cli(tmp_path, capsys, **{**base, **override})
    assert status == 2, (override, err)
    assert message in err, (override, err)
  assert not (tmp_path / "out").exists()  # Nothing is written for bad input.
  # The real process exits non-zero with the message too.
  result = _run("nocsformer_jax.predict", f"--checkpoint={ckpt}",
                f"--image={tmp_path / 'missing.png'}", f"--boxes={good}",
                f"--out={tmp_path / 'out'}", timeout=120)
  assert result.returncode == 2 and "missing.png' does not exist" in result.stderr
  # A workdir whose config.json describes another model (in a process of its own: the
  # failed TensorStore read leaves coroutines that would warn in later tests).
  other = _other_model_workdir(ckpt, tmp_path / "other")
  result = _run("nocsformer_jax.predict", f"--checkpoint={other}", f"--image={image}",
                f"--boxes={good}", f"--out={tmp_path / 'out'}", timeout=180)
  assert result.returncode == 2, result.stderr[-3000:]
  assert f"checkpoints/{STEP} cannot be restored" in result.stderr, result.stderr[-3000:]
  assert not (tmp_path / "out").exists()


def test_name_prefix_makes_predictions_a_release_the_benchmark_scores(workdir, tmp_path,
                                                                     capsys):
  from nocsformer_jax import benchmark  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.data import synthetic  # pylint: disable=g-import-not-at-top
  gt_root = synthetic.generate_release(tmp_path / "syn", {"val": 2}, image_size=(64, 64))
  gt = {f.omninocs_name: f for f in release.read_frames(gt_root, "synthetic", "val")}
  assert sorted(gt) == ["synthetic/val/000000", "synthetic/val/000001"]
  # Boxes around the GT masks, one list per image stem (map pixel (i, j) covers image
  # [d j, d (j + 1)) x [d i, d (i + 1))).
  per_stem = {}
  for name, frame in gt.items():
    instances, d = release.read_instances(gt_root, frame), frame.nocs_image_downscale
    entries = []
    for obj in frame.objects:
      rows, cols = np.nonzero(instances == obj.object_id)
      if rows.size:
        entries.append({"box2d": [d * cols.min(), d * rows.min(), d * (cols.max() + 1),
                                  d * (rows.max() + 1)], "category": obj.category})
    per_stem[name.split("/")[-1]] = entries
  boxes = _write(tmp_path / "boxes.json", per_stem)
  out = tmp_path / "out"
  stale = out / "point_clouds" / "000000" / "object_99.ply"  # Left by an earlier run.
  stale.parent.mkdir(parents=True)
  stale.write_text("ply")
  images = synthetic.images_root(tmp_path / "syn") / "val"
  status, err = _cli(tmp_path, capsys, checkpoint=workdir[0], image=images, boxes=boxes,
                     out=out, subset="synthetic", split="val", name_prefix="synthetic/val/")
  assert status == 0, err
  frames = {f.omninocs_name: f for f in release.read_frames(out / "release", "synthetic", "val")}
  assert sorted(frames) == sorted(gt)
  assert not stale.exists()
  # Every GT frame has its predictions: the benchmark scores all GT objects.
  metrics = benchmark.evaluate_folders(out / "release", gt_root, subset="synthetic",
                                       split="val").finalize()
  assert metrics["num_frames"] == 2
  assert metrics["num_gt"] == sum(len(f.objects) for f in gt.values())
  assert metrics["num_pred"] == sum(len(entries) for entries in per_stem.values()) > 0


def test_read_image_applies_exif_orientation(tmp_path):
  """Images are read as a viewer displays them (what the README promises)."""
  from PIL import Image  # pylint: disable=g-import-not-at-top
  exif = Image.Exif()
  exif[0x0112] = 6  # "Rotate 90 CW to display".
  Image.fromarray(np.zeros((20, 40, 3), np.uint8)).save(tmp_path / "r.jpg", exif=exif.tobytes())
  assert predict.read_image(tmp_path / "r.jpg").shape == (40, 20, 3)
