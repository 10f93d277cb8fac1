"""Rendered frames: exact geometry, determinism, sparse NOCS, symmetric labels."""

import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.data import categories
from nocsformer_jax.data import release
from nocsformer_jax.data import synthetic


@pytest.fixture(scope="module")
def frames():
  return [synthetic.render_frame(np.random.default_rng(s), (64, 80)) for s in range(6)]


def test_nocs_unprojects_to_rendered_depth_within_1mm(frames):
  checked = 0
  for out in frames:
    nocs, valid = release.nocs_from_raw(out["nocs_raw"])
    uv = geometry.pixel_centers(64, 80)
    for obj in out["objects"]:
      sel = valid & (out["instances"] == obj.object_id)
      if not sel.any():
        continue
      points = geometry.camera_from_nocs(nocs[sel][None].astype(np.float64), obj.rotation,
                                         obj.translation, obj.size)[0]
      np.testing.assert_allclose(points[:, 2], out["depth"][sel], atol=1e-3)
      ray = geometry.unproject(uv[sel], out["depth"][sel].astype(np.float64), out["intrinsics"])
      np.testing.assert_allclose(points, ray, atol=1e-3)
      checked += sel.sum()
  assert checked > 500


def test_nocs_matches_renderer_object_coordinates(frames):
  # Independent of nocs_prep: the renderer's own hit points in the object frame.
  for out in frames:
    nocs, valid = release.nocs_from_raw(out["nocs_raw"])
    for obj in out["objects"]:
      sel = valid & (out["instances"] == obj.object_id)
      local = geometry.object_from_nocs(nocs[sel][None].astype(np.float64), obj.size)[0]
      np.testing.assert_allclose(local, out["object_coords"][sel], atol=1e-3)


def test_instances_match_rendered_ids_and_nocs_is_dense(frames):
  for out in frames:
    np.testing.assert_array_equal(out["instances"], out["instance_ids"])
    on_object = (out["instances"] != 0) & (out["instances"] != release.UNKNOWN_ID)
    valid = out["nocs_raw"][..., 3] > 0
    assert not np.any(valid & ~on_object)
    assert valid[on_object].mean() > 0.99  # Dense depth: only tolerance-edge pixels may miss.
    assert out["image"].dtype == np.uint8 and out["image"].shape == (64, 80, 3)
    for obj in out["objects"]:
      assert geometry.rotation_error(obj.rotation) is None


def test_deterministic_per_seed():
  a = synthetic.render_frame(np.random.default_rng(3), (32, 32))
  b = synthetic.render_frame(np.random.default_rng(3), (32, 32))
  c = synthetic.render_frame(np.random.default_rng(4), (32, 32))
  for key in ("image", "depth", "nocs_raw", "instances"):
    np.testing.assert_array_equal(a[key], b[key])
  assert not np.array_equal(a["image"], c["image"])


def test_lidar_frames_are_the_dense_frames_with_sparse_nocs():
  """Same image, boxes and dense mask; NOCS a few % of the dense NOCS, equal where kept."""
  for downscale in (1.0, 2.0):
    dense = synthetic.render_frame(synthetic.frame_rng(0, "train", 3), (96, 96),
                                   nocs_downscale=downscale)
    sparse = synthetic.render_frame(synthetic.frame_rng(0, "train", 3), (96, 96),
                                    nocs_downscale=downscale, lidar=synthetic.LidarPattern())
    np.testing.assert_array_equal(sparse["image"], dense["image"])
    np.testing.assert_array_equal(sparse["instances"], dense["instances"])
    assert [o.object_id for o in sparse["objects"]] == [o.object_id for o in dense["objects"]]
    kept, full = sparse["nocs_raw"][..., 3] > 0, dense["nocs_raw"][..., 3] > 0
    assert not np.any(kept & ~full)
    np.testing.assert_array_equal(sparse["nocs_raw"][kept], dense["nocs_raw"][kept])
    # Returns every 8 x 3 px less 10 %: 3.75 % of full-resolution pixels; a map pixel of
    # pitch d collects d x d of them.
    share = kept.sum() / full.sum()
    expected = 0.9 * downscale ** 2 / 24
    assert 0.5 * expected < share < 1.5 * expected, share
    # The depth written next to it is the scan's.
    assert 0 < np.count_nonzero(sparse["depth"]) < 0.1 * np.count_nonzero(dense["depth"])


def test_symmetric_labels_are_the_rendered_frame_turned_by_a_symmetry():
  turned = {"z": 0, "z180": 0}
  facing = {"z": [], "none": []}
  for seed in range(24):
    arbitrary = synthetic.render_frame(np.random.default_rng(seed), (64, 64))
    rendered = synthetic.render_frame(np.random.default_rng(seed), (64, 64),
                                      symmetric_labels="as_rendered")
    # The same image, ids and depth: only labels change.
    np.testing.assert_array_equal(arbitrary["image"], rendered["image"])
    np.testing.assert_array_equal(arbitrary["instance_ids"], rendered["instance_ids"])
    np.testing.assert_array_equal(arbitrary["depth"], rendered["depth"])
    for a, r in zip(arbitrary["objects"], rendered["objects"], strict=True):
      kind = categories.symmetry(a.category)
      np.testing.assert_array_equal(a.translation, r.translation)
      np.testing.assert_array_equal(a.size, r.size)
      turn = r.rotation.T @ a.rotation  # = g^T: a turn about the object's +Z.
      np.testing.assert_allclose(turn[2], [0, 0, 1], atol=1e-12)
      np.testing.assert_allclose(turn[:, 2], [0, 0, 1], atol=1e-12)
      if kind == "none":
        np.testing.assert_array_equal(a.rotation, r.rotation)
      elif kind == "z180":
        assert np.allclose(turn, np.eye(3)) or np.allclose(turn, np.diag([-1.0, -1.0, 1.0]))
      if kind != "none":
        turned[kind] += not np.allclose(turn, np.eye(3))
      if kind in facing:  # Front (+X) towards the camera, in the image plane's terms.
        front, to_camera = a.rotation[:, 0], -a.translation
        facing[kind].append(front[[0, 2]] @ to_camera[[0, 2]] /
                            np.linalg.norm(front[[0, 2]]) / np.linalg.norm(to_camera[[0, 2]]))
    # The maps follow the labels: NOCS of the arbitrary labels are the turned ones.
    for a, r in zip(arbitrary["objects"], rendered["objects"]):
      sel = arbitrary["instances"] == a.object_id
      if categories.symmetry(a.category) == "none" or not sel.any():
        continue
      nocs_a = arbitrary["nocs_raw"][sel][:, :3] / 65535.0
      nocs_r = rendered["nocs_raw"][sel][:, :3] / 65535.0
      g = (r.rotation.T @ a.rotation).T
      np.testing.assert_allclose(nocs_a, geometry.turn_nocs(nocs_r, g), atol=3e-4)
  assert turned["z"] > 10 and turned["z180"] > 3
  # Asymmetric fronts mostly face the camera (FACING_PROB); "z" labels point anywhere.
  within = {k: np.mean(np.asarray(v) > np.cos(np.deg2rad(60))) for k, v in facing.items()}
  assert within["none"] > 0.6 and within["z"] < 0.55, within


def test_symmetric_labels_must_be_named():
  with pytest.raises(ValueError, match="symmetric_labels must be one of"):
    synthetic.render_frame(np.random.default_rng(0), (32, 32), symmetric_labels="random")
