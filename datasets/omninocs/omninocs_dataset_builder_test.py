"""Tests of the OmniNOCS TFDS builder (`nocsformer_jax.tfds.omninocs`) and of this TFDS
folder's entry; `dummy_data/` (see make_dummy_data.py) is the manual_dir.

Run: `pytest datasets/omninocs -x -q`.
"""

import collections
import dataclasses
import json
import logging
import os
import pathlib
import shutil
import subprocess
import sys

import cv2
from etils import epath
import numpy as np
import pytest
import tensorflow_datasets as tfds

from nocsformer_jax.data import categories
from nocsformer_jax.data import conventions
from nocsformer_jax.data import release
from nocsformer_jax.data import synthetic
from nocsformer_jax.data import validation
from nocsformer_jax.data import worker_pool
from nocsformer_jax.tfds.omninocs import omninocs_dataset_builder as ob

from . import make_dummy_data
from . import omninocs_dataset_builder as folder_entry

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "tests" / "helpers"))
import point_maps  # pylint: disable=g-import-not-at-top,wrong-import-position

HERE = pathlib.Path(__file__).resolve().parent
DUMMY = HERE / "dummy_data"
REPO = HERE.parent.parent
TFDS_CLI = pathlib.Path(sys.executable).with_name("tfds")


# `tfds.testing` imports `dill` (the `test` extra installs it).
class OmniNocsAllTest(tfds.testing.DatasetBuilderTestCase):
  """Config `all`: both dummy subsets; the bad kitti frame is skipped."""
  DATASET_CLASS = ob.Builder
  BUILDER_CONFIG_NAMES_TO_TEST = ["all"]
  SPLITS = make_dummy_data.EXPECTED["all"]
  EXAMPLE_DIR = str(DUMMY)


class OmniNocsKittiTest(tfds.testing.DatasetBuilderTestCase):
  """A per-subset config reads only its subset."""
  DATASET_CLASS = ob.Builder
  BUILDER_CONFIG_NAMES_TO_TEST = ["kitti"]
  SPLITS = make_dummy_data.EXPECTED["kitti"]
  EXAMPLE_DIR = str(DUMMY)


def test_the_folder_entry_is_the_packaged_builder():
  # What `tfds build datasets/omninocs` loads: the module's one builder, named `omninocs`.
  with tfds.core.utils.add_sys_path(REPO / "datasets"):
    loaded = tfds.core.community.builder_cls_from_module("omninocs.omninocs_dataset_builder")
  for cls in (loaded, folder_entry.Builder):
    assert issubclass(cls, ob.Builder) and cls.name == ob.Builder.name == "omninocs"
    # Metadata (citation, description) and code path are the package's, not this folder's.
    assert cls.get_metadata().description is None
    assert "krishnan2024omninocs" in cls.get_metadata().citation
    assert cls.code_path == epath.Path(ob.__file__)
  assert tfds.builder_cls("omninocs") is ob.Builder  # The registered one.


def _prepare(config, data_dir, manual_dir=DUMMY):
  builder = ob.Builder(config=config, data_dir=str(data_dir))
  builder.download_and_prepare(
      download_config=tfds.download.DownloadConfig(manual_dir=str(manual_dir)))
  return builder


def test_configs_cover_every_subset():
  names = {c.name for c in ob.Builder.BUILDER_CONFIGS}
  assert names == set(release.SUBSETS) | {"all", "all_but_nocsreal275", "synthetic_sparse"}
  assert ob.Builder.builder_configs["all_but_nocsreal275"].exclude_subsets == ("NOCSreal275",)
  synthetic = ob.Builder.builder_configs["synthetic"]
  assert synthetic.synthetic and not ob.Builder.builder_configs["kitti"].synthetic
  sparse = ob.Builder.builder_configs["synthetic_sparse"]
  assert sparse.synthetic and sparse.synthetic_lidar_splits == ("train",)
  assert synthetic.synthetic_lidar_splits == ()
  with pytest.raises(ValueError, match="synthetic_lidar_splits"):
    ob.OmniNocsConfig(name="x", synthetic=True, synthetic_lidar_splits=("training",))
  assert ob.Builder.builder_configs["kitti"].subsets == ("kitti",)


