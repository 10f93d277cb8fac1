"""Synthetic scenes: exact geometry, determinism, variety, release validity."""

import cv2
import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.data import categories
from nocsformer_jax.data import release
from nocsformer_jax.data import synthetic
from nocsformer_jax.data import validation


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


def test_image_rectangle_culling_changes_no_pixel(monkeypatch):
  def render_cases():  # Fresh generators each time: rendering consumes them.
    # Frames at the generator's size and a downscaled-map frame (rays off the pixel grid).
    cases = [(synthetic.frame_rng(0, "train", i), (192, 192), 1.0) for i in range(4)]
    cases.append((np.random.default_rng(7), (96, 128), 2.0))
    return [synthetic.render_frame(rng, size, nocs_downscale=d) for rng, size, d in cases]

  culled = render_cases()
  monkeypatch.setattr(synthetic, "_rays_near_box", lambda uv, *_: np.arange(len(uv)))
  for a, b in zip(culled, render_cases()):
    for key in ("image", "depth", "instance_ids", "nocs_raw", "instances", "object_coords"):
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize("height,width,downscale,alignment",
                         [(96, 128, 1.0, "block"), (48, 64, 2.0, "block"),
                          (48, 64, 2.0, "subsample")])
def test_rays_near_box_on_a_grid_selects_the_same_rays(height, width, downscale, alignment):
  intr = np.array([100.0, 100.0, 64.0, 48.0])
  uv = geometry.pixel_centers(height, width, downscale, alignment).reshape(-1, 2)
  rng = np.random.default_rng(height + int(downscale))
  for _ in range(30):  # Boxes inside, across and outside the image, some behind it.
    rot = geometry.random_rotations(rng, 1)[0]
    trans = rng.uniform([-2.0, -1.5, -0.5], [2.0, 1.5, 6.0])
    half = rng.uniform(0.05, 0.8, 3)
    grid = synthetic._rays_near_box(uv, intr, rot, trans, half, grid_width=width)
    # The point test: every centre inside the projected corners' rectangle grown by a
    # pixel, or every centre for a box reaching behind the image plane.
    corners = geometry.box_corners(rot, trans, 2 * half)
    if np.any(corners[:, 2] <= 1e-3):
      expected = np.arange(len(uv))
    else:
      projected = geometry.project(corners, intr)
      lo, hi = projected.min(0) - 1, projected.max(0) + 1
      expected = np.nonzero(np.all((uv >= lo) & (uv <= hi), axis=-1))[0]
    np.testing.assert_array_equal(grid, expected)


def test_ray_box_is_the_slab_test_bit_for_bit():
  # The renders are pinned by the dataset version: `_ray_box` must give exactly what the
  # row reductions of the slab test give (`max` / `min` / `argmax` over the 3 slabs),
  # ties included (rays through an edge or a corner enter two or three slabs at once).
  rng = np.random.default_rng(7)
  half = np.array([0.3, 0.3, 0.4])
  o = np.array([-0.9, -0.9, -1.3])
  d = rng.normal(size=(4000, 3))
  # Equal x and y: the x and y slabs give the same t, bit for bit (edges, corners).
  d[:1000, 1] = d[:1000, 0] = np.abs(d[:1000, 0])
  safe = np.where(np.abs(d) < 1e-15, 1e-15, d)
  inv_d = 1.0 / safe
  t, normal = synthetic._ray_box(o, safe, inv_d, np.zeros(3), half)
  t1, t2 = (-half - o) * inv_d, (half - o) * inv_d
  tn = np.minimum(t1, t2)
  tnear, tfar = tn.max(1), np.maximum(t1, t2).min(1)
  expected_t = np.where((tfar >= tnear) & (tnear > synthetic._EPS), tnear, np.inf)
  axis = tn.argmax(1)
  assert len(np.unique(axis)) == 3 and np.any(np.sum(tn == tnear[:, None], 1) > 1)  # Ties.
  expected_normal = np.zeros_like(d)
  expected_normal[np.arange(len(d)), axis] = -np.sign(safe[np.arange(len(d)), axis])
  np.testing.assert_array_equal(t, expected_t)
  np.testing.assert_array_equal(normal, expected_normal)
  t_only, none = synthetic._ray_box(o, safe, inv_d, np.zeros(3), half, with_normal=False)
  np.testing.assert_array_equal(t_only, expected_t)
  assert none is None


