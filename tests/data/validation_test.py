"""Release validation: every bad entry is reported with its frame; convention detection."""

import collections
import json

import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.data import release
from nocsformer_jax.data import validation

import point_maps  # tests/helpers: instance maps that are points.


def _box_frame(name, object_id=5, normalization="diagonal", image_size=(16, 24), downscale=1.0,
               category="box"):
  """A frame whose maps hold the NOCS of a box's front face (valid release entry)."""
  size = np.array([1.0, 2.0, 2.0])
  # Object +X towards the camera, +Z up (camera -Y), hence +Y along camera +X.
  rot = np.array([[0., 1., 0.], [0., 0., -1.], [-1., 0., 0.]])
  trans = np.array([0., 0., 5.])
  big_h, big_w = image_size
  h, w = int(big_h / downscale), int(big_w / downscale)
  intr = np.array([18.0, 18.0, big_w / 2, big_h / 2])  # Face: 8 x 8 pixels.
  uv = geometry.pixel_centers(h, w, downscale).reshape(-1, 2)
  points = geometry.unproject(uv, np.full(len(uv), 4.5), intr)
  nocs = geometry.nocs_from_camera(points, rot, trans, size, normalization)
  inside = (np.abs(points[:, 0]) <= 1) & (np.abs(points[:, 1]) <= 1)
  raw = release.raw_from_nocs(nocs.reshape(h, w, 3), inside.reshape(h, w))
  inst = np.where(inside, object_id, 0).reshape(h, w).astype(np.uint16)
  frame = release.Frame("img/" + name + ".png", name, downscale, intr,
                        [release.ObjectAnnotation(object_id, category, rot, trans, size)],
                        image_size=image_size)
  return frame, raw, inst


def _write(root, items, subset="kitti", split="train"):
  for frame, raw, inst in items:
    release.write_frame_maps(root, frame, raw, inst)
  release.write_metadata(root, subset, split, [f for f, _, _ in items])


def test_valid_release_has_no_problems_and_detects_diagonal(tmp_path):
  empty = release.Frame("img/e.png", "f/empty", 1.0, np.array([9., 9., 12., 8.]), [],
                        image_size=(16, 24))
  _write(tmp_path, [_box_frame("f/a"), _box_frame("f/b", downscale=2.0),
                    (empty, np.zeros((16, 24, 4), np.uint16), np.zeros((16, 24), np.uint16))])
  report = validation.validate_release(tmp_path)
  assert report.ok, report.format()
  assert report.num_frames == 3 and report.num_objects == 2 and report.num_frames_without_objects == 1
  assert report.convention == "diagonal" and report.convention_votes["diagonal"] >= 1
  assert report.categories == {"box": 2}
  assert "NOCS convention detected: diagonal" in report.format()


def test_objects_without_pixels_are_counted_not_failed(tmp_path):
  frame, raw, inst = _box_frame("f/a")
  hidden = release.ObjectAnnotation(9, "box", frame.objects[0].rotation,
                                    frame.objects[0].translation, frame.objects[0].size)
  frame.objects.append(hidden)  # Metadata only: no pixel of the map carries id 9.
  _write(tmp_path, [(frame, raw, inst), _box_frame("f/b")])
  report = validation.validate_release(tmp_path)
  assert report.ok, report.format()
  assert report.objects_without_pixels == ["f/a#9"]
  assert "without a pixel in the instance map (kept as box labels, no mask or NOCS targets): " \
         "1 (f/a#9)" in report.format()


def test_detects_per_axis(tmp_path):
  _write(tmp_path, [_box_frame("f/a", normalization="per_axis"),
                    _box_frame("f/b", normalization="per_axis", object_id=2)])
  report = validation.validate_release(tmp_path)
  assert report.ok, report.format()
  assert report.convention == "per_axis"


def test_report_names_the_convention_of_each_subset_with_its_votes(tmp_path):
  # What the TFDS build will record per subset, with the numbers behind the vote.
  _write(tmp_path, [_box_frame("k/a", normalization="per_axis"),
                    _box_frame("k/b", normalization="per_axis", object_id=2)], subset="kitti")
  _write(tmp_path, [_box_frame("h/a")], subset="hypersim")
  report = validation.validate_release(tmp_path)
  assert report.convention == "mixed"
  assert report.subset_convention_votes == {"kitti": {"per_axis": 2}, "hypersim": {"diagonal": 1}}
  text = report.format()
  assert "  kitti: per_axis (per_axis 2 = 100.0 % of the objects with NOCS)" in text
  assert "  hypersim: diagonal (diagonal 1 = 100.0 % of the objects with NOCS)" in text