# The generator's floats (trigonometry, BLAS products, libm) differ in their
# last bits between CPUs (OpenBLAS and NumPy pick other kernels on AVX2 and on
# AVX-512), so regenerated dummy data is compared by what the files mean, not
# by their bytes: metadata floats to 1e-9 relative (the work is a few dozen
# float64 operations deep, ~1e-14), quantised map values to one step (a value
# within a last bit of a rounding boundary may round either way), labels
# exactly (a flip needs a pixel ray within ~1e-15 of a box edge).
_METADATA_RTOL = 1e-9
_METADATA_ATOL = 1e-12


def _assert_same_json(ours, committed, where):
  assert type(ours) is type(committed), f"{where}: {type(ours)} vs {type(committed)}"
  if isinstance(ours, dict):
    assert ours.keys() == committed.keys(), where
    for key in ours:
      _assert_same_json(ours[key], committed[key], f"{where}.{key}")
  elif isinstance(ours, list):
    assert len(ours) == len(committed), where
    for i, (a, b) in enumerate(zip(ours, committed)):
      _assert_same_json(a, b, f"{where}[{i}]")
  elif isinstance(ours, float):
    assert abs(ours - committed) <= _METADATA_ATOL + _METADATA_RTOL * abs(committed), (
        f"{where}: {ours!r} vs committed {committed!r}")
  else:
    assert ours == committed, f"{where}: {ours!r} vs committed {committed!r}"


def _assert_same_png(ours_path, committed_path, rel):
  ours = cv2.imread(str(ours_path), cv2.IMREAD_UNCHANGED)
  committed = cv2.imread(str(committed_path), cv2.IMREAD_UNCHANGED)
  assert ours is not None and committed is not None, rel
  assert ours.dtype == committed.dtype and ours.shape == committed.shape, rel
  name = str(rel)
  if name.endswith(release.INSTANCES_SUFFIX):
    np.testing.assert_array_equal(ours, committed, err_msg=name)
    return
  ours, committed = ours.astype(np.int64), committed.astype(np.int64)
  if name.endswith(release.NOCS_SUFFIX):
    # cv2 order B, G, R, A = file Z, Y, X, valid: the valid channel exactly
    # (the writer zeroes X, Y, Z where it is 0).
    np.testing.assert_array_equal(ours[..., 3], committed[..., 3], err_msg=name)
  assert np.abs(ours - committed).max() <= 1, f"{name}: values differ by more than one step"


def test_dummy_data_is_what_the_writer_writes(tmp_path):
  out = make_dummy_data.write_dummy_data(tmp_path / "dummy")
  ours = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
  committed = sorted(p.relative_to(DUMMY) for p in DUMMY.rglob("*") if p.is_file())
  assert ours == committed
  for rel in ours:
    if rel.suffix == ".json":
      _assert_same_json(json.loads((out / rel).read_text()),
                        json.loads((DUMMY / rel).read_text()), str(rel))
    else:
      assert rel.suffix == ".png", rel
      _assert_same_png(out / rel, DUMMY / rel, rel)


