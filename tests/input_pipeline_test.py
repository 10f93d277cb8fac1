"""Tests of nocsformer_jax.input_pipeline on the builder's dummy data (tiny, CPU)."""

import collections
import dataclasses
import importlib.util
import math
import pathlib
import sys

import ml_collections
import numpy as np
import pytest
import tensorflow as tf
import tensorflow_datasets as tfds

from configs import omninocs
from nocsformer_jax import config_checks
from nocsformer_jax import geometry
from nocsformer_jax import input_pipeline as ip
from nocsformer_jax.data import categories
from nocsformer_jax.data import conventions
from nocsformer_jax.tfds.omninocs import omninocs_dataset_builder

import numpy_targets  # tests/helpers: the NumPy reference of the targets.
import point_maps  # tests/helpers: instance maps that are points.

REPO = pathlib.Path(__file__).resolve().parents[1]
DUMMY = REPO / "datasets" / "omninocs" / "dummy_data"


S_ROI = 4  # config.model.roi_size -> S = 8.


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> str:
  """`omninocs/all` prepared from dummy_data: train 6 frames (one without objects), val 2."""
  out = tmp_path_factory.mktemp("tfds")
  builder = omninocs_dataset_builder.Builder(config="all", data_dir=str(out))
  builder.download_and_prepare(
      download_config=tfds.download.DownloadConfig(manual_dir=str(DUMMY)))
  return str(out)


def _config(data_dir: str, **input_overrides) -> ml_collections.ConfigDict:
  config = omninocs.get_config("synthetic")
  config.data.name = "omninocs/all"
  config.data.data_dir = data_dir
  config.batch_size = 2
  config.eval.batch_size = 4
  config.model.roi_size = S_ROI
  config.input.image_size = 64
  config.input.max_instances = 4
  config.input.shuffle_buffer = 8
  for key, value in input_overrides.items():
    config.input[key] = value
  # What the build measures in the dummy release (test_dummy_release_conventions_resolve).
  config.data.map_alignment = "block"
  config.data.nocs_normalization = "diagonal"
  return config


def test_dummy_release_conventions_resolve(data_dir):
  config = _config(data_dir)
  config.data.nocs_normalization = config.data.map_alignment = "auto"
  resolved = ip.with_data_conventions(config)
  # kitti: block-centred maps at downscale 2; synthetic: downscale 1.
  assert (resolved.data.nocs_normalization, resolved.data.map_alignment) == ("diagonal", "block")
  assert resolved.data.subset_conventions == "kitti:diagonal:block,synthetic:diagonal:block"


def _decoded(data_dir: str, split: str = "train") -> dict[bytes, dict]:
  builder = tfds.builder("omninocs/all", data_dir=data_dir)
  return {ex["frame_id"]: ex for ex in tfds.as_numpy(builder.as_dataset(split=split))}


def _raw(data_dir: str, split: str = "train") -> list[dict]:
  builder = tfds.builder("omninocs/all", data_dir=data_dir)
  return list(builder.as_dataset(split=split, decoders=ip.encoded_decoders()))


# -- Targets against a direct per-cell computation ------------------------------


def _direct_cell(nocs_raw, inst, oid, has_mask, d, u, v):
  """One RoI cell, written out by hand (image point (u, v) in full-res pixels)."""
  h, w = inst.shape
  xm, ym = u / d, v / d
  c, r = math.floor(xm), math.floor(ym)
  inside = 0 <= c < w and 0 <= r < h
  label = int(inst[r, c]) if inside else -1
  mask = inside and label == oid
  mask_valid = inside and label != 65535 and has_mask
  nocs_valid = mask and nocs_raw[r, c, 3] != 0
  value = np.zeros(3)
  if nocs_valid:
    num, den = np.zeros(3), 0.0
    for rr in (math.floor(ym - 0.5), math.floor(ym - 0.5) + 1):
      for cc in (math.floor(xm - 0.5), math.floor(xm - 0.5) + 1):
        wgt = (1 - abs(xm - 0.5 - cc)) * (1 - abs(ym - 0.5 - rr))
        if (0 <= cc < w and 0 <= rr < h and inst[rr, cc] == oid and nocs_raw[rr, cc, 3] != 0):
          num += wgt * nocs_raw[rr, cc, :3]
          den += wgt
    value = num / den / 65535.0
  return value, nocs_valid, float(mask), mask_valid