def _bad_rotation(frame):
  frame.objects[0].rotation = frame.objects[0].rotation * 1.1


def _reflection(frame):
  frame.objects[0].rotation = frame.objects[0].rotation @ np.diag([1., 1., -1.])


def _duplicate(frame):
  frame.objects.append(release.ObjectAnnotation(
      frame.objects[0].object_id, "chair", np.eye(3), np.array([0., 0., 9.]), np.ones(3)))


@pytest.mark.parametrize("mutate, message", [
    (_bad_rotation, "not orthonormal"),
    (_reflection, "det -1"),
    (lambda f: f.objects[0].translation.__setitem__(0, np.nan), "translation .* NaN or Inf"),
    (lambda f: f.objects[0].size.__setitem__(1, np.inf), "size .* NaN or Inf"),
    (lambda f: f.objects[0].size.__setitem__(2, 0.0), r"size .* must be > 0"),
    (_duplicate, "duplicate object_id"),
    (lambda f: setattr(f.objects[0], "category", " _ "), "empty category name"),
    (lambda f: setattr(f.objects[0], "object_id", 7), r"object ids \[5\] not in the metadata"),
    (lambda f: setattr(f, "image_size", (32, 48)), "does not match image_size 32x48"),
    (lambda f: setattr(f, "image_name", "../../etc/x.png"), "image_name: .*escapes"),
    (lambda f: setattr(f, "nocs_image_downscale", 0.5), "must be finite and >= 1"),
    (lambda f: f.intrinsics.__setitem__(0, np.nan), "intrinsics .* NaN"),
])
def test_each_bad_metadata_entry_is_reported_with_its_frame(tmp_path, mutate, message):
  good, bad = _box_frame("f/good", object_id=3), _box_frame("f/bad")
  mutate(bad[0])
  _write(tmp_path, [good, bad])
  report = validation.validate_release(tmp_path)
  assert not report.ok
  assert report.bad_frames == {"f/bad"}, report.format()
  assert any(__import__("re").search(message, p.message) for p in report.problems), report.format()


def test_map_size_rule_without_image_size(tmp_path):
  ok = _box_frame("f/ok")
  ok[0].image_size = None  # 16 x 24 map, cx, cy = 12, 8: consistent.
  wrong = _box_frame("f/wrong")
  wrong[0].image_size = None
  wrong[0].nocs_image_downscale = 2.0  # 32 x 48 implied image vs 2 cy, 2 cx = 16, 24.
  _write(tmp_path, [ok, wrong])
  report = validation.validate_release(tmp_path)
  assert report.bad_frames == {"f/wrong"}, report.format()
  assert "inconsistent with the intrinsics" in report.format()


def test_missing_undecodable_and_escaping_maps(tmp_path):
  items = [_box_frame("f/missing"), _box_frame("f/garbage"), _box_frame("f/fine", object_id=2)]
  _write(tmp_path, items)
  (tmp_path / "f" / "missing_nocs.png").unlink()
  (tmp_path / "f" / "garbage_instances.png").write_bytes(b"\x89PNG garbage")
  path = tmp_path / "kitti_train_metadata.json"
  entries = json.loads(path.read_text())
  entries.append(dict(entries[2], omninocs_name="../../escape"))
  entries.append(dict(entries[2], omninocs_name="/abs/path"))
  path.write_text(json.dumps(entries))
  report = validation.validate_release(tmp_path)
  text = report.format()
  assert report.bad_frames == {"f/missing", "f/garbage", "../../escape", "/abs/path"}, text
  assert "BAD f/missing: NOCS map" in text and "is missing" in text
  assert "BAD f/garbage: instances map" in text and "cannot be decoded" in text
  assert "BAD ../../escape: omninocs_name:" in text and "escapes the release root" in text
  assert "is absolute" in text