def test_dummy_data_comparison_catches_real_changes(tmp_path):
  # The tolerances above must still see a stale copy: a moved object, a
  # NOCS value two steps off, a relabelled pixel.
  meta = DUMMY / "omninocs" / "kitti_train_metadata.json"
  entries = json.loads(meta.read_text())
  moved = json.loads(meta.read_text())
  first = next(e for e in moved if e["objects"])
  first["objects"][0]["translation"][0] += 1e-6
  with pytest.raises(AssertionError, match="translation"):
    _assert_same_json(moved, entries, "kitti")
  _assert_same_json(json.loads(json.dumps(entries)), entries, "kitti")
  rel = pathlib.Path("omninocs/kitti/train/000000_nocs.png")
  raw = cv2.imread(str(DUMMY / rel), cv2.IMREAD_UNCHANGED)
  valid = np.argwhere((raw[..., 3] > 0) & (raw[..., 0] > 2) & (raw[..., 0] < 65533))[0]
  for delta, fails in ((1, False), (2, True)):
    changed = raw.copy()
    changed[valid[0], valid[1], 0] += delta
    cv2.imwrite(str(tmp_path / "nocs.png"), changed)
    if fails:
      with pytest.raises(AssertionError, match="more than one step"):
        _assert_same_png(tmp_path / "nocs.png", DUMMY / rel, rel)
    else:
      _assert_same_png(tmp_path / "nocs.png", DUMMY / rel, rel)
  rel = pathlib.Path("omninocs/kitti/train/000000_instances.png")
  labels = cv2.imread(str(DUMMY / rel), cv2.IMREAD_UNCHANGED)
  labels[0, 0] += 1
  cv2.imwrite(str(tmp_path / "instances.png"), labels)
  with pytest.raises(AssertionError):
    _assert_same_png(tmp_path / "instances.png", DUMMY / rel, rel)


def test_examples_match_the_release(tmp_path):
  builder = _prepare("kitti", tmp_path)
  examples = {ex["frame_id"].decode(): ex
              for ex in tfds.as_numpy(builder.as_dataset(split="train"))}
  root = DUMMY / "omninocs"
  frames = {f.omninocs_name: f for f in release.read_frames(root, "kitti", "train")}
  assert set(examples) == set(frames) - {make_dummy_data.BAD_FRAME}
  for name, ex in examples.items():
    frame = frames[name]
    np.testing.assert_array_equal(ex["nocs"], release.read_nocs_raw(root, frame))
    inst = release.read_instances(root, frame)
    np.testing.assert_array_equal(ex["instances"][..., 0], inst)
    np.testing.assert_allclose(ex["intrinsics"], frame.intrinsics, rtol=1e-6)
    assert ex["image"].shape == frame.image_size + (3,)
    assert ex["nocs_image_downscale"] == frame.nocs_image_downscale
    assert len(ex["objects"]["object_id"]) == len(frame.objects)
    d = frame.nocs_image_downscale
    for k, obj in enumerate(frame.objects):
      objs = ex["objects"]
      assert objs["object_id"][k] == obj.object_id
      assert objs["category"][k].decode() == categories.category_name(obj.category)
      np.testing.assert_allclose(objs["rotation"][k], obj.rotation, atol=1e-6)
      rows, cols = np.nonzero(inst == obj.object_id)
      assert objs["has_mask"][k] == (rows.size > 0)  # Dense masks: none is point-like.
      if rows.size:  # Map pixel (i, j) covers image [d j, d (j + 1)).
        expected = [d * cols.min(), d * rows.min(), d * (cols.max() + 1), d * (rows.max() + 1)]
        np.testing.assert_allclose(objs["box2d"][k], expected)
  assert any(len(ex["objects"]["object_id"]) == 0 for ex in examples.values())


