"""The eval loop's prediction folder re-scores to the same numbers with `benchmark`."""

import json
import pathlib

import numpy as np

from nocsformer_jax import benchmark
from nocsformer_jax import eval_loop
from nocsformer_jax import train
from nocsformer_jax.data import validation


def test_written_predictions_rescore_to_the_eval_metrics(tiny_config, tiny_data_dir, tmp_path):
  tiny_config.total_steps = 2
  tiny_config.eval.write_predictions = True
  tiny_config.eval.baselines = False
  train.train(tiny_config, str(tmp_path))
  metrics = eval_loop.evaluate_checkpoint(tiny_config, str(tmp_path), step=2)
  assert json.loads((tmp_path / "eval_2.json").read_text())["num_frames"] == 4
  assert "baselines" not in metrics
  # The figures name the CPU they were computed on (their last bits depend on it).
  assert metrics["machine"]["cpu_model"] and "jax" in metrics["machine"]

  predictions = tmp_path / "predictions_2"
  report = validation.validate_release(predictions)
  assert report.ok, report.format()
  # The ground truth the tiny dataset was built from (the builder's source release).
  (gt_root,) = pathlib.Path(tiny_data_dir, "downloads").glob("omninocs_synthetic_*/omninocs")
  rescored = benchmark.evaluate_folders(predictions, gt_root, split="val").finalize()
  assert rescored["num_frames"] == metrics["num_frames"] == 4
  for key in ("mask_iou", "ap3d@25", "ap3d@50", "iou3d_mean", "mATE", "mASE", "mAOE",
              "gravity_acc@5", "heading_acc@10"):
    if metrics[key] is None:
      assert rescored[key] is None, key
    else:
      # Only the uint16 quantisation of the written NOCS maps differs.
      np.testing.assert_allclose(rescored[key], metrics[key], rtol=1e-4, atol=1e-4,
                                 err_msg=key)
  if metrics["nocs_mae"] is not None:
    np.testing.assert_allclose(rescored["nocs_mae"], metrics["nocs_mae"], atol=1e-4)