def _tf_targets(params, **args):
  """`compute_targets_tf` run eagerly on NumPy arguments, NumPy out."""
  out = ip.compute_targets_tf(params=params, **{k: tf.constant(v) for k, v in args.items()})
  return {k: v.numpy() for k, v in out.items()}


def test_targets_match_a_direct_computation(data_dir):
  params = ip.Params.from_config(_config(data_dir))
  s = params.roi_output_size
  sx, sy, ox, oy = 1.31, 1.27, 5, 3
  checked = 0
  for name, ex in _decoded(data_dir).items():
    objs = ex["objects"]
    n = len(objs["object_id"])
    out = _tf_targets(
        params, intrinsics=ex["intrinsics"], downscale=ex["nocs_image_downscale"],
        nocs_raw=ex["nocs"], instances=ex["instances"],
        category=[categories.category_id(c.decode()) for c in objs["category"]],
        object_id=objs["object_id"], rotation=objs["rotation"], translation=objs["translation"],
        size=objs["size"], box2d=objs["box2d"], has_mask=objs["has_mask"], scale=(sx, sy),
        offset=(ox, oy), visible=(200, 200))
    fx, fy, cx, cy = ex["intrinsics"].astype(np.float64)
    np.testing.assert_allclose(out["intrinsics"], [fx * sx, fy * sy, cx * sx - ox, cy * sy - oy],
                               rtol=1e-6)
    inst, d = ex["instances"][..., 0], float(ex["nocs_image_downscale"])
    m = int(out["box_valid"].sum())
    assert m == min(n, params.max_instances) and not out["box_valid"][m:].any()
    for k in range(m):
      x1, y1, x2, y2 = objs["box2d"][k].astype(np.float64)
      box = np.clip([sx * x1 - ox, sy * y1 - oy, sx * x2 - ox, sy * y2 - oy], 0, 200)
      np.testing.assert_allclose(out["boxes"][k], box, rtol=1e-5, atol=1e-4)
      tx, ty, tz = objs["translation"][k].astype(np.float64)
      np.testing.assert_allclose(out["centroid_2d"][k], [fx * sx * tx / tz + cx * sx - ox,
                                                         fy * sy * ty / tz + cy * sy - oy],
                                 rtol=1e-5, atol=1e-3)
      np.testing.assert_allclose(
          geometry.allocentric_to_egocentric(out["rotation_allo"][k], objs["translation"][k]),
          objs["rotation"][k], atol=1e-5)
      assert out["object_id"][k] == objs["object_id"][k]
      for i in range(s):
        for j in range(s):
          u = box[0] + (j + 0.5) * (box[2] - box[0]) / s  # Model-input pixels ...
          v = box[1] + (i + 0.5) * (box[3] - box[1]) / s
          value, nv, mask, mv = _direct_cell(ex["nocs"], inst, int(objs["object_id"][k]),
                                             bool(objs["has_mask"][k]), d, (u + ox) / sx,
                                             (v + oy) / sy)  # ... -> image pixels.
          assert out["nocs_valid"][k, i, j] == nv, (name, k, i, j)
          assert out["mask"][k, i, j] == mask and out["mask_valid"][k, i, j] == mv
          np.testing.assert_allclose(out["nocs"][k, i, j], value, atol=2e-6)
          checked += nv
  assert checked > 50  # The comparison saw real NOCS.