def test_objects_without_mask_pixels_are_kept_and_counted(tmp_path, caplog):
  manual = tmp_path / "manual"
  shutil.copytree(DUMMY, manual)
  meta = manual / "omninocs" / "kitti_train_metadata.json"
  entries = json.loads(meta.read_text())
  first = next(e for e in entries if e["objects"])
  hidden = dict(first["objects"][0], object_id=4321)  # No pixel of the map carries this id.
  first["objects"].append(hidden)
  meta.write_text(json.dumps(entries))
  with caplog.at_level(logging.WARNING, logger=ob._LOG.name):  # pylint: disable=protected-access
    builder = _prepare("kitti", tmp_path / "data", manual_dir=manual)
  examples = {ex["frame_id"].decode(): ex for ex in tfds.as_numpy(builder.as_dataset("train"))}
  objs = examples[first["omninocs_name"]]["objects"]
  k = list(objs["object_id"]).index(4321)
  assert not objs["has_mask"][k]
  assert np.all(np.isfinite(objs["box2d"][k])) and objs["box2d"][k][2] > objs["box2d"][k][0]
  unmasked = sum(int((~ex["objects"]["has_mask"]).sum()) for ex in examples.values())
  total = sum(len(ex["objects"]["object_id"]) for ex in examples.values())
  warnings = [r.getMessage() for r in caplog.records if "no pixels" in r.getMessage()]
  assert len(warnings) == 1, warnings
  assert f"{unmasked} of {total} object(s) have no mask" in warnings[0]
  assert f"{unmasked} with no pixels in their instance map, 0 point-like" in warnings[0]
  assert f"{first['omninocs_name']}#4321 (absent)" in warnings[0]
  record = builder.info.metadata[conventions.MASKS_METADATA_KEY]
  assert record["subsets"]["kitti"]["absent"] == unmasked == 1
  assert record["subsets"]["kitti"]["example_objects"] == {
      "absent": [f"{first['omninocs_name']}#4321"]}


def test_lidar_point_instance_maps_get_no_mask_and_are_recorded(tmp_path, caplog):
  # Instance maps that are the projected LiDAR points (what a LiDAR importer writes): no
  # mask, the projected 3D box, counted in the records.
  manual = tmp_path / "manual"
  root = point_maps.lidar_instance_release(manual, {"train": 4, "val": 2}, (64, 80))
  with caplog.at_level(logging.INFO, logger=ob._LOG.name):  # pylint: disable=protected-access
    builder = _prepare(ob.OmniNocsConfig(name="lidar_points", subsets=("synthetic",)),
                       tmp_path / "data", manual_dir=manual)
  kinds = collections.Counter()
  for split in ("train", "val"):
    frames = {f.omninocs_name: f for f in release.read_frames(root, "synthetic", split)}
    for ex in tfds.as_numpy(builder.as_dataset(split=split)):
      frame, objs = frames[ex["frame_id"].decode()], ex["objects"]
      inst = ex["instances"][..., 0]
      for k, obj in enumerate(frame.objects):
        fill = validation.object_mask_fill(inst == obj.object_id, obj, frame.intrinsics, 1.0)
        kinds[fill.kind] += 1
        assert objs["has_mask"][k] == fill.has_mask
        if not fill.has_mask:
          np.testing.assert_allclose(objs["box2d"][k], validation.projected_box(
              obj.rotation, obj.translation, obj.size, frame.intrinsics, (64, 80)), rtol=1e-6)
  with_pixels = kinds["point_like"] + kinds["mask"]
  assert kinds["point_like"] >= 0.9 * with_pixels and kinds["point_like"] > 10, kinds
  reread = tfds.builder("omninocs/lidar_points", data_dir=str(tmp_path / "data"))
  record = dict(reread.info.metadata.items())[conventions.MASKS_METADATA_KEY]
  subset = record["subsets"]["synthetic"]
  assert (subset["point_like"], subset["with_mask"], subset["absent"]) == (
      kinds["point_like"], kinds["mask"], kinds["absent"])
  assert subset["objects"] == record["objects"] == sum(kinds.values())
  assert subset["median_fill"] < 0.05  # Dense synthetic objects: ~0.5.
  assert len(subset["example_objects"]["point_like"]) == 5
  messages = [r.getMessage() for r in caplog.records]
  assert any("instance masks measured per subset" in m and
             f"{kinds['point_like']} point-like" in m for m in messages), messages
  assert any("point-like:" in m and "(point_like)" in m for m in messages), messages