def test_malformed_entries_and_file_names(tmp_path):
  _write(tmp_path, [_box_frame("f/a")])
  (tmp_path / "mars_train_metadata.json").write_text("[]")
  (tmp_path / "kitti_dev_metadata.json").write_text(json.dumps([{"omninocs_name": "x/1"}]))
  (tmp_path / "waymo_val_metadata.json").write_text("{not json")
  report = validation.validate_release(tmp_path)
  wheres = {p.where: p.message for p in report.problems}
  assert "unknown subset 'mars'" in wheres["mars_train_metadata.json"]
  assert "unknown split 'dev'" in wheres["kitti_dev_metadata.json"]
  assert "lacks 'image_name'" in wheres["x/1"]
  assert "cannot read metadata" in wheres["waymo_val_metadata.json"]


def test_duplicate_omninocs_names(tmp_path):
  a = _box_frame("f/a")
  _write(tmp_path, [a], split="train")
  _write(tmp_path, [a], split="val")
  report = validation.validate_release(tmp_path)
  assert [str(p) for p in report.problems] == ["f/a: omninocs_name used by 2 frames"]


def test_validate_frame_api(tmp_path):
  frame, raw, inst = _box_frame("f/a")
  release.write_frame_maps(tmp_path, frame, raw, inst)
  assert validation.validate_frame(tmp_path, frame) == []
  frame.objects[0].size[0] = -1
  assert any("must be > 0" in p for p in validation.validate_frame(tmp_path, frame, check_maps=False))


def test_source_images_are_checked_when_an_images_root_is_given(tmp_path):
  import cv2  # pylint: disable=g-import-not-at-top
  root, images_root = tmp_path / "release", tmp_path / "images"
  frames = [_box_frame("f/good"), _box_frame("f/small"), _box_frame("f/missing"),
            _box_frame("f/corrupt"), _box_frame("f/half", downscale=2.0)]
  for frame, _, _ in frames:
    frame.image_name = f"img/{frame.omninocs_name[2:]}.png"
  # f/half: metadata without image_size, 8x12 maps at downscale 2; its image is
  # 16x12, which fits the principal point rule's tolerance but not the maps.
  frames[4][0].image_size = None
  _write(root, frames)
  (images_root / "kitti" / "img").mkdir(parents=True)
  for name, hw in (("good", (16, 24)), ("small", (15, 24)), ("half", (16, 12))):
    cv2.imwrite(str(images_root / "kitti" / "img" / f"{name}.png"), np.zeros(hw + (3,), np.uint8))
  (images_root / "kitti" / "img" / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"x" * 40)

  assert validation.validate_release(root).ok  # The maps alone are fine.
  report = validation.validate_release(root, images_root=images_root)
  assert report.num_images_checked == 5
  problems = {p.where: p.message for p in report.problems}
  assert set(problems) == {"f/small", "f/missing", "f/corrupt", "f/half"}, report.format()
  assert "image is 15x24 but the metadata image_size is 16x24" in problems["f/small"]
  assert "is missing" in problems["f/missing"] and "missing.png" in problems["f/missing"]
  assert "cannot be decoded" in problems["f/corrupt"]
  assert "does not match the image 16x12 / downscale 2" in problems["f/half"]
  assert "source images checked: 5" in report.format()


def test_an_escaping_image_name_is_reported_once_and_never_opened(tmp_path):
  frame, raw, inst = _box_frame("f/a")
  frame.image_name = "../../outside.png"
  (tmp_path / "outside.png").write_bytes(b"")  # Would be 'cannot be decoded' if opened.
  _write(tmp_path / "release", [(frame, raw, inst)])
  report = validation.validate_release(tmp_path / "release", images_root=tmp_path / "images")
  assert [p.message for p in report.problems] == [
      "image_name: path '../../outside.png' escapes the release root"]
  assert report.num_images_checked == 0


def test_a_map_that_misfits_image_size_is_reported_by_the_map_check_only(tmp_path):
  # The maps are 8x12 but image_size says 16x24 at downscale 1: check_frame_maps
  # reports it (NOCS and instances). The image matches image_size, so the image
  # check adds nothing: one fact, reported once per map.
  import cv2  # pylint: disable=g-import-not-at-top
  frame, raw, inst = _box_frame("f/a", image_size=(16, 24), downscale=2.0)
  frame.nocs_image_downscale = 1.0
  frame.image_name = "img/a.png"
  _write(tmp_path / "release", [(frame, raw, inst)])
  (tmp_path / "images" / "kitti" / "img").mkdir(parents=True)
  cv2.imwrite(str(tmp_path / "images" / "kitti" / "img" / "a.png"), np.zeros((16, 24, 3), np.uint8))
  report = validation.validate_release(tmp_path / "release", images_root=tmp_path / "images")
  messages = [p.message for p in report.problems]
  assert len(messages) == 2, messages
  assert messages[0].startswith("NOCS map size 8x12 does not match image_size 16x24")
  assert messages[1].startswith("instances map size 8x12 does not match image_size 16x24")


