"""`tools/plot_run`: curves from metrics.jsonl and eval_<step>.json (hand-made run folders)."""

import json

import command_lines  # tests/helpers (conftest.py puts it on the path)
import cv2
import numpy as np
import pytest

from nocsformer_jax.tools import plot_run


def _run_folder(path, torn=True):
  rows = [{"step": s, "train/loss": 10.0 - s / 10, "train/ss": 2.0, "train/num_instances": 7.0,
           "learning_rate": 1e-3} for s in range(10, 110, 10)]
  text = "".join(json.dumps(r) + "\n" for r in rows)
  (path / "metrics.jsonl").write_text(text + ('{"step": 110, "train/lo' if torn else ""))
  for step, mae in ((50, 0.2), (100, 0.1)):
    (path / f"eval_{step}.json").write_text(json.dumps({
        "step": step, "split": "val", "nocs_mae": mae, "mask_iou": 0.5, "num_gt": 30,
        "per_category": {"car": {"nocs_mae": mae}}, "skipped": 0, "mATE": float("nan"),
        "baselines": {"gt_category_mean": {"nocs_mae": 0.15, "mask_iou": 0.4}}}))
  (path / "eval_100_vis").mkdir()  # Not an eval file.
  return path


def test_reads_rows_skipping_a_torn_last_line_and_evals_by_step(tmp_path):
  run = _run_folder(tmp_path)
  rows = plot_run.read_train_rows(run)
  assert [r["step"] for r in rows] == list(range(10, 110, 10))
  evals = plot_run.read_evals(run)
  assert [step for step, _ in evals] == [50, 100]
  # Counts, tables and non-finite values are not metrics.
  assert plot_run.scalar_metrics(evals[1][1]) == {"nocs_mae": 0.1, "mask_iou": 0.5}
  # A broken line in the middle is an error naming the file and line.
  (run / "metrics.jsonl").write_text('{"step": 1}\nnot json\n{"step": 2}\n')
  with pytest.raises(plot_run.PlotError, match=r"metrics.jsonl:2"):
    plot_run.read_train_rows(run)


def test_running_mean_hand_computed():
  # Centred windows: [1, 3], [3, 5], [5, 7], [7] for window 2; [1, 3], [1, 3, 5], ... for 3.
  np.testing.assert_allclose(plot_run.running_mean(np.asarray([1.0, 3, 5, 7]), 2), [2, 4, 6, 7])
  np.testing.assert_allclose(plot_run.running_mean(np.asarray([1.0, 3, 5, 7]), 3), [2, 3, 5, 6])
  np.testing.assert_allclose(plot_run.running_mean(np.asarray([1.0, 3]), 1), [1, 3])
  # A straight line is its own centred mean away from the ends: no lag.
  line = np.arange(20.0)
  np.testing.assert_allclose(plot_run.running_mean(line, 5)[2:-2], line[2:-2])


def test_attribution_series_by_column_and_oracle():
  evals = [(500, {"attribution": {"none": {"iou3d_mean": 0.1, "mATE": None},
                                  "size": {"iou3d_mean": 0.3, "mATE": 0.9}}}),
           (1000, {"nocs_mae": 0.1}),  # An eval without the attribution.
           (1500, {"attribution": {"none": {"iou3d_mean": 0.2, "mATE": 0.8},
                                   "size": {"iou3d_mean": 0.4, "mATE": 0.7}}})]
  assert plot_run.attribution_series(evals) == {
      "iou3d_mean": {"none": [(500, 0.1), (1500, 0.2)], "size": [(500, 0.3), (1500, 0.4)]},
      "mATE": {"size": [(500, 0.9), (1500, 0.7)], "none": [(1500, 0.8)]}}
  assert plot_run.attribution_series([(1000, {"nocs_mae": 0.1})]) == {}


@pytest.mark.slow
def test_writes_both_pngs_into_plots(tmp_path):
  run = _run_folder(tmp_path)
  assert command_lines.run(plot_run, run) == 0
  for name in ("train_losses.png", "eval_metrics.png"):
    image = cv2.imread(str(run / "plots" / name))
    assert image is not None and min(image.shape[:2]) >= 200, name
    assert image.std() > 5  # Something is drawn.
  out = tmp_path / "elsewhere"
  assert plot_run.plot_run(run, out) == [out / "train_losses.png", out / "eval_metrics.png"]
  # With the oracle attribution in an eval file, its curves too.
  result = json.loads((run / "eval_100.json").read_text())
  result["attribution"] = {"none": {"iou3d_mean": 0.2, "depth_log_bias": -0.1},
                           "depth": {"iou3d_mean": 0.5, "depth_log_bias": 0.0},
                           "all": {"iou3d_mean": 1.0, "depth_log_bias": 0.0}}
  (run / "eval_100.json").write_text(json.dumps(result))
  assert plot_run.plot_run(run, out)[-1] == out / "attribution.png"
  image = cv2.imread(str(out / "attribution.png"))
  assert image is not None and image.std() > 5


def test_nothing_to_plot_is_a_one_line_error(tmp_path, capsys):
  assert command_lines.run(plot_run, tmp_path) == 2
  assert "no metrics.jsonl rows and no eval_<step>.json" in capsys.readouterr().err
  assert not (tmp_path / "plots").exists()  # Nothing written.
  assert command_lines.run(plot_run, tmp_path / "missing") == 2
  err = capsys.readouterr().err
  assert err.startswith("error: ") and "not a run folder" in err
  assert command_lines.run(plot_run) == 2  # WORKDIR left out.
  assert capsys.readouterr().err == "error: give one WORKDIR: the run's --workdir\n"