def test_rays_near_box_keeps_every_ray_that_hits_and_skips_far_ones():
  intr = np.array([100.0, 100.0, 64.0, 48.0])
  uv = geometry.pixel_centers(96, 128).reshape(-1, 2)
  rot = geometry.axis_angle_to_matrix([0.3, 1.0, 0.2], 0.7)
  half = np.array([0.3, 0.2, 0.4])
  d = np.stack([(uv[:, 0] - intr[2]) / intr[0], (uv[:, 1] - intr[3]) / intr[1],
                np.ones(len(uv))], -1)
  for trans, all_kept in (([0.2, -0.1, 3.0], False), ([0.3, 0.0, 0.45], True)):
    trans = np.asarray(trans)
    near = synthetic._rays_near_box(uv, intr, rot, trans, half, grid_width=128)
    d_obj = d @ rot
    safe = np.where(np.abs(d_obj) < 1e-15, 1e-15, d_obj)
    t, _ = synthetic._ray_box(-trans @ rot, safe, 1.0 / safe, np.zeros(3), half)
    hits = np.nonzero(np.isfinite(t))[0]
    assert len(hits) and np.isin(hits, near).all()
    # In front of the camera only the box's image rectangle; reaching behind it: all.
    assert (len(near) == len(uv)) == all_kept
    if not all_kept:
      assert len(near) < 2 * len(hits)


@pytest.mark.parametrize("category", synthetic.CATEGORIES)
def test_parts_fill_a_tight_box(category):
  rng = np.random.default_rng(0)
  for regime in ("tabletop", "room", "street"):
    size, parts = synthetic.sample_shape(rng, category, regime)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for p in parts:
      if p.kind == "box":
        ext = p.half
      else:
        ext = np.full(3, p.half[0])
        ext[p.axis] = p.half[1]
      lo, hi = np.minimum(lo, p.centre - ext), np.maximum(hi, p.centre + ext)
    np.testing.assert_allclose(lo, -size / 2, atol=1e-9)
    np.testing.assert_allclose(hi, size / 2, atol=1e-9)


def test_semantic_fronts():
  rng = np.random.default_rng(0)
  size, parts = synthetic.sample_shape(rng, "chair")
  back = max(parts, key=lambda p: p.centre[2])  # The highest part is the back ...
  assert back.centre[0] < -size[0] / 4  # ... at -X: the chair faces +X.
  size, parts = synthetic.sample_shape(rng, "car")
  cabin = parts[1]
  assert cabin.centre[0] < 0  # Cabin set back: the hood is at +X.
  size, parts = synthetic.sample_shape(rng, "mug")
  assert max(p.centre[1] for p in parts[1:]) > parts[0].centre[1] + parts[0].half[0] * 0.9  # Handle +Y.


def test_scene_variety():
  rng = np.random.default_rng(0)
  seen, tilted, fovs = set(), 0, []
  for _ in range(40):
    scene = synthetic._sample_scene(rng, (64, 64), (3, 6))
    fovs.append(2 * np.degrees(np.arctan(32 / scene["intrinsics"][0])))
    for obj in scene["objects"]:
      seen.add(obj["category"])
      up = scene["r_cw"] @ obj["rotation"][:, 2]  # Object +Z in the world.
      tilted += up[2] < np.cos(np.radians(5))
  assert len(seen) >= 8 and all(categories.is_known(c) for c in seen)
  assert tilted > 0
  lo, hi = synthetic.FOV_RANGE_DEG
  assert lo - 1e-6 <= min(fovs) and max(fovs) <= hi + 1e-6 and max(fovs) - min(fovs) > 15