def _hand_frame():
  """A 16 x 16 frame, NOCS maps at downscale 2 (8 x 8), one object (id 3).

  Instance map: 3 on map rows 2..5, cols 1..6, except unknown (65535) at map
  pixel (4, 5). NOCS map: constant (0.2, 0.4, 0.6) on the object, valid
  channel 0 (holes) at map pixels (3, 2) and (5, 6); the background carries
  valid NOCS 1.0 that must never leak in. Centre t = (2, 0, 2) (ray (1, 0, 1),
  off-axis), R_ego = Rz(90 deg).
  """
  inst = np.zeros((8, 8), np.uint16)
  inst[2:6, 1:7] = 3
  inst[4, 5] = 65535
  nocs = np.full((8, 8, 4), 65535, np.uint16)
  nocs[2:6, 1:7, :3] = np.round(np.array([0.2, 0.4, 0.6]) * 65535)
  nocs[3, 2, 3] = nocs[5, 6, 3] = 0
  rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
  # Full-res box (2, 4, 14, 12); the image is shown at scale 0.5 (model box (1, 2, 7, 6)).
  return dict(intrinsics=np.array([20.0, 20.0, 8.0, 8.0]), downscale=np.float32(2.0),
              nocs_raw=nocs, instances=inst[..., None], category=np.array([1]),
              object_id=np.array([3]), rotation=rz90[None], translation=np.array([[2.0, 0.0, 2.0]]),
              size=np.ones((1, 3)), box2d=np.array([[2.0, 4.0, 14.0, 12.0]]),
              has_mask=np.array([True]), scale=np.array([0.5, 0.5]),
              offset=np.array([0, 0], np.int32), visible=np.array([8, 8], np.int32))


def test_targets_on_a_hand_built_frame():
  # Pins that unknown pixels are not mask-supervised
  # (mask_valid False) and that NOCS holes (valid channel 0) inside the mask
  # are not NOCS-supervised (nocs_valid False), at exactly the cells whose
  # nearest map pixel is one of those.
  params = ip.Params.from_config(_config("unused"))
  s = params.roi_output_size
  assert s == 8
  args = _hand_frame()
  out = _tf_targets(params, **args)
  # Cell centres (geometry.roi_grid_centers) of the box (2, 4, 14, 12) in image
  # pixels: u_j = 2 + 1.5 (j + .5), v_i = 4 + (i + .5); the nearest map pixel
  # is (floor(v_i / 2), floor(u_j / 2)):
  map_col = np.array([1, 2, 2, 3, 4, 5, 5, 6])
  map_row = np.array([2, 2, 3, 3, 4, 4, 5, 5])
  grid = geometry.roi_grid_centers(np.array([2.0, 4.0, 14.0, 12.0]), s)
  np.testing.assert_array_equal(np.floor(grid[0, :, 0] / 2), map_col)
  np.testing.assert_array_equal(np.floor(grid[:, 0, 1] / 2), map_row)
  unknown = np.zeros((s, s), bool)
  unknown[4:6, 5:7] = True  # Rows i with map row 4, cols j with map col 5.
  hole = np.zeros((s, s), bool)
  hole[2:4, 1:3] = True  # Map pixel (3, 2).
  hole[6:8, 7] = True  # Map pixel (5, 6).
  np.testing.assert_array_equal(out["mask_valid"][0], ~unknown)
  np.testing.assert_array_equal(out["mask"][0], (~unknown).astype(np.float32))
  np.testing.assert_array_equal(out["nocs_valid"][0], ~unknown & ~hole)
  assert not out["mask_valid"][1:].any() and not out["nocs_valid"][1:].any()
  # Valid cells read the object's constant NOCS (renormalised bilinear: no leak
  # of the background's 1.0); the others are 0.
  valid = out["nocs_valid"][0]
  np.testing.assert_allclose(out["nocs"][0][valid],
                             np.broadcast_to([0.2, 0.4, 0.6], (valid.sum(), 3)), atol=1e-5)
  assert not out["nocs"][0][~valid].any()
  # Allocentric rotation by hand (SPEC §2): the ray (1, 0, 1) gives R_ray = Ry(45 deg),
  # and R_ray^T Rz(90) = Ry(-45) Rz(90) = [[0, -h, -h], [1, 0, 0], [0, -h, h]], h = 1/sqrt(2).
  h = 1 / np.sqrt(2)
  np.testing.assert_allclose(out["rotation_allo"][0], [[0, -h, -h], [1, 0, 0], [0, -h, h]],
                             atol=1e-6)
  np.testing.assert_allclose(out["rotation"][0], args["rotation"][0])