# -- Instance masks: dense, point-like, absent -----------------------------------------


def _fill(pixels, frame):
  return validation.object_mask_fill(pixels, frame.objects[0], frame.intrinsics,
                                     frame.nocs_image_downscale)


def test_object_mask_fill_hand_values():
  frame, _, inst = _box_frame("f/a")  # The front face: 8 x 8 pixels, the projected box's.
  face = inst == 5
  dense = _fill(face, frame)
  assert (dense.pixels, dense.box_pixels, dense.fill) == (64, pytest.approx(64.0),
                                                          pytest.approx(1.0))
  assert (dense.thin, dense.largest_piece, dense.kind, dense.has_mask) == (0.0, 1.0, "mask", True)
  # Points: every 5th pixel (4 isolated points); scan lines: every 2nd row of the face.
  points = _fill(point_maps.every_nth_pixel(face, 5), frame)
  assert (points.pixels, points.thin, points.largest_piece) == (4, 1.0, 0.25)
  assert points.fill == pytest.approx(4 / 64) and points.point_like and not points.has_mask
  lines = face.copy()
  lines[np.arange(16) % 2 != 0] = False
  scan = _fill(lines, frame)
  assert (scan.pixels, scan.thin, scan.largest_piece, scan.kind) == (32, 1.0, 0.25, "point_like")
  # A one-pixel sliver (an occluded object's edge) is thin but one piece: a mask.
  sliver = np.zeros_like(face)
  sliver[4:12, 8] = True
  assert _fill(sliver, frame).thin == 1.0 and _fill(sliver, frame).has_mask
  # Two thick pieces (an occluder across the face): a mask.
  split = face.copy()
  split[:, 11:13] = False
  assert _fill(split, frame).largest_piece == 0.5 and _fill(split, frame).has_mask
  absent = _fill(np.zeros_like(face), frame)
  assert (absent.pixels, absent.kind, absent.has_mask, absent.fill) == (0, "absent", False, 0.0)
  # Map pixels at downscale 2: the box's area in map pixels.
  frame2, _, inst2 = _box_frame("f/b", downscale=2.0)
  assert _fill(inst2 == 5, frame2).box_pixels == pytest.approx(16.0)


def test_point_like_and_absent_objects_are_counted_per_subset(tmp_path):
  frame, raw, inst = _box_frame("k/points")
  sparse = np.where(point_maps.every_nth_pixel(inst == 5, 5), inst, 0).astype(np.uint16)
  hidden = release.ObjectAnnotation(9, "box", frame.objects[0].rotation,
                                    frame.objects[0].translation, frame.objects[0].size)
  frame.objects.append(hidden)  # No pixel of the map.
  _write(tmp_path, [(frame, raw, sparse), _box_frame("k/dense", object_id=3)], subset="kitti")
  _write(tmp_path, [_box_frame("h/a")], subset="hypersim")
  report = validation.validate_release(tmp_path)
  assert report.ok, report.format()
  records = {s: t.record() for s, t in report.subset_masks.items()}
  assert records["kitti"] == {
      "objects": 3, "with_mask": 1, "point_like": 1, "absent": 1,
      "median_fill": pytest.approx((4 / 64 + 1.0) / 2),
      "example_objects": {"absent": ["k/points#9"], "point_like": ["k/points#5"]}}
  assert records["hypersim"]["with_mask"] == 1 and records["hypersim"]["point_like"] == 0
  record = validation.masks_record(report.subset_masks)
  assert (record["objects"], record["with_mask"], record["point_like"], record["absent"]) == (
      4, 2, 1, 1)
  text = report.format()
  assert ("  kitti: 3 objects: 1 with a mask, 1 point-like, 1 without pixels; median fill "
          "0.531 (e.g. absent: k/points#9; point_like: k/points#5)") in text
  assert "  hypersim: 1 objects: 1 with a mask, 0 point-like, 0 without pixels" in text


