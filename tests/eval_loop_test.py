"""The eval loop scores every ground-truth box, as `predict` + `benchmark` would."""

import json
import pathlib

import command_lines  # tests/helpers (conftest.py puts it on the path)
import numpy as np
import pytest
import tensorflow_datasets as tfds

from nocsformer_jax import benchmark
from nocsformer_jax import eval_loop
from nocsformer_jax import input_pipeline
from nocsformer_jax import optim
from nocsformer_jax import predict
from nocsformer_jax import train
from nocsformer_jax.data import release
from nocsformer_jax.data import validation
from nocsformer_jax.evaluation import protocols

_KEYS = ("mask_iou", "ap3d@25", "ap3d@50", "iou3d_mean", "mATE", "mASE", "mAOE",
         "gravity_acc@5", "heading_acc@10", "nocs_mae")


def _assert_same_metrics(got, want, atol):
  for key in _KEYS:
    if want[key] is None:
      assert got[key] is None, key
    else:
      np.testing.assert_allclose(got[key], want[key], rtol=atol, atol=atol, err_msg=key)


def _assert_same_tree(got, want, atol, where="omni3d"):
  if isinstance(want, dict):
    assert set(got) == set(want), where
    for k in want:
      _assert_same_tree(got[k], want[k], atol, f"{where}.{k}")
  elif isinstance(want, float):
    np.testing.assert_allclose(got, want, atol=atol, err_msg=where)
  else:
    assert got == want, where


@pytest.mark.slow
def test_the_eval_predicts_every_box_and_equals_predict_plus_benchmark(
    tiny_config, tiny_data_dir, tmp_path, monkeypatch):
  # Training samples 2 objects of a frame; the val frames hold 3 and 4: a dense split for
  # this cap. The eval predicts all of them (config.eval.max_instances = 0).
  tiny_config.input.max_instances = 2
  tiny_config.total_steps = 2
  tiny_config.eval.write_predictions = True
  tiny_config.eval.baselines = False
  tiny_config.eval.protocol = "omni3d"  # Every category, and Omni3D's AP3D besides.
  workdir = tmp_path / "run"
  train.train(tiny_config, str(workdir))

  def no_optimizer(*args, **kwargs):
    raise AssertionError("evaluation and prediction restore the params only")

  monkeypatch.setattr(optim, "make_optimizer", no_optimizer)
  builder = input_pipeline.dataset_builder(tiny_config)
  assert input_pipeline.max_objects_per_frame(builder, "val") == 4  # The build's record.
  metrics = eval_loop.evaluate_checkpoint(tiny_config, str(workdir), step=2)
  assert json.loads((workdir / "eval_2.json").read_text())["num_frames"] == 4
  assert "baselines" not in metrics
  # The figures name the CPU they were computed on (their last bits depend on it).
  assert metrics["machine"]["cpu_model"] and "jax" in metrics["machine"]

  predictions = workdir / "predictions_2"
  report = validation.validate_release(predictions)
  assert report.ok, report.format()
  # The ground truth the tiny dataset was built from (the builder's source release).
  (source,) = pathlib.Path(tiny_data_dir, "downloads").glob("omninocs_synthetic_*")
  gt_root = source / "omninocs"
  gt_frames = {f.omninocs_name: f for f in release.read_frames(gt_root, "synthetic", "val")}
  written = {f.omninocs_name: f for f in release.read_frames(predictions, "synthetic", "val")}
  assert {n: len(f.objects) for n, f in written.items()} == {
      n: len(f.objects) for n, f in gt_frames.items()}
  assert max(len(f.objects) for f in gt_frames.values()) > tiny_config.input.max_instances
  rescored = benchmark.evaluate_folders(
      predictions, gt_root, split="val",
      config=protocols.get_protocol("omni3d").eval_config()).finalize()
  assert rescored["num_frames"] == metrics["num_frames"] == 4
  _assert_same_metrics(rescored, metrics, 1e-4)  # Only the uint16 NOCS quantisation differs.
  # Omni3D's AP3D on the synthetic categories it has, the same from the folder.
  assert metrics["omni3d"]["AP3D_present"] is not None
  _assert_same_tree(rescored["omni3d"], metrics["omni3d"], 1e-9)

  # The same checkpoint through `predict` on the val images with the frames' boxes and
  # cameras, scored by the benchmark: the eval's numbers.
  boxes, cameras = {}, {}
  examples = tfds.as_numpy(builder.as_dataset(split="val"))
  for ex in examples:
    name = ex["frame_id"].decode()
    stem = pathlib.PurePosixPath(name).name
    # The GT ids: the benchmark pairs a query's prediction with its box, as in the eval.
    boxes[stem] = [{"box2d": b.tolist(), "object_id": int(i),
                    "category": c.decode()}
                   for b, i, c in zip(ex["objects"]["box2d"], ex["objects"]["object_id"],
                                      ex["objects"]["category"])]
    cameras[stem] = dict(zip(("fx", "fy", "cx", "cy"),
                             release.frame_to_json(gt_frames[name])["intrinsics"].values()))
  (tmp_path / "boxes.json").write_text(json.dumps(boxes))
  (tmp_path / "cameras.json").write_text(json.dumps(cameras))
  out = tmp_path / "predict"
  assert command_lines.run(
      predict, f"--checkpoint={workdir}", "--step=2", f"--image={source / 'images' / 'synthetic' / 'val'}",
      f"--boxes={tmp_path / 'boxes.json'}", f"--intrinsics={tmp_path / 'cameras.json'}",
      f"--out={out}", "--subset=synthetic", "--split=val", "--name_prefix=synthetic/val/") == 0
  by_predict = benchmark.evaluate_folders(out / "release", gt_root, split="val").finalize()
  assert by_predict["num_frames"] == 4
  _assert_same_metrics(by_predict, metrics, 1e-3)
