"""Every bench/ script runs with --quick and writes the JSON keys RESULTS.md relies on."""

import json
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import benchlib  # pylint: disable=g-import-not-at-top,wrong-import-position

SCRIPTS = {
    "dinov2_forward.py": ("ours_s", "reference_s", "ratio", "flops", "ours_gflops_per_s"),
    "train_step.py": ("step_s", "flops", "peak_flops", "mfu", "parts", "contractions",
                      "contraction_s", "mfu_bound"),
    "roi_align.py": ("ours_s", "reference_s", "ratio", "cases"),
    "iou_3d.py": ("pairs_per_s", "reference_pairs_per_s", "ratio", "matrix", "max_abs_iou_diff"),
    "evaluator.py": ("frames_per_s", "boxes_only_frames_per_s", "frames"),
    "gpu_step.py": ("step_s", "flops", "peak_flops", "mfu", "device_kind", "memory_analysis"),
    "data_pipeline.py": ("raw_png_decode", "pipeline_train", "pipeline_eval", "ratio"),
    "huge_pages.py": ("summary", "ratio", "runs", "applied"),
    "paper_compile.py": ("compile_s", "batch_per_device", "saved_residuals_per_device",
                         "memory_analysis_per_device", "train_state_bytes"),
}


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_quick_run_writes_json(script, tmp_path):
  out = tmp_path / "result.json"
  extra = ["--stages"] if script == "data_pipeline.py" else []
  # The timeout only guards against a hang (train_step --quick compiles for minutes on a
  # small CPU).
  proc = subprocess.run([sys.executable, str(REPO / "bench" / script), "--quick", f"--json={out}",
                         *extra],
                        capture_output=True, text=True, timeout=900, cwd=REPO)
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
  if script == "paper_compile.py":  # Sharded over the 4 fake devices: 2 examples each.
    assert result["devices"] == 4 and result["batch_per_device"] == 2, result
  if script == "huge_pages.py":  # Both settings ran; "on" took effect where the host has THP.
    assert len(result["runs"]["off"]) == len(result["runs"]["on"]) == 1, result["runs"]
    assert not any(r["applied"] for r in result["runs"]["off"])
    why_not = benchlib.huge_pages_unsupported()
    assert result["applied"] == (why_not == ""), (result["applied"], why_not)
  if script == "data_pipeline.py":  # Every row measured, even when a pass is short.
    for row in ("raw_png_decode", "pipeline_train", "pipeline_eval", "stage_full", "stage_no_targets", "stage_no_resize", "stage_no_antialias"):
      assert result[row]["rate"] > 0 and result[row]["cpu_ms_per_item"] > 0, (row, result[row])
    assert 0 < result["ratio"] < 10


def test_contraction_ops_counts_every_dot_and_conv():
  """The contraction bound sees dots inside jit, grad and scan bodies (counted per trip)."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  import train_step  # pylint: disable=g-import-not-at-top

  def f(w, x, k):
    inner = jax.jit(lambda a: a @ w)  # 1 dot forward.

    def body(carry, _):
      return jnp.tanh(carry @ w), None  # 1 dot per trip, 3 trips.

    y, _ = jax.lax.scan(body, inner(x), None, length=3)
    img = jax.lax.conv_general_dilated(y[None, :, :, None], k, (1, 1), "SAME",
                                       dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return jnp.sum(img)

  w, x, k = jnp.ones((16, 16)), jnp.ones((16, 16)), jnp.ones((3, 3, 1, 1))
  forward = train_step.contraction_ops(jax.make_jaxpr(f)(w, x, k).jaxpr)
  by_prim = {}
  for eqn, count in forward:
    by_prim[eqn.primitive.name] = by_prim.get(eqn.primitive.name, 0) + count
  assert by_prim == {"dot_general": 4, "conv_general_dilated": 1}
  # Gradient w.r.t. w and k: each dot gets a backward dot per operand that depends on w (2 per
  # scan trip: w.r.t. carry and w; 1 for `inner`, whose x is a constant); the conv gets one
  # w.r.t. its input (which depends on w) and one w.r.t. its kernel.
  grad = train_step.contraction_ops(jax.make_jaxpr(jax.grad(f, argnums=(0, 2)))(w, x, k).jaxpr)
  by_prim = {}
  for eqn, count in grad:
    by_prim[eqn.primitive.name] = by_prim.get(eqn.primitive.name, 0) + count
  assert by_prim == {"dot_general": 4 + 3 * 2 + 1, "conv_general_dilated": 1 + 2}
  convs = [train_step._describe(eqn) for eqn, _ in grad  # pylint: disable=protected-access
           if eqn.primitive.name == "conv_general_dilated"]
  assert sum(d.startswith("conv (kernel grad)") for d in convs) == 1, convs
