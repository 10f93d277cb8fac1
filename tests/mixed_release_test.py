"""One dataset of subsets that differ: in NOCS normalisation, and in category names no table
knows. Built, localized by the oracle, trained a few steps and evaluated."""

import json
import pathlib
import shutil

import numpy as np
import pytest
import tensorflow_datasets as tfds

from nocsformer_jax import checkpointing
from nocsformer_jax import geometry
from nocsformer_jax import input_pipeline
from nocsformer_jax import train
from nocsformer_jax.data import categories
from nocsformer_jax.data import conventions
from nocsformer_jax.data import release
from nocsformer_jax.data import synthetic
from nocsformer_jax.evaluators import attribution
from nocsformer_jax.models import localization
from nocsformer_jax.tfds.omninocs import omninocs_dataset_builder as ob

# nuScenes' and Objectron's names, and one no table knows.
NEW_NAMES = ("traffic cone", "barrier", "bus", "shoes", "space ship")
FRAMES = {"train": 6, "val": 3}


def _as_subset(source: pathlib.Path, manual: pathlib.Path, subset: str, names=None) -> None:
  """Moves a synthetic release into `manual` as subset `subset`, renaming its categories
  in turn to `names` (None: kept)."""
  shutil.copytree(source / "omninocs" / "synthetic", manual / "omninocs" / subset)
  shutil.copytree(source / "images" / "synthetic", manual / "images" / subset)
  k = 0
  for split in FRAMES:
    frames = json.loads((source / "omninocs" / f"synthetic_{split}_metadata.json").read_text())
    for frame in frames:
      frame["omninocs_name"] = frame["omninocs_name"].replace("synthetic/", f"{subset}/", 1)
      for obj in frame["objects"]:
        if names:
          obj["category"] = names[k % len(names)]
          k += 1
    (manual / "omninocs" / f"{subset}_{split}_metadata.json").write_text(json.dumps(frames))


@pytest.fixture(scope="module")
def mixed_data_dir(tmp_path_factory):
  """`omninocs/all` of a diagonal `nuscenes` subset with new names and a per-axis `waymo` one."""
  tmp = tmp_path_factory.mktemp("mixed")
  manual = tmp / "manual"
  for subset, seed, normalization, names in (("nuscenes", 11, "diagonal", NEW_NAMES),
                                             ("waymo", 12, "per_axis", None)):
    synthetic.generate_release(tmp / subset, FRAMES, (48, 64), seed,
                               normalization=normalization, num_objects=(2, 4))
    _as_subset(tmp / subset, manual, subset, names)
  data_dir = tmp / "tfds"
  builder = ob.Builder(config="all", data_dir=str(data_dir))
  builder.download_and_prepare(download_config=tfds.download.DownloadConfig(
      manual_dir=str(manual)))
  return str(data_dir), manual


def _config(tiny_config, data_dir):
  tiny_config.data.name = "omninocs/all"
  tiny_config.data.data_dir = data_dir
  tiny_config.data.nocs_normalization = tiny_config.data.map_alignment = "auto"
  return tiny_config


def test_the_build_keeps_every_frame_and_records_names_and_conventions(mixed_data_dir):
  data_dir, manual = mixed_data_dir
  builder = tfds.builder("omninocs/all", data_dir=data_dir)
  for split, count in FRAMES.items():  # No frame dropped: 2 subsets x count.
    assert builder.info.splits[split].num_examples == 2 * count
  record = dict(builder.info.metadata.items())
  names = record[conventions.CATEGORIES_METADATA_KEY]
  assert set(names["subsets"]["nuscenes"]) == {"traffic cone", "barrier", "bus", "shoe",
                                               "space ship"}
  assert list(names["unknown"]) == ["space ship"]
  by_subset = record[conventions.METADATA_KEY]["subsets"]
  assert (by_subset["nuscenes"]["convention"], by_subset["waymo"]["convention"]) == (
      "diagonal", "per_axis")
  del manual