def test_dense_synthetic_masks_are_all_kept_and_recorded(tmp_path):
  config = ob.OmniNocsConfig(name="synthetic_masks", synthetic=True,
                             synthetic_frames={"train": 6, "val": 2})
  builder = ob.Builder(config=config, data_dir=str(tmp_path))
  builder.download_and_prepare()
  objects = 0
  for split in ("train", "val"):
    for ex in tfds.as_numpy(builder.as_dataset(split=split)):
      assert ex["objects"]["has_mask"].all()
      objects += len(ex["objects"]["has_mask"])
  record = builder.info.metadata[conventions.MASKS_METADATA_KEY]
  assert record["subsets"]["synthetic"]["with_mask"] == record["with_mask"] == objects > 10
  assert record["point_like"] == record["absent"] == 0
  assert 0.3 < record["subsets"]["synthetic"]["median_fill"] < 0.8


def test_validate_release_with_images_names_the_frames_the_build_skips():
  # The validator reads images as the build does (`data.images`), so it flags
  # exactly the frame the build skips, before a build is started.
  report = validation.validate_release(DUMMY / "omninocs", images_root=DUMMY / "images")
  assert report.bad_frames == {make_dummy_data.BAD_FRAME}, report.format()
  assert "missing" in str(report.problems[0])
  assert report.num_images_checked == report.num_frames


@pytest.mark.parametrize("parallel_min_frames", [ob.PARALLEL_MIN_FRAMES, 0])
def test_strict_makes_a_bad_frame_fatal(tmp_path, monkeypatch, parallel_min_frames):
  monkeypatch.setattr(worker_pool, "default_num_workers", lambda: 2)
  config = ob.OmniNocsConfig(name="kitti_strict", subsets=("kitti",), strict=True,
                             parallel_min_frames=parallel_min_frames)
  with pytest.raises(ob.BadFrame, match="bad_missing_image.*missing"):
    _prepare(config, tmp_path)


def test_frames_read_on_worker_processes_give_the_same_dataset(tmp_path, monkeypatch, caplog):
  # Every subset and split of the dummy release, its bad frame included.
  monkeypatch.setattr(worker_pool, "default_num_workers", lambda: 2)
  serial = _prepare(ob.OmniNocsConfig(name="all_serial", parallel_min_frames=10**9),
                    tmp_path / "serial")
  with caplog.at_level(logging.INFO, logger=ob._LOG.name):  # pylint: disable=protected-access
    parallel = _prepare(ob.OmniNocsConfig(name="all_parallel", parallel_min_frames=0),
                        tmp_path / "parallel")
  messages = [r.getMessage() for r in caplog.records]
  assert any("frames on 2 processes" in m for m in messages), messages
  assert any(make_dummy_data.BAD_FRAME in m and "skipping" in m for m in messages), messages
  assert set(parallel.info.splits) == set(serial.info.splits)
  for split in serial.info.splits:
    def examples(builder):
      return {ex["frame_id"]: ex for ex in tfds.as_numpy(builder.as_dataset(split=split))}
    got, expected = examples(parallel), examples(serial)
    assert set(got) == set(expected) and got
    for frame_id, ex in expected.items():
      for key in ("nocs", "instances", "image", "intrinsics"):
        np.testing.assert_array_equal(got[frame_id][key], ex[key], err_msg=f"{frame_id} {key}")
      for key, value in ex["objects"].items():
        np.testing.assert_array_equal(got[frame_id]["objects"][key], value, err_msg=key)
  keys = (conventions.METADATA_KEY, conventions.ALIGNMENT_METADATA_KEY,
          conventions.MAX_OBJECTS_METADATA_KEY, conventions.MASKS_METADATA_KEY)
  assert ({k: parallel.info.metadata[k] for k in keys}
          == {k: serial.info.metadata[k] for k in keys})