def test_the_synthetic_generator_keeps_every_mask_and_its_lidar_points_are_point_like():
  # The standard `synthetic` config's frames (its size, seed, generator): every object is
  # a mask. The same scenes with the instance map cut to the LiDAR returns: point-like.
  from nocsformer_jax.data import synthetic  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.data.synthetic import release_writer  # pylint: disable=g-import-not-at-top
  kinds, lidar_kinds = collections.Counter(), collections.Counter()
  for index in range(48):
    rng = release_writer.frame_rng(0, "val", index)
    dense = synthetic.render_frame(rng, (192, 192))
    for obj in dense["objects"]:
      fill = validation.object_mask_fill(dense["instances"] == obj.object_id, obj,
                                         dense["intrinsics"], 1.0)
      kinds[fill.kind] += 1
    rng = release_writer.frame_rng(0, "val", index)
    sparse = synthetic.render_frame(rng, (192, 192), lidar=synthetic.LidarPattern())
    points = np.where(sparse["nocs_raw"][..., 3] > 0, sparse["instances"], 0)
    for obj in sparse["objects"]:
      fill = validation.object_mask_fill(points == obj.object_id, obj, sparse["intrinsics"], 1.0)
      lidar_kinds[fill.kind if fill.pixels > 1 else f"{fill.kind} ({fill.pixels} px)"] += 1
  assert set(kinds) == {"mask"} and kinds["mask"] > 150, kinds
  # One point is one piece, as a dense sliver is: it keeps its mask (or is absent).
  assert set(lidar_kinds) <= {"point_like", "mask (1 px)", "absent (0 px)"}, lidar_kinds
  assert lidar_kinds["point_like"] > 0.95 * sum(lidar_kinds.values()), lidar_kinds


def test_report_lists_each_subsets_names_and_marks_those_no_table_knows(tmp_path):
  _write(tmp_path, [_box_frame("k/a", category="Traffic_Cone"),
                    _box_frame("k/b", category="Space Ship")], subset="nuscenes")
  _write(tmp_path, [_box_frame("w/a", category="shoes")], subset="waymo")
  report = validation.validate_release(tmp_path)
  assert report.ok, report.format()  # A name no table knows is not a problem.
  assert report.subset_categories == {"nuscenes": {"traffic cone": 1, "space ship": 1},
                                      "waymo": {"shoe": 1}}
  text = report.format()
  assert "categories: 3 (1 not in the category table" in text
  assert "  nuscenes: space ship* 1, traffic cone 1" in text and "  waymo: shoe 1" in text


def test_projected_box_hand_values():
  k = np.array([100.0, 100.0, 50.0, 50.0])
  # Unit cube 5 m ahead: nearest face at z = 4.5 spans x = +-0.5 -> u = 50 +- 100 * 0.5 / 4.5.
  box = validation.projected_box(np.eye(3), [0.0, 0.0, 5.0], [1.0, 1.0, 1.0], k, (100, 100))
  np.testing.assert_allclose(box, [50 - 100 / 9, 50 - 100 / 9, 50 + 100 / 9, 50 + 100 / 9],
                             rtol=1e-6)
  # A box reaching behind the camera is clipped at the near plane: covers the image.
  box = validation.projected_box(np.eye(3), [0.0, 0.0, 0.5], [2.0, 2.0, 2.0], k, (100, 120))
  np.testing.assert_allclose(box, [0, 0, 120, 100])
  # Entirely behind the camera: degenerate.
  box = validation.projected_box(np.eye(3), [0.0, 0.0, -3.0], [1.0, 1.0, 1.0], k, (100, 100))
  assert box[2] - box[0] == 0 or box[3] - box[1] == 0
  # Consistent with geometry.project for a rotated box fully in view.
  r = geometry.axis_angle_to_matrix([0.3, 1.0, 0.2], 0.7)
  corners = geometry.box_corners(r, [0.2, -0.1, 4.0], [0.5, 0.8, 0.3])
  uv = geometry.project(corners, k)
  box = validation.projected_box(r, [0.2, -0.1, 4.0], [0.5, 0.8, 0.3], k, (100, 100))
  np.testing.assert_allclose(box, np.concatenate([uv.min(0), uv.max(0)]), rtol=1e-5)