def test_point_like_instance_maps_train_nocs_and_no_mask(tmp_path):
  # Instance maps that are LiDAR points: the build gives those objects has_mask False, so
  # their mask is never supervised, while their NOCS on the points stay targets.
  manual = tmp_path / "manual"
  point_maps.lidar_instance_release(manual, {"train": 3}, (64, 80))
  builder = omninocs_dataset_builder.Builder(
      config=omninocs_dataset_builder.OmniNocsConfig(name="lidar_points",
                                                     subsets=("synthetic",)),
      data_dir=str(tmp_path / "data"))
  builder.download_and_prepare(
      download_config=tfds.download.DownloadConfig(manual_dir=str(manual)))
  params = ip.Params.from_config(_config("unused", max_instances=8))
  point_like = nocs_cells = 0
  for ex in tfds.as_numpy(builder.as_dataset(split="train")):
    objs = ex["objects"]
    out = _tf_targets(
        params, intrinsics=ex["intrinsics"], downscale=ex["nocs_image_downscale"],
        nocs_raw=ex["nocs"], instances=ex["instances"],
        category=[categories.category_id(c.decode()) for c in objs["category"]],
        object_id=objs["object_id"], rotation=objs["rotation"], translation=objs["translation"],
        size=objs["size"], box2d=objs["box2d"], has_mask=objs["has_mask"], scale=(0.8, 0.8),
        offset=(0, 0), visible=(64, 51))
    for k in np.nonzero(out["box_valid"])[0]:
      has_mask = objs["has_mask"][list(objs["object_id"]).index(out["object_id"][k])]
      if has_mask:
        continue
      point_like += 1
      assert not out["mask_valid"][k].any()
      np.testing.assert_array_equal(out["nocs_valid"][k], out["mask"][k] > 0)  # On points.
      nocs_cells += int(out["nocs_valid"][k].sum())
  assert point_like >= 5 and nocs_cells > 0


def test_degenerate_boxes_are_dropped_and_truncation_counted(data_dir):
  params = ip.Params.from_config(_config(data_dir, max_instances=1))
  one = dict(category=[3, 4, 5], object_id=[1, 2, 3], rotation=np.tile(np.eye(3), (3, 1, 1)),
             translation=[[0, 0, 2.0], [0, 0, 2.0], [0, 0, -1.0]], size=np.ones((3, 3)),
             box2d=[[10, 10, 11.5, 30], [40, 40, 44, 44], [10, 10, 30, 30]],
             has_mask=[False] * 3)
  frame = dict(intrinsics=[50.0, 50, 32, 32], downscale=1.0,
               nocs_raw=np.zeros((64, 64, 4), np.uint16),
               instances=np.zeros((64, 64, 1), np.uint16), scale=(0.5, 0.5),
               offset=(0, 0), visible=(32, 32))
  # At scale 0.5 box 0 is 0.75 px wide (< MIN_BOX_SIZE, 1 px): dropped; box 2 is behind
  # the camera.
  assert ip.MIN_BOX_SIZE == 1.0
  out = _tf_targets(params, **frame, **one)
  assert out["num_dropped"] == 2 and out["num_truncated"] == 0
  assert out["box_valid"].tolist() == [True] and out["object_id"][0] == 2
  assert not out["mask_valid"].any()  # has_mask False: never supervise the mask.
  # Two valid objects and max_instances = 1: one truncated.
  one["box2d"][0] = [10, 10, 20, 30]
  one["translation"][2] = [0, 0, 3.0]
  out = _tf_targets(params, **frame, **one)
  assert out["num_dropped"] == 0 and out["num_truncated"] == 2


# -- Augmentation keeps the geometry exact --------------------------------------


def _ramp_png(h: int, w: int) -> tf.Tensor:
  """R = column ramp, G = row ramp (linear, so resampling preserves it)."""
  u = (np.arange(w) + 0.5) / w
  v = (np.arange(h) + 0.5) / h
  image = np.zeros((h, w, 3), np.uint8)
  image[..., 0] = np.round(255 * u)[None, :]
  image[..., 1] = np.round(255 * v)[:, None]
  return tf.io.encode_png(image)


