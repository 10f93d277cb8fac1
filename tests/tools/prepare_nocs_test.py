"""`python -m nocsformer_jax.tools.prepare_nocs` on a hand-built manifest."""

import json

import command_lines  # tests/helpers (conftest.py puts it on the path)
import cv2
import numpy as np
import pytest

from nocsformer_jax.data import nocs_prep
from nocsformer_jax.data import release
from nocsformer_jax.data import validation
from nocsformer_jax.tools import prepare_nocs

ROT = np.array([[0., 1., 0.], [0., 0., -1.], [-1., 0., 0.]])  # Front (+X) faces the camera.


def test_manifest_to_release(tmp_path):
  depth_mm = np.full((4, 6), 4500, np.uint16)
  depth_mm[:, [0, 5]] = 10000
  cv2.imwrite(str(tmp_path / "d.png"), depth_mm)
  mask = np.zeros((4, 6), np.uint16)
  mask[:, 1:5] = 3
  cv2.imwrite(str(tmp_path / "m.png"), mask)
  # The source labels the box in a camera-style frame (X width, Y down, Z front).
  src_rot = ROT @ nocs_prep.CAMERA_STYLE_TO_Z_UP.T
  src_size = np.abs(nocs_prep.CAMERA_STYLE_TO_Z_UP) @ np.array([1., 2., 2.])
  manifest = {"subset": "KITTI", "split": "val", "frames": [
      {"image": "img/000.png", "depth": "d.png", "mask": "m.png",
       "intrinsics": {"fx": 9, "fy": 9, "cx": 3, "cy": 2},
       "objects": [{"object_id": 3, "category": "Car", "rotation": src_rot.tolist(),
                    "translation": [0, 0, 5], "size": src_size.tolist(),
                    "orientation_offset": nocs_prep.CAMERA_STYLE_TO_Z_UP.tolist()}]},
      {"image": "img/001.png", "depth": "d.png", "name": "kitti/empty",
       "intrinsics": [9, 9, 3, 2], "objects": []}]}
  (tmp_path / "frames.json").write_text(json.dumps(manifest))
  out = tmp_path / "release"
  assert command_lines.run(prepare_nocs, "--manifest", tmp_path / "frames.json", "--out", out) == 0
  report = validation.validate_release(out)
  assert report.ok, report.format()
  frames = list(release.read_frames(out))
  assert [f.omninocs_name for f in frames] == ["img/000", "kitti/empty"]
  obj = frames[0].objects[0]
  assert obj.category == "car"
  np.testing.assert_allclose(obj.rotation, ROT, atol=1e-12)
  np.testing.assert_allclose(obj.size, [1, 2, 2])
  raw = release.read_nocs_raw(out, frames[0])
  # Hand values (diagonal 3): the manifest's principal point (3, 2) is OpenCV's, so pixel
  # (1, 2) is centred at (u, v) = (2, 1): x = y = -1 / 9 * 4.5 = -0.5 m at depth 4.5, object
  # point (0.5, -0.5, 0.5), NOCS (2/3, 1/3, 2/3): whole uint16 steps, no rounding edge.
  np.testing.assert_array_equal(raw[1, 2], [43690, 21845, 43690, 65535])
  np.testing.assert_array_equal(release.read_instances(out, frames[1]), 0)


def test_bad_manifest_exit_code(tmp_path, capsys):
  (tmp_path / "frames.json").write_text(json.dumps(
      {"subset": "kitti", "split": "val",
       "frames": [{"image": "a.png", "depth": "../x.png", "intrinsics": [1, 1, 1, 1]}]}))
  assert command_lines.run(prepare_nocs, "--manifest", tmp_path / "frames.json",
                           "--out", tmp_path / "o") == 1
  assert "escapes" in capsys.readouterr().err


def _frame(name, depth="d.png"):
  return {"image": f"img/{name}.png", "depth": depth, "name": name, "intrinsics": [9, 9, 3, 2],
          "objects": []}


def test_duplicate_frame_names_fail_before_any_map_is_written(tmp_path, capsys):
  cv2.imwrite(str(tmp_path / "d.png"), np.full((4, 6), 4500, np.uint16))
  (tmp_path / "frames.json").write_text(json.dumps(
      {"subset": "kitti", "split": "val", "frames": [_frame("a"), _frame("b"), _frame("a")]}))
  out = tmp_path / "o"
  assert command_lines.run(prepare_nocs, "--manifest", tmp_path / "frames.json", "--out", out) == 1
  assert "frames 0 and 2 are both named 'a'" in capsys.readouterr().err
  assert not out.exists() or not any(out.rglob("*.png"))


@pytest.mark.parametrize("manifest, message", [
    ([], "expected an object with 'subset', 'split' and 'frames', got a list"),
    ({"subset": "kitti", "frames": []}, "lacks 'split'"),
    ({"subset": "kitti", "split": "val", "frames": {"a": 1}}, "'frames' must be a list"),
    ({"subset": "kitti", "split": "val", "frames": ["a.png"]}, "frame 0 is a str"),
])
def test_malformed_manifests_are_named_errors(tmp_path, capsys, manifest, message):
  (tmp_path / "frames.json").write_text(json.dumps(manifest))
  assert command_lines.run(prepare_nocs, "--manifest", tmp_path / "frames.json",
                           "--out", tmp_path / "o") == 1
  err = capsys.readouterr().err
  assert "frames.json" in err and message in err, err
