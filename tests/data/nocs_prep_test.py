"""NOCS preparation on hand-built scenes; canonical-orientation offsets."""

import logging

import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.data import nocs_prep
from nocsformer_jax.data import release

# A 1 x 2 x 2 m box (diagonal 3) 5 m ahead, front (+X) facing the camera, +Z up:
# object X = camera -Z, object Y = camera +X, object Z = camera -Y.
ROT = np.array([[0., 1., 0.], [0., 0., -1.], [-1., 0., 0.]])
TRANS = np.array([0., 0., 5.])
SIZE = np.array([1., 2., 2.])
# 4 x 6 image, fx = fy = 9, principal point (3, 2): at depth 4.5 (the front
# face) pixel column j lies at x = (j + .5 - 3) / 2 and row i at y = (i + .5 - 2) / 2.
INTR = np.array([9., 9., 3., 2.])


def _box(object_id=7, rot=ROT, trans=TRANS, size=SIZE, category="box"):
  return release.ObjectAnnotation(object_id, category, np.asarray(rot, float),
                                  np.asarray(trans, float), np.asarray(size, float))


def _depth():
  depth = np.full((4, 6), 4.5)
  depth[:, [0, 5]] = 10.0  # |x| = 1.25 > 1: misses the box, hits a wall.
  return depth


def _q(v):
  return np.round(np.asarray(v) * 65535).astype(np.uint16)


def test_frontal_box_hand_values_without_mask():
  raw, inst = nocs_prep.compute_maps(_depth(), INTR, [_box()])
  # Hand-derived: n = R^T (x - t) / 3 + 0.5 -> (0.5 / 3 + .5, x / 3 + .5, -y / 3 + .5).
  x = np.array([-.75, -.25, .25, .75])
  y = np.array([-.75, -.25, .25, .75])
  np.testing.assert_array_equal(inst[:, [0, 5]], 0)
  np.testing.assert_array_equal(inst[:, 1:5], 7)
  np.testing.assert_array_equal(raw[:, [0, 5]], 0)
  np.testing.assert_array_equal(raw[:, 1:5, 3], 65535)
  np.testing.assert_array_equal(raw[:, 1:5, 0], _q(np.full((4, 4), 2 / 3)))
  np.testing.assert_array_equal(raw[:, 1:5, 1], _q(np.broadcast_to(x / 3 + .5, (4, 4))))
  np.testing.assert_array_equal(raw[:, 1:5, 2], _q(np.broadcast_to((-y / 3 + .5)[:, None], (4, 4))))


def test_per_axis_normalisation():
  raw, _ = nocs_prep.compute_maps(_depth(), INTR, [_box()], normalization="per_axis")
  # Per axis: (0.5 / 1 + .5, x / 2 + .5, -y / 2 + .5); the front face is at NOCS X = 1.
  np.testing.assert_array_equal(raw[0, 1, :3], _q([1.0, -.75 / 2 + .5, .75 / 2 + .5]))


def test_mask_limits_ownership_and_keeps_sparse_nocs():
  mask = np.zeros((4, 6), np.uint16)
  mask[:, :3] = 7  # Column 0 is in the mask but its depth point is far outside the box.
  mask[3, 3] = release.UNKNOWN_ID
  mask[0, 4] = 99  # An id that is not an object of the frame -> unknown.
  depth = _depth()
  depth[1, 1] = 0  # Sparse depth inside the mask.
  raw, inst = nocs_prep.compute_maps(depth, INTR, [_box()], mask)
  expected = np.zeros((4, 6), np.uint16)
  expected[:, :3] = 7
  expected[3, 3] = expected[0, 4] = release.UNKNOWN_ID
  np.testing.assert_array_equal(inst, expected)
  valid = raw[..., 3] > 0
  expected_valid = np.zeros((4, 6), bool)
  expected_valid[:, 1:3] = True
  expected_valid[1, 1] = False
  np.testing.assert_array_equal(valid, expected_valid)


def test_sparse_depth_without_mask_is_unknown():
  depth = _depth()
  depth[2, 2] = np.nan
  depth[2, 3] = 0
  _, inst = nocs_prep.compute_maps(depth, INTR, [_box()])
  assert inst[2, 2] == inst[2, 3] == release.UNKNOWN_ID and inst[2, 1] == 7


def test_nearest_box_centre_wins():
  # Two overlapping boxes; the face point at x = -0.75 is inside both, nearer box b's centre.
  a = _box(1, trans=[0.5, 0., 5.])
  b = _box(2, trans=[-0.5, 0., 5.])
  _, inst = nocs_prep.compute_maps(_depth(), INTR, [a, b])
  # Columns at x = -1.25 .. 1.25; the outer two hit the wall; x = -.25 and .25 are in both boxes.
  np.testing.assert_array_equal(inst[0], [0, 2, 2, 1, 1, 0])


