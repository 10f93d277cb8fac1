"""Every bench/ script runs with --quick and writes the JSON keys RESULTS.md relies on."""

import json
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]

SCRIPTS = {
    "dinov2_forward.py": ("ours_s", "reference_s", "ratio", "flops", "ours_gflops_per_s"),
    "train_step.py": ("step_s", "flops", "peak_flops", "mfu", "parts"),
    "roi_align.py": ("ours_s", "reference_s", "ratio", "cases"),
    "iou_3d.py": ("pairs_per_s", "reference_pairs_per_s", "ratio", "matrix", "max_abs_iou_diff"),
    "evaluator.py": ("frames_per_s", "boxes_only_frames_per_s", "frames"),
    "gpu_step.py": ("step_s", "flops", "peak_flops", "mfu", "device_kind", "memory_analysis"),
    "data_pipeline.py": ("raw_png_decode", "pipeline_train", "pipeline_eval", "targets_numpy",
                         "ratio"),
}


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_quick_run_writes_json(script, tmp_path):
  out = tmp_path / "result.json"
  extra = ["--stages"] if script == "data_pipeline.py" else []
  proc = subprocess.run([sys.executable, str(REPO / "bench" / script), "--quick", f"--json={out}",
                         *extra],
                        capture_output=True, text=True, timeout=180, cwd=REPO)
  assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
  result = json.loads(out.read_text())
  missing = [k for k in SCRIPTS[script] if k not in result]
  assert not missing, (missing, sorted(result))
  for key in SCRIPTS[script]:
    value = result[key]
    if isinstance(value, float):
      assert value == value and value >= 0, (key, value)  # finite, non-negative
  assert "machine" in result
  if script == "roi_align.py":  # The r=1 mapping onto crop_and_resize is exact.
    case = result["cases"]["quick"]
    assert case["max_abs_diff_ours_r1_vs_tf"] < 1e-4
    assert case["max_abs_diff_gather_vs_ours_r2"] < 1e-4
  if script == "gpu_step.py":  # The state (params + Adam) alone is in the arguments.
    analysis = result["memory_analysis"]
    assert analysis["argument"] > 0 and analysis["total"] >= analysis["argument"], analysis
  if script == "data_pipeline.py":  # Every row measured, even when a pass is short.
    for row in ("raw_png_decode", "pipeline_train", "pipeline_eval", "pipeline_eval_numpy",
                "stage_full", "stage_no_targets", "stage_no_resize", "stage_no_antialias"):
      assert result[row]["rate"] > 0 and result[row]["cpu_ms_per_item"] > 0, (row, result[row])
    assert 0 < result["ratio"] < 10