def test_scale_augmentation_keeps_boxes_centres_and_intrinsics_exact(data_dir):
  params = ip.Params.from_config(_config(data_dir, scale_range=(0.5, 1.5)))
  decoded = _decoded(data_dir)
  seen_crop = seen_shrink = 0
  for raw in _raw(data_dir):
    ex = decoded[raw["frame_id"].numpy()]
    h, w = ex["image"].shape[:2]
    k0 = ex["intrinsics"].astype(np.float64)
    raw = dict(raw, image=_ramp_png(h, w))
    for index in range(4):
      out = tfds.as_numpy(ip.prepare_example(tf.constant(index, tf.int64), raw, params, True))
      k = out["intrinsics"].astype(np.float64)
      sx, sy = k[0] / k0[0], k[1] / k0[1]
      ox, oy = sx * k0[2] - k[2], sy * k0[3] - k[3]
      assert 0.5 * 64 / w - 1e-3 < sx < 1.5 * 64 / w + 0.05
      np.testing.assert_allclose([ox, oy], np.round([ox, oy]), atol=1e-3)  # Integer crop.
      seen_crop += (ox > 0.5) or (oy > 0.5)
      seen_shrink += sx * w < 64
      # The image moved exactly as the intrinsics say: model pixel centre (j+.5, i+.5)
      # shows the source point ((j+.5+ox)/sx, (i+.5+oy)/sy) (interior, away from borders).
      vw, vh = min(round(sx * w - ox), 64), min(round(sy * h - oy), 64)
      jj, ii = np.meshgrid(np.arange(2, vw - 2), np.arange(2, vh - 2))
      u_src = (jj + 0.5 + ox) / sx
      v_src = (ii + 0.5 + oy) / sy
      ok = (u_src > 2) & (u_src < w - 2) & (v_src > 2) & (v_src < h - 2)
      np.testing.assert_allclose(out["image"][ii, jj, 0][ok], (u_src / w)[ok], atol=3 / 255)
      np.testing.assert_allclose(out["image"][ii, jj, 1][ok], (v_src / h)[ok], atol=3 / 255)
      assert not out["image"][vh:].any() and not out["image"][:, vw:].any()  # Zero padding.
      # GT 3D points reproject to the same (transformed) pixels.
      objs = ex["objects"]
      for kk in np.flatnonzero(out["box_valid"]):
        t = out["translation"][kk].astype(np.float64)
        before = geometry.project(t[None], k0)[0]
        after = geometry.project(t[None], k)[0]
        np.testing.assert_allclose(after, before * [sx, sy] - [ox, oy], atol=1e-3)
        np.testing.assert_allclose(out["centroid_2d"][kk], after, atol=1e-3)
        x1, y1, x2, y2 = out["boxes"][kk]
        orig = objs["box2d"][list(objs["object_id"]).index(out["object_id"][kk])]
        centre_in_view = 0 <= after[0] <= vw and 0 <= after[1] <= vh
        if centre_in_view and orig[0] <= before[0] <= orig[2] and orig[1] <= before[1] <= orig[3]:
          assert x1 - 1e-3 <= after[0] <= x2 + 1e-3 and y1 - 1e-3 <= after[1] <= y2 + 1e-3
        # NOCS targets lift (with the GT pose) to points that project into their cells.
        valid = out["nocs_valid"][kk]
        if valid.any():
          pts = geometry.camera_from_nocs(out["nocs"][kk][valid].astype(np.float64),
                                          out["rotation"][kk], t, out["size"][kk])
          uv = geometry.project(pts, k)
          cells = geometry.roi_grid_centers(out["boxes"][kk].astype(np.float64),
                                            params.roi_output_size)[valid]
          px = float(ex["nocs_image_downscale"]) * max(sx, sy)  # One map pixel, model px.
          assert np.max(np.abs(uv - cells)) < 1.5 * px + 0.5
  assert seen_crop and seen_shrink  # Both regimes exercised.