def test_downscale_splats_nearest_point():
  depth = np.full((4, 6), 4.6)
  depth[0::2, 1::2] = 4.5  # The nearest point of each 2 x 2 block: pixel (2a, 2b + 1).
  raw, inst = nocs_prep.compute_maps(depth, INTR, [_box()], downscale=2)
  assert raw.shape == (2, 3, 4) and inst.shape == (2, 3)
  full, _ = nocs_prep.compute_maps(depth, INTR, [_box()])
  np.testing.assert_array_equal(raw[..., :3], full[0::2, 1::2, :3])
  np.testing.assert_array_equal(inst, [[7, 7, 0], [7, 7, 0]])  # Column 5 (x = 1.25) misses the box.


def test_downscaled_mask_is_read_at_map_pixel_centres():
  # Map pixel (i, j) at downscale 2 is centred at image (2j + 1, 2i + 1)
  # (geometry.cameras convention), i.e. inside full-res pixel (2i + 1, 2j + 1).
  # The mask differs at odd/even rows and columns, so reading any other pixel
  # of the 2 x 2 block (e.g. the corner (2i, 2j)) gives another id.
  mask = np.zeros((4, 6), np.uint16)
  mask[1::2, 1::2] = 7  # Odd row, odd column: the centre pixels.
  mask[1::2, 0::2] = 3
  mask[0::2, 1::2] = 5
  far = [_box(3, trans=[0., 0., 50.]), _box(5, trans=[0., 0., 60.])]  # Listed ids, no points.
  _, inst = nocs_prep.compute_maps(_depth(), INTR, [_box()] + far, mask, downscale=2)
  np.testing.assert_array_equal(inst, np.full((2, 3), 7))

def test_random_scene_round_trip():
  # Points on a random box surface seen by the camera: NOCS un-projects to them.
  rng = np.random.default_rng(0)
  rot = geometry.random_rotations(rng, 1)[0]
  obj = _box(3, rot=rot, trans=[0.1, -0.2, 6.0], size=[2., 1.5, 1.])
  h, w = 24, 32
  intr = np.array([40., 40., 16., 12.])
  uv = geometry.pixel_centers(h, w).reshape(-1, 2)
  depth = rng.uniform(5.5, 6.5, h * w)
  raw, inst = nocs_prep.compute_maps(depth.reshape(h, w), intr, [obj])
  nocs, valid = release.nocs_from_raw(raw)
  points = geometry.unproject(uv, depth, intr).reshape(h, w, 3)
  back = geometry.camera_from_nocs(nocs[valid][None], rot, obj.translation, obj.size)[0]
  assert valid.sum() > 50
  np.testing.assert_allclose(back, points[valid], atol=1e-3)
  local = (points - obj.translation) @ rot
  inside = np.all(np.abs(local) <= obj.size / 2 + 0.01 * np.linalg.norm(obj.size), -1)
  np.testing.assert_array_equal(valid, inside)


# -- Canonical-orientation offsets ------------------------------------------------


def _corners(obj):
  return {tuple(np.round(c, 9)) for c in geometry.box_corners(obj.rotation, obj.translation, obj.size)}


@pytest.mark.parametrize("offset", [nocs_prep.Y_UP_TO_Z_UP, nocs_prep.CAMERA_STYLE_TO_Z_UP,
                                    nocs_prep.YAW_90, nocs_prep.YAW_180])
def test_offset_keeps_the_box_and_permutes_axes(offset):
  src = _box(rot=geometry.random_rotations(np.random.default_rng(1), 1)[0], size=[1., 2., 3.])
  out = nocs_prep.apply_offset(src, offset)
  assert _corners(out) == _corners(src)
  # Canonical axis k points along source axis where offset[:, k] is non-zero.
  for k in range(3):
    j = np.argmax(np.abs(offset[:, k]))
    np.testing.assert_allclose(out.rotation[:, k], offset[j, k] * src.rotation[:, j], atol=1e-12)
    assert out.size[k] == src.size[j]


def test_camera_style_frame_maps_to_z_up_front_x():
  # Camera-style box: X right (width), Y down (height), Z front (length).
  src = _box(rot=np.eye(3), size=[1.8, 1.5, 4.5])
  out = nocs_prep.apply_offset(src, nocs_prep.CAMERA_STYLE_TO_Z_UP)
  np.testing.assert_allclose(out.size, [4.5, 1.8, 1.5])  # length, width, height.
  np.testing.assert_allclose(out.rotation[:, 0], [0, 0, 1])  # Front = source +Z.
  np.testing.assert_allclose(out.rotation[:, 2], [0, -1, 0])  # Up = source -Y.