def test_every_category_is_one_twelfth_of_the_objects():
  rng = np.random.default_rng(1)
  counts = dict.fromkeys(synthetic.CATEGORIES, 0)
  for _ in range(1500):
    for obj in synthetic._sample_scene(rng, (64, 64), (1, 1))["objects"]:
      counts[obj["category"]] += 1
  total = sum(counts.values())
  # Binomial sd at p = 1/12 over ~1500 draws is ~0.007: 0.03 is > 4 sd.
  assert all(abs(n / total - 1 / 12) < 0.03 for n in counts.values()), counts


def test_fronts_face_the_camera_at_the_stated_rate():
  rng = np.random.default_rng(3)
  within, total = 0, 0
  for _ in range(300):
    scene = synthetic._sample_scene(rng, (64, 64), (3, 6))
    up = scene["r_cw"].T @ np.array([0., 0., 1.])  # World up in the camera frame.
    for obj in scene["objects"]:
      front, to_camera = obj["rotation"][:, 0], -obj["translation"]
      front, to_camera = (v - (v @ up) * up for v in (front, to_camera))  # On the ground.
      cos = front @ to_camera / np.linalg.norm(front) / np.linalg.norm(to_camera)
      within += cos >= np.cos(np.deg2rad(synthetic.FACING_SPREAD_DEG))
      total += 1
  # Facing objects are within the spread (a tilt, 20 % of objects, shifts the
  # heading by a few degrees: only near the edges), uniform ones with p = 2 * spread / 360.
  p_uniform = 2 * synthetic.FACING_SPREAD_DEG / 360
  expected = synthetic.FACING_PROB + (1 - synthetic.FACING_PROB) * p_uniform
  assert abs(within / total - expected) < 0.05, (within, total, expected)


def test_main_colour_has_the_category_hue_at_the_stated_rate():
  rng = np.random.default_rng(2)
  hits, total = 0, 0
  for _ in range(300):
    for obj in synthetic._sample_scene(rng, (64, 64), (3, 6))["objects"]:
      rgb = np.uint8(np.round(obj["palette"][0] * 255))[None, None]
      hue = int(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)[0, 0, 0])
      diff = abs((hue - synthetic.CATEGORY_HUES[obj["category"]] + 90) % 180 - 90)
      hits += diff <= 7  # +-6 jitter, +-1 for the uint8 HSV round trip.
      total += 1
  # A random hue lands within +-7 of the category's with p = 15 / 180.
  expected = synthetic.CATEGORY_HUE_PROB + (1 - synthetic.CATEGORY_HUE_PROB) * 15 / 180
  assert abs(hits / total - expected) < 0.05, (hits, total)


def test_generate_release_is_valid_and_deterministic(tmp_path):
  counts = {"train": 2, "val": 1, "test": 1}
  root = synthetic.generate_release(tmp_path / "a", counts, image_size=(48, 64), seed=5,
                                    nocs_downscale=2)
  report = validation.validate_release(root)
  assert report.ok, report.format()
  assert report.num_frames == 4 and report.convention == "diagonal"
  frames = list(release.read_frames(root, subset="synthetic", split="train"))
  assert frames[0].image_size == (48, 64) and frames[0].nocs_image_downscale == 2
  assert release.read_nocs_raw(root, frames[0]).shape == (24, 32, 4)
  assert (synthetic.images_root(tmp_path / "a") / frames[0].image_name).is_file()
  assert (synthetic.depth_root(tmp_path / "a") / frames[0].image_name).is_file()
  again = synthetic.generate_release(tmp_path / "b", {"train": 1}, image_size=(48, 64), seed=5,
                                     nocs_downscale=2)
  assert (root / "synthetic" / "train" / "000000_nocs.png").read_bytes() == (
      again / "synthetic" / "train" / "000000_nocs.png").read_bytes()