def test_missing_manual_dir_explains_the_layout(tmp_path):
  # TFDS itself refuses a missing manual_dir (AssertionError with our instructions).
  with pytest.raises((AssertionError, release.ReleaseError), match=r"images/<subset>/<image_name>"):
    _prepare("kitti", tmp_path / "data", manual_dir=tmp_path / "nothing")


def test_synthetic_config_generates_in_process(tmp_path):
  config = ob.OmniNocsConfig(name="synthetic_tiny", synthetic=True,
                             synthetic_frames={"train": 2, "val": 1},
                             synthetic_image_size=(32, 48))
  builder = ob.Builder(config=config, data_dir=str(tmp_path))
  builder.download_and_prepare()  # No manual data.
  assert {k: v.num_examples for k, v in builder.info.splits.items()} == {"train": 2, "val": 1}
  ex = next(iter(tfds.as_numpy(builder.as_dataset(split="train"))))
  assert ex["image"].shape == (32, 48, 3) and ex["frame_id"].startswith(b"synthetic/train/")


# Its frames read on worker processes (the CLI imports the builder from its folder, which
# the workers must be told).
_TINY = json.dumps({"name": "synthetic_cli", "synthetic": True,
                    "synthetic_frames": {"train": 2, "val": 1}, "synthetic_image_size": [32, 48],
                    "parallel_min_frames": 0})
_INSTALLED = "--imports=nocsformer_jax.tfds.omninocs.omninocs_dataset_builder"


@pytest.mark.parametrize("where,target", [("repo", ["datasets/omninocs"]),
                                          ("datasets", ["omninocs"]),
                                          ("elsewhere", ["omninocs", _INSTALLED])])
def test_tfds_build_cli(tmp_path, where, target):
  cwd = {"repo": REPO, "datasets": REPO / "datasets", "elsewhere": tmp_path}[where]
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3", CUDA_VISIBLE_DEVICES="")
  data_dir = tmp_path / "data"
  result = subprocess.run(
      [str(TFDS_CLI), "build", *target, f"--config={_TINY}", f"--data_dir={data_dir}"],
      cwd=cwd, env=env, capture_output=True, text=True, timeout=300, check=False)
  assert result.returncode == 0, result.stderr[-3000:]
  if worker_pool.default_num_workers() > 1:
    # TFDS's CLI logs to stdout.
    assert "train: reading 2 frames on" in result.stdout, result.stdout[-3000:]
  builder = tfds.builder_from_directory(str(data_dir / "omninocs" / "synthetic_cli" /
                                            ob.DATASET_VERSION))
  assert {k: v.num_examples for k, v in builder.info.splits.items()} == {"train": 2, "val": 1}
  # The description it prints (and records) is the builder's short paragraph.
  assert builder.info.description.strip() == ob.DESCRIPTION.strip()
  assert ob.DESCRIPTION.splitlines()[-1] in result.stdout
  assert "krishnan2024omninocs" in builder.info.citation


def test_beam_direct_runner_matches_local(tmp_path):
  beam = tfds.core.lazy_imports.apache_beam
  local = _prepare("kitti", tmp_path / "local")
  config = ob.OmniNocsConfig(name="kitti_beam", subsets=("kitti",), use_beam=True)
  builder = ob.Builder(config=config, data_dir=str(tmp_path / "beam"))
  builder.download_and_prepare(download_config=tfds.download.DownloadConfig(
      manual_dir=str(DUMMY), beam_options=beam.options.pipeline_options.PipelineOptions(
          flags=["--runner=DirectRunner"])))
  def frames(b):
    return {ex["frame_id"]: ex["nocs"].tobytes() for ex in tfds.as_numpy(b.as_dataset("train"))}
  assert frames(builder) == frames(local)
  # The same records as the local build (read back from disk, as runs read them).
  def records(name, data_dir):
    metadata = dict(tfds.builder(name, data_dir=str(data_dir)).info.metadata.items())
    return {k: metadata[k] for k in (conventions.METADATA_KEY,
                                     conventions.ALIGNMENT_METADATA_KEY,
                                     conventions.MAX_OBJECTS_METADATA_KEY,
                                     conventions.MASKS_METADATA_KEY)}
  beam_records = records("omninocs/kitti_beam", tmp_path / "beam")
  assert beam_records == records("omninocs/kitti", tmp_path / "local")
  assert beam_records[conventions.MASKS_METADATA_KEY]["with_mask"] > 0
  assert beam_records[conventions.METADATA_KEY]["convention"] == "diagonal"
  assert beam_records[conventions.ALIGNMENT_METADATA_KEY]["convention"] == "block"  # d = 2.


