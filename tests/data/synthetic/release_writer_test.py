"""Synthetic releases on disk: valid, deterministic, the same on any number of workers."""

import pytest

from nocsformer_jax.data import release
from nocsformer_jax.data import synthetic
from nocsformer_jax.data import validation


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


def test_an_unknown_symmetric_labels_mode_is_refused_before_anything_is_written(tmp_path):
  out = tmp_path / "release"
  with pytest.raises(ValueError, match="symmetric_labels must be one of"):
    synthetic.generate_release(out, {"val": 1}, (32, 32), 0, symmetric_labels="turned")
  assert not out.exists()