def test_frame_without_objects_flows_through(data_dir):
  params = ip.Params.from_config(_config(data_dir))
  raw = {r["frame_id"].numpy(): r for r in _raw(data_dir)}[b"kitti/train/000001"]
  for train in (True, False):
    out = tfds.as_numpy(ip.prepare_example(tf.constant(3, tf.int64), raw, params, train))
    assert not out["box_valid"].any() and out["num_dropped"] == 0
    assert out["image"].shape == (64, 64, 3) and out["image"].max() > 0
    assert out["nocs"].shape == (4, 8, 8, 3) and out["image_valid"]


# -- Iterators -----------------------------------------------------------------


def test_resume_gives_the_same_next_batch(data_dir):
  config = _config(data_dir)
  it = ip.create_train_iterator(config)
  seen = [next(it) for _ in range(4)]  # 8 examples: crosses the 6-example epoch.
  state = it.get_state()
  assert state == {"examples": 8}
  expected = next(it)
  resumed = ip.create_train_iterator(config)
  resumed.set_state(state)
  got = next(resumed)
  for key in expected:
    np.testing.assert_array_equal(got[key], expected[key], err_msg=key)
  fresh = ip.create_train_iterator(config)  # Same stream from scratch.
  np.testing.assert_array_equal(next(fresh)["image"], seen[0]["image"])
  names = np.concatenate([b["frame_id"] for b in seen[:3]])
  assert sorted(names) == sorted(_decoded(data_dir))  # First epoch = every frame once.
  assert {"dropped_objects", "truncated_objects"} <= set(it.stats)


def test_datasets_run_deterministic_without_the_autotuner(data_dir):
  # Without the autotuner, deleting an iterator does not wait for its thread's period.
  raw = tfds.builder("omninocs/all", data_dir=data_dir).as_dataset(
      split="train", decoders=ip.encoded_decoders())
  params = ip.Params.from_config(_config(data_dir))
  for ds in (ip.train_dataset(raw, 6, params, 2), ip.eval_dataset(raw, 6, 6, params, 2)[0]):
    assert ds.options().autotune.enabled is False and ds.options().deterministic


def _objects_per_epoch(config, epochs):
  """{frame_id: [set of object ids trained on in epoch e, ...]} over `epochs` epochs."""
  it = ip.create_train_iterator(config)
  per_epoch = 6 // config.batch_size  # The dummy train split holds 6 frames.
  seen = collections.defaultdict(list)
  for _ in range(epochs):
    epoch = collections.defaultdict(set)
    for _ in range(per_epoch):
      batch = next(it)
      for name, ids, valid in zip(batch["frame_id"], batch["object_id"], batch["box_valid"]):
        epoch[name] |= set(ids[valid].tolist())
    for name, ids in epoch.items():
      seen[name].append(ids)
  return seen


def test_crowded_frames_train_on_every_object_over_epochs(data_dir):
  # Dummy frames hold up to 4 objects; at max_instances = 1 each is up to 4x over
  # the cap (a dense Hypersim or Waymo frame at 16). No scale/crop so the usable
  # set is the same every epoch.
  def config(max_instances):
    return _config(data_dir, max_instances=max_instances, scale_range=(1.0, 1.0))
  usable = {name: epochs[0] for name, epochs in _objects_per_epoch(config(8), 1).items()}
  decoded = _decoded(data_dir)
  most = max(len(ex["objects"]["object_id"]) for ex in decoded.values())
  assert max(len(ids) for ids in usable.values()) >= 3
  capped = _objects_per_epoch(config(1), most)  # ceil(N / max_instances) epochs.
  for name, ids in usable.items():
    if not ids:
      continue
    epochs = capped[name]
    assert all(len(e) == 1 for e in epochs), (name, epochs)  # One object per epoch ...
    assert set().union(*epochs) == ids, (name, epochs, ids)  # ... and every one of them.
    if len(ids) == len(decoded[name]["objects"]["object_id"]):  # All usable: a new one each time.
      assert len(set(map(frozenset, epochs[:len(ids)]))) == len(ids), (name, epochs)
  # A pure function of (seed, frame, epoch): the same stream again, and after a resume.
  assert _objects_per_epoch(config(1), most) == capped
  it = ip.create_train_iterator(config(1))
  for _ in range(4):
    next(it)
  resumed = ip.create_train_iterator(config(1))
  resumed.set_state(it.get_state())
  np.testing.assert_array_equal(next(resumed)["object_id"], next(it)["object_id"])