def test_parallel_rendering_writes_the_same_release(tmp_path):
  """num_workers only changes who renders: every file and the metadata are byte-identical."""
  counts = {"train": 3, "val": 2}
  serial = synthetic.generate_release(tmp_path / "serial", counts, image_size=(32, 40), seed=2)
  pooled = synthetic.generate_release(tmp_path / "pooled", counts, image_size=(32, 40), seed=2,
                                      num_workers=2)
  files = lambda base: sorted(p.relative_to(base) for p in base.rglob("*") if p.is_file())
  assert files(tmp_path / "serial") == files(tmp_path / "pooled")
  assert len(files(tmp_path / "serial")) == 5 * 4 + 2  # nocs, instances, image, depth + metadata.
  for rel in files(tmp_path / "serial"):
    assert (tmp_path / "serial" / rel).read_bytes() == (tmp_path / "pooled" / rel).read_bytes(), rel
  assert serial.name == pooled.name == synthetic.RELEASE_DIR


def test_lidar_pattern_hand_computed():
  """Beam el = 0 is the row through the principal point; azimuth steps atan(3 / f)."""
  pattern = synthetic.LidarPattern(line_spacing_px=10.0, point_spacing_px=3.0, dropout=0.0)
  k = (100.0, 100.0, 50.0, 50.0)
  uv = np.stack(np.meshgrid(np.arange(45, 62) + 0.0, np.arange(45, 56) + 0.0), -1).reshape(-1, 2)
  hit = pattern.returns((0.0, 0.0), uv, k, np.random.default_rng(0))
  # Points at u = 50 + 100 tan(m atan(.03)): 50, 53, 56.005, 59.016 (and 47, 43.995 ...).
  want = {(u, 50.0) for u in (47.0, 50.0, 53.0, 56.0, 59.0)}
  assert {tuple(p) for p in uv[hit]} == want
  # Half a step of phase moves the beams to el = +-atan(10 / 100) / 2: v = 50 -+ 4.99.
  hit = pattern.returns((0.5, 0.0), uv, k, np.random.default_rng(0))
  half = 100 * np.tan(np.arctan(0.1) / 2)
  assert set(uv[hit][:, 1]) == {np.round(50 - half), np.round(50 + half)} == {45.0, 55.0}
  # Dropout loses that share of the returns.
  dense = synthetic.LidarPattern(line_spacing_px=1.0, point_spacing_px=1.0, dropout=0.25)
  grid = np.stack(np.meshgrid(np.arange(200.0), np.arange(200.0)), -1).reshape(-1, 2)
  kept = dense.returns((0.3, 0.6), grid, (1000.0, 1000.0, 100.0, 100.0), np.random.default_rng(1))
  assert abs(kept.mean() - 0.75) < 0.02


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


def test_generate_release_makes_only_the_named_splits_sparse(tmp_path):
  root = synthetic.generate_release(tmp_path, {"train": 1, "val": 1}, image_size=(64, 64),
                                    seed=1, lidar_splits=("train",))
  report = validation.validate_release(root)
  assert report.ok, report.format()
  share = {}
  for split in ("train", "val"):
    frame, = release.read_frames(root, subset="synthetic", split=split)
    raw, inst = release.read_nocs_raw(root, frame), release.read_instances(root, frame)
    on = (inst != 0) & (inst != release.UNKNOWN_ID)
    share[split] = (raw[..., 3] > 0)[on].mean()
  assert share["train"] < 0.1 and share["val"] > 0.99, share
  with pytest.raises(ValueError, match="unknown split"):
    synthetic.generate_release(tmp_path / "x", {"train": 1}, lidar_splits=("training",))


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
  with pytest.raises(ValueError, match="symmetric_labels"):
    synthetic.render_frame(np.random.default_rng(0), (32, 32), symmetric_labels="random")


def test_an_unknown_symmetric_labels_mode_is_refused_before_anything_is_written(tmp_path):
  with pytest.raises(ValueError, match="symmetric_labels must be one of"):
    synthetic.render_frame(np.random.default_rng(0), (32, 32), symmetric_labels="turned")
  out = tmp_path / "release"
  with pytest.raises(ValueError, match="symmetric_labels must be one of"):
    synthetic.generate_release(out, {"val": 1}, (32, 32), 0, symmetric_labels="turned")
  assert not out.exists()