def test_offset_table_precedence():
  offsets = nocs_prep.OrientationOffsets(
      table={("KITTI", "car"): nocs_prep.YAW_180, ("kitti", "*"): nocs_prep.YAW_90},
      instances={("kitti", "frame/1", 4): nocs_prep.Y_UP_TO_Z_UP})
  np.testing.assert_array_equal(offsets.offset("kitti3d", "Car"), nocs_prep.YAW_180)
  np.testing.assert_array_equal(offsets.offset("kitti", "van"), nocs_prep.YAW_90)
  np.testing.assert_array_equal(offsets.offset("kitti", "car", "frame/1", 4), nocs_prep.Y_UP_TO_Z_UP)
  np.testing.assert_array_equal(offsets.offset("kitti", "car", "frame/1", 5), nocs_prep.YAW_180)
  np.testing.assert_array_equal(offsets.offset("waymo", "car"), np.eye(3))
  np.testing.assert_array_equal(offsets.offset("synthetic", "chair"), np.eye(3))


def test_offsets_must_be_signed_permutations():
  with pytest.raises(ValueError, match="signed permutation"):
    nocs_prep.OrientationOffsets(table={("kitti", "car"): geometry.axis_angle_to_matrix([0, 0, 1], .3)})
  with pytest.raises(ValueError, match="det"):
    nocs_prep.OrientationOffsets(table={("kitti", "car"): np.diag([1., 1., -1.])})


def test_prepare_frame_applies_offsets_before_nocs(tmp_path):
  # The source labels the box with a 180-degree-yawed frame; the table undoes it.
  src = nocs_prep.apply_offset(_box(), nocs_prep.YAW_180)
  frame = release.Frame("i.png", "k/1", 1.0, INTR, [src], subset="kitti", split="train")
  offsets = nocs_prep.OrientationOffsets(table={("kitti", "box"): nocs_prep.YAW_180})
  out = nocs_prep.prepare_frame(tmp_path, frame, _depth(), offsets=offsets)
  np.testing.assert_allclose(out.objects[0].rotation, ROT, atol=1e-12)
  assert out.image_size == (4, 6)
  expected, _ = nocs_prep.compute_maps(_depth(), INTR, [_box()])
  np.testing.assert_array_equal(release.read_nocs_raw(tmp_path, out), expected)
  plain = nocs_prep.prepare_frame(tmp_path / "plain", frame, _depth())  # No offset: flipped NOCS.
  got = release.read_nocs_raw(tmp_path / "plain", plain)
  np.testing.assert_array_equal(got[0, 1, 0], _q(1 / 3))  # Front face at NOCS X = 0.5 - 1/6.


def test_prepare_frame_keeps_any_category_name(tmp_path):
  frame = release.Frame("i.png", "k/2", 1.0, INTR, [_box(category="Space_Ship")], subset="kitti")
  assert nocs_prep.prepare_frame(tmp_path, frame, _depth()).objects[0].category == "space ship"
  frame.objects[0].category = " "
  with pytest.raises(release.ReleaseError, match="frame 'k/2'.*empty category"):
    nocs_prep.prepare_frame(tmp_path / "empty", frame, _depth())


@pytest.mark.parametrize("box, message", [
    (dict(rot=1.3 * np.eye(3)), "object 7: rotation is not orthonormal"),
    (dict(trans=[np.nan, 0.0, 5.0]), "object 7: translation .* NaN"),
    (dict(size=[1.0, 0.0, 2.0]), "object 7: size"),
    (dict(object_id=0), "object 0: object_id must be in"),
])
def test_prepare_frame_refuses_bad_boxes_and_writes_nothing(tmp_path, box, message):
  frame = release.Frame("i.png", "k/3", 1.0, INTR, [_box(**box)], subset="kitti")
  with pytest.raises(release.ReleaseError, match="frame 'k/3': .*" + message):
    nocs_prep.prepare_frame(tmp_path, frame, _depth())
  assert not list(tmp_path.rglob("*.png"))


def test_prepare_frame_warns_about_objects_without_pixels(tmp_path, caplog):
  # Object 8 sits 20 m to the side: no depth point of the 4 x 6 frame falls in its box.
  far = _box(object_id=8, trans=[20.0, 0.0, 5.0])
  frame = release.Frame("i.png", "k/3", 1.0, INTR, [_box(), far], subset="kitti")
  with caplog.at_level(logging.WARNING, logger=nocs_prep.__name__):
    out = nocs_prep.prepare_frame(tmp_path, frame, _depth())
  assert [o.object_id for o in out.objects] == [7, 8]  # Kept, as a box label.
  inst = release.read_instances(tmp_path, out)
  assert np.any(inst == 7) and not np.any(inst == 8)
  warnings = [r.getMessage() for r in caplog.records]
  assert len(warnings) == 1 and "'k/3'" in warnings[0] and "[8]" in warnings[0], warnings