def test_selection_keys_cycle_through_a_fixed_order():
  params = ip.Params.from_config(_config("unused", max_instances=2))
  keys = [ip.selection_keys(tf.constant(b"kitti/train/7"), tf.constant(5), e, params).numpy()
          for e in range(3)]
  # The same order, read from positions 0, 2, 4 (mod 5): the two chosen objects move on.
  chosen = [set(np.argsort(k, kind="stable")[:2].tolist()) for k in keys]
  assert set().union(*chosen) == set(range(5))
  np.testing.assert_array_equal((keys[1] - keys[0]) % 5, np.full(5, 3.0))  # Shifted by -2.
  other = ip.selection_keys(tf.constant(b"kitti/train/8"), tf.constant(5), 0, params).numpy()
  assert sorted(other.tolist()) == sorted(keys[0].tolist()) == [0, 1, 2, 3, 4]
  assert ip.selection_keys(tf.constant(b"x"), tf.constant(0), 3, params).numpy().shape == (0,)


def test_eval_batches_are_padded_and_equal_across_processes(data_dir):
  config = _config(data_dir)
  # 6 train frames over 4 processes: 2, 2, 1, 1 examples; local batch 1 -> 2 steps each.
  names, steps = [], set()
  for pi in range(4):
    it = ip.create_eval_iterator(config, split="train", process_index=pi, process_count=4)
    batches = list(it)
    assert len(batches) == it.num_steps
    steps.add(it.num_steps)
    valid = np.concatenate([b["image_valid"] for b in batches])
    assert valid.tolist() == ([True, True] if pi < 2 else [True, False])
    for b in batches:
      assert b["image"].shape == (1, 64, 64, 3)
      pad = ~b["image_valid"]
      assert not b["image"][pad].any() and not b["box_valid"][pad].any()
      assert (b["frame_id"][pad] == b"").all()
      names.extend(b["frame_id"][b["image_valid"]])
  assert steps == {2}
  assert sorted(names) == sorted(_decoded(data_dir))
  # Raw examples read with eval_read_config come in eval-batch order (eval_loop relies on it).
  builder = tfds.builder("omninocs/all", data_dir=data_dir)
  for pi in range(4):
    split, _, _ = ip.process_split(builder, "train", pi, 4)
    raw = builder.as_dataset(split=split, shuffle_files=False,
                             read_config=ip.eval_read_config(config.seed))
    want = [ex["frame_id"] for ex in tfds.as_numpy(raw)]
    got = [n for b in ip.create_eval_iterator(config, split="train", process_index=pi,
                                              process_count=4)
           for n, v in zip(b["frame_id"], b["image_valid"]) if v]
    assert got == want
  # Deterministic order, no augmentation.
  a = list(ip.create_eval_iterator(config, split="val"))
  b = list(ip.create_eval_iterator(config, split="val"))
  assert len(a) == 1 and a[0]["image_valid"].tolist() == [True, True, False, False]
  np.testing.assert_array_equal(a[0]["image"], b[0]["image"])
  np.testing.assert_allclose(a[0]["intrinsics"][:2, :2],
                             np.stack([e["intrinsics"][:2] for e in
                                       [_decoded(data_dir, "val")[n] for n in a[0]["frame_id"][:2]]])
                             * 64 / 64, rtol=1e-6)