def test_each_subset_is_localized_in_its_own_convention(mixed_data_dir, tiny_config):
  data_dir, manual = mixed_data_dir
  config = input_pipeline.with_data_conventions(_config(tiny_config, data_dir))
  assert config.data.subset_conventions == "nuscenes:diagonal:block,waymo:per_axis:block"
  assert config.data.nocs_normalization == "diagonal"  # The run's: paper eq. 1.
  # The release's maps: each object's NOCS pixels with its subset's normalisation give its
  # pose by PnP (at the pixel centres).
  worst = {}
  for subset, normalization in (("nuscenes", "diagonal"), ("waymo", "per_axis")):
    for frame in release.read_metadata(release.metadata_path(manual / "omninocs", subset,
                                                             "val")):
      nocs, valid = release.nocs_from_raw(release.read_nocs_raw(manual / "omninocs", frame))
      instances = release.read_instances(manual / "omninocs", frame)
      for obj in frame.objects:
        rows, cols = np.nonzero(valid & (instances == obj.object_id))
        if rows.size < 50:
          continue
        pixels = geometry.pixel_centers(*valid.shape)[rows, cols]
        pose = localization.solve_pnp(nocs[rows, cols], pixels, obj.size, frame.intrinsics,
                                      normalization, ransac=False)
        error = np.abs(pose["translation"] - obj.translation).max()
        worst[subset] = max(worst.get(subset, 0.0), error)
  assert set(worst) == {"nuscenes", "waymo"} and max(worst.values()) < 1e-4, worst
  # The batch: per-axis targets converted to the run's normalisation, so the model's depth
  # solve on ground-truth NOCS, mask, size, rotation and centroid gives the GT translation.
  batch = {k: np.asarray(v) for k, v in next(input_pipeline.create_eval_iterator(
      config, split="val", batch_size=6)).items()}
  per_axis = batch["nocs_per_axis"]
  assert per_axis.sum() == 3 and (~per_axis).sum() == 3  # waymo's, nuscenes' frames
  gt = {"nocs": batch["nocs"], "mask_logits": np.where(batch["nocs_valid"], 20.0, -20.0),
        "size": batch["size"], "rotation_allo": batch["rotation_allo"],
        "centroid_2d": batch["centroid_2d"]}
  valid = batch["box_valid"] & (batch["nocs_valid"].sum((-1, -2)) >= 50)

  def error(normalization):
    out = attribution.oracle_outputs(gt, batch, "nocs", normalization=normalization,
                                     mask_threshold=0.5, min_points=1)
    return np.abs(out["translation"] - batch["translation"]).max(-1)

  # The RoI grid's sampling of these 48 x 64 frames costs both subsets alike (< 2 cm);
  # read in the other normalisation the same targets miss by decimetres.
  right, wrong = error("diagonal"), error("per_axis")
  for rows in (~per_axis, per_axis):
    assert valid[rows].any() and right[rows][valid[rows]].max() < 0.02, right[rows][valid[rows]]
    assert np.median(wrong[rows][valid[rows]]) > 5 * np.median(right[rows][valid[rows]])


@pytest.mark.slow
def test_a_run_over_both_trains_and_names_every_category(mixed_data_dir, tiny_config, tmp_path):
  data_dir, _ = mixed_data_dir
  config = _config(tiny_config, data_dir)
  config.total_steps = 2
  config.ckpt_steps = 2
  train.train_and_evaluate(config, str(tmp_path))
  saved = json.loads((tmp_path / checkpointing.CONFIG_FILE).read_text())
  assert saved["data"]["subset_conventions"] == "nuscenes:diagonal:block,waymo:per_axis:block"
  metrics = json.loads((tmp_path / "eval_2.json").read_text())
  seen = set(metrics["per_category"])
  assert {"traffic cone", "barrier", "bus", "shoe", "space ship"} <= seen, seen
  assert categories.category_id("space ship") == categories.OTHER_ID