@pytest.mark.parametrize("normalization", ["diagonal", "per_axis"])
def test_build_records_the_measured_nocs_convention(tmp_path, normalization):
  config = ob.OmniNocsConfig(name=f"synthetic_{normalization}", synthetic=True,
                             synthetic_frames={"train": 3, "val": 1},
                             synthetic_image_size=(64, 80), synthetic_normalization=normalization)
  ob.Builder(config=config, data_dir=str(tmp_path)).download_and_prepare()
  # Read back by name, as runs read it (not from the builder object that wrote it).
  reread = tfds.builder(f"omninocs/synthetic_{normalization}", data_dir=str(tmp_path))
  record = conventions.recorded_convention(reread.info.metadata)
  assert record["convention"] == normalization
  subset = record["subsets"]["synthetic"]
  assert subset["convention"] == normalization and set(subset["object_votes"]) == {normalization}
  assert sum(subset["frame_votes"].values()) == 4  # Every frame of both splits voted.
  # Downscale 1: every alignment rule reads the same pixels; recorded "block", offset ~0.
  alignment = conventions.recorded_convention(reread.info.metadata,
                                              conventions.ALIGNMENT_METADATA_KEY)
  assert alignment["convention"] == "block"
  offset = alignment["subsets"]["synthetic"]["downscales"]["1"]["mean_offset_px"]
  np.testing.assert_allclose(offset, [0.0, 0.0], atol=1e-3)


def test_build_records_the_measured_map_alignment(tmp_path):
  manual = tmp_path / "manual"
  synthetic.generate_release(manual, {"train": 2}, (64, 80), seed=0, write_depth=False,
                             nocs_downscale=2, map_alignment="subsample")
  _prepare(ob.OmniNocsConfig(name="subsampled", subsets=("synthetic",)), tmp_path / "data",
           manual_dir=manual)
  record = conventions.recorded_convention(
      tfds.builder("omninocs/subsampled", data_dir=str(tmp_path / "data")).info.metadata,
      conventions.ALIGNMENT_METADATA_KEY)
  assert record["convention"] == "subsample"
  evidence = record["subsets"]["synthetic"]["downscales"]["2"]
  np.testing.assert_allclose(evidence["mean_offset_px"], [-0.5, -0.5], atol=1e-3)  # -(d-1)/2
  assert evidence["frame_votes"] == {"subsample": 2}
  key = conventions.ALIGNMENT_METADATA_KEY
  assert conventions.resolve("auto", record, "omninocs/subsampled", key) == "subsample"
  with pytest.raises(conventions.ConventionError, match="map_alignment='block' contradicts"):
    conventions.resolve("block", record, "omninocs/subsampled", key)


def test_a_subset_of_mixed_map_alignments_is_refused(tmp_path):
  manual = _mixed_release(tmp_path, {"nocs_downscale": 2, "map_alignment": "block"},
                          {"nocs_downscale": 2, "map_alignment": "subsample"})
  strict = ob.OmniNocsConfig(name="mixed_alignment", subsets=("synthetic",), strict=True)
  with pytest.raises(ob.BadFrame, match=r"no single pixel alignment.*downscale 2.*block: 3 "
                     r"frame.*subsample: 2 frame.*000000_pa"):
    _prepare(strict, tmp_path / "strict", manual_dir=manual)