def test_tf_targets_agree_with_the_numpy_reference(data_dir):
  params = ip.Params.from_config(_config(data_dir, max_instances=2))
  for ex in _decoded(data_dir).values():
    objs = ex["objects"]
    args = dict(intrinsics=ex["intrinsics"], downscale=ex["nocs_image_downscale"],
                nocs_raw=ex["nocs"], instances=ex["instances"],
                category=[categories.category_id(c.decode()) for c in objs["category"]],
                object_id=objs["object_id"], rotation=objs["rotation"],
                translation=objs["translation"], size=objs["size"], box2d=objs["box2d"],
                has_mask=objs["has_mask"], scale=np.array([0.83, 0.79]),
                offset=np.array([2, 0], np.int32), visible=np.array([40, 30], np.int32))
    # The run's conventions, and a subset of other conventions (NOCS converted to the run's).
    listed = dataclasses.replace(params, subset_conventions=(
        (ex["subset"].decode(), "per_axis", "subsample"), ("other", "diagonal", "block")))
    for run, subset, data in ((params, None, {}),
                              (listed, ex["subset"], {"data_normalization": "per_axis",
                                                      "data_alignment": "subsample"})):
      want = numpy_targets.compute_targets(params=run, **args, **data)
      got = ip.compute_targets_tf(params=run, subset=subset,
                                  **{k: tf.constant(v) for k, v in args.items()})
      assert set(got) == set(want)
      for key, value in want.items():
        if value.dtype == bool or np.issubdtype(value.dtype, np.integer):
          np.testing.assert_array_equal(got[key].numpy(), value, err_msg=key)
        else:
          np.testing.assert_allclose(got[key].numpy(), value, atol=1e-5, err_msg=key)


def test_eval_holds_every_box_of_the_largest_frame(data_dir):
  builder = tfds.builder("omninocs/all", data_dir=data_dir)
  largest = max(len(ex["objects"]["object_id"]) for ex in _decoded(data_dir).values())
  assert ip.max_objects_per_frame(builder, "train") == largest  # The build's record.
  # A dataset built before the record (or with Beam): counted over the split.
  dict.pop(builder.info.metadata, conventions.MAX_OBJECTS_METADATA_KEY)
  assert ip.max_objects_per_frame(builder, "train") == largest
  config = _config(data_dir, max_instances=1)
  assert ip.eval_max_instances(config, builder, "train") == largest > 1
  config.input.max_instances = largest + 3  # Never fewer slots than training compiled.
  assert ip.eval_max_instances(config, builder, "train") == largest + 3
  config.eval.max_instances = 2  # Explicit: that many (the rest counted as truncated).
  assert ip.eval_max_instances(config, builder, "train") == 2
  batch = next(ip.create_eval_iterator(config, split="train"))
  assert batch["boxes"].shape[1] == 2


def test_an_absent_dataset_is_built_by_the_builder_installed_with_the_package(tmp_path):
  # Found where this package is installed: no checkout needed (tests/packaging_test.py).
  spec = importlib.util.find_spec(ip.BUILDER_MODULE)
  assert pathlib.Path(spec.origin).parent.parent.parent == pathlib.Path(ip.__file__).parent.parent
  command = ip.build_command("omninocs", "kitti", "/d", "/m")
  assert command[:4] == [sys.executable, "-m", "tensorflow_datasets.scripts.cli.main", "build"]
  assert command[4:] == ["omninocs", f"--imports={ip.BUILDER_MODULE}", "--data_dir=/d",
                         "--config=kitti", "--manual_dir=/m"]
  # Not to be built: the error names the command a user runs, anywhere.
  config = ml_collections.ConfigDict({"data": {
      "name": "omninocs/kitti", "data_dir": str(tmp_path), "build_if_missing": False,
      "manual_dir": None}})
  with pytest.raises(config_checks.SetupError, match="run `tfds build omninocs "
                     rf"--imports={ip.BUILDER_MODULE} --data_dir={tmp_path} --config=kitti "
                     r"--manual_dir=MANUAL`"):
    ip.ensure_dataset(config)
  config.data.name = "omninocs/synthetic"
  with pytest.raises(config_checks.SetupError, match=r"--config=synthetic`"):
    ip.ensure_dataset(config)


def test_category_ids_of_stored_names():
  names = tf.constant(["car", "traffic cone", "space ship", "shoe", ""])
  expected = [categories.category_id(n) for n in ("car", "traffic cone", "space ship", "shoe")]
  from nocsformer_jax.input_pipeline import targets  # pylint: disable=g-import-not-at-top
  got = targets.category_ids(names).numpy().tolist()
  assert got[:4] == expected and got[2] == got[4] == categories.OTHER_ID