def _mixed_release(tmp_path, first=None, second=None):
  """A manual dir whose synthetic subset has 3 frames written with `first` and 2 (named
  `*_pa`) with `second` (generate_release keywords; default: diagonal, then per-axis)."""
  first = {} if first is None else first
  second = {"normalization": "per_axis"} if second is None else second
  manual = tmp_path / "manual"
  synthetic.generate_release(manual, {"train": 3}, (64, 80), seed=0, write_depth=False, **first)
  other = synthetic.generate_release(tmp_path / "per_axis", {"train": 2}, (64, 80), seed=5,
                                     write_depth=False, **second)
  frames = list(release.read_frames(manual / "omninocs", "synthetic", "train"))
  for frame in release.read_frames(other, "synthetic", "train"):
    renamed = dataclasses.replace(frame, omninocs_name=frame.omninocs_name + "_pa",
                                  image_name=frame.image_name.replace(".png", "_pa.png"))
    release.write_frame_maps(manual / "omninocs", renamed, release.read_nocs_raw(other, frame),
                             release.read_instances(other, frame))
    shutil.copy(tmp_path / "per_axis" / "images" / "synthetic" / frame.image_name,
                manual / "images" / "synthetic" / renamed.image_name)
    frames.append(renamed)
  release.write_metadata(manual / "omninocs", "synthetic", "train", frames)
  return manual


def test_a_subset_of_mixed_conventions_is_refused_naming_frames_of_both(tmp_path, caplog):
  manual = _mixed_release(tmp_path)
  strict = ob.OmniNocsConfig(name="mixed_strict", subsets=("synthetic",), strict=True)
  with pytest.raises(ob.BadFrame, match=r"disagree.*diagonal: 3 frame.*synthetic/train/000000"
                     r".*per_axis: 2 frame.*synthetic/train/000000_pa"):
    _prepare(strict, tmp_path / "strict", manual_dir=manual)
  lenient = ob.OmniNocsConfig(name="mixed", subsets=("synthetic",))
  with caplog.at_level(logging.WARNING, logger=ob._LOG.name):  # pylint: disable=protected-access
    builder = _prepare(lenient, tmp_path / "lenient", manual_dir=manual)
  assert builder.info.splits["train"].num_examples == 5
  assert any("disagree" in r.getMessage() and "000001_pa" in r.getMessage()
             for r in caplog.records)
  record = conventions.recorded_convention(
      tfds.builder("omninocs/mixed", data_dir=str(tmp_path / "lenient")).info.metadata)
  assert record["convention"] == "mixed"
  with pytest.raises(conventions.ConventionError, match="'mixed'"):
    conventions.resolve("auto", record, "omninocs/mixed")


def test_all_but_nocsreal275_holds_out_nocsreal275(tmp_path):
  manual = tmp_path / "manual"
  shutil.copytree(DUMMY, manual)
  # The synthetic frames once more, as NOCS-Real275 (same maps, its own image folder).
  shutil.copy(manual / "omninocs" / "synthetic_train_metadata.json",
              manual / "omninocs" / "NOCSreal275_train_metadata.json")
  shutil.copytree(manual / "images" / "synthetic", manual / "images" / "NOCSreal275")
  counts = {}
  for config in ("all", "all_but_nocsreal275"):
    builder = _prepare(config, tmp_path / config, manual_dir=manual)
    subsets = collections.Counter(
        ex["subset"].decode() for ex in tfds.as_numpy(builder.as_dataset(split="train")))
    counts[config] = dict(subsets)
  expected = {k: v for k, v in make_dummy_data.EXPECTED.items() if k != "all"}
  assert counts["all_but_nocsreal275"] == {s: n["train"] for s, n in expected.items()}
  assert counts["all"] == {**counts["all_but_nocsreal275"], "NOCSreal275": 3}
