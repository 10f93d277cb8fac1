"""DPT neck: align_corners resize against PyTorch, output shapes (8x), the project readout."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax.models import dpt


@pytest.mark.parametrize("in_hw,out_hw", [((5, 7), (10, 14)), ((4, 6), (9, 3)), ((1, 3), (2, 1)),
                                          ((6, 6), (6, 6)), ((32, 32), (64, 64))])
def test_resize_matches_torch_align_corners(in_hw, out_hw):
  torch = pytest.importorskip("torch")
  rng = np.random.default_rng(0)
  x = rng.normal(size=(2, *in_hw, 3))
  want64 = torch.nn.functional.interpolate(
      torch.from_numpy(x).permute(0, 3, 1, 2), size=out_hw, mode="bilinear",
      align_corners=True).permute(0, 2, 3, 1).numpy()
  with jax.enable_x64(True):
    got64 = np.asarray(dpt.resize_bilinear_align_corners(jnp.asarray(x), out_hw))
  np.testing.assert_allclose(got64, want64, atol=1e-12, rtol=0)
  x32 = x.astype(np.float32)
  want32 = torch.nn.functional.interpolate(
      torch.from_numpy(x32).permute(0, 3, 1, 2), scale_factor=None, size=out_hw,
      mode="bilinear", align_corners=True).permute(0, 2, 3, 1).numpy()
  got32 = np.asarray(dpt.resize_bilinear_align_corners(jnp.asarray(x32), out_hw))
  # Our fp32 result is the exact one rounded (weights computed in float64);
  # torch's fp32 kernel computes the source coordinate `dst * (in-1)/(out-1)`
  # in fp32, so its error grows with the size (~1e-5 at 64 -> 128).
  np.testing.assert_allclose(got32, want64, atol=1e-6, rtol=0)
  np.testing.assert_allclose(got32, want32, atol=3e-5, rtol=0)


def test_resize_x2_hand_values():
  # [0, 3] -> 4 samples at src 0, 1/3, 2/3, 1: values 0, 1, 2, 3 (half-pixel
  # resizing would give 0, 0.75, 2.25, 3).
  x = jnp.asarray([0.0, 3.0]).reshape(1, 1, 2, 1)
  got = dpt.resize_bilinear_align_corners(x, (1, 4))
  np.testing.assert_allclose(np.asarray(got).ravel(), [0.0, 1.0, 2.0, 3.0], atol=1e-6)


@pytest.mark.parametrize("grid", [(4, 4), (3, 5), (2, 2)])
def test_output_is_8x_patch_grid(grid, run_fast):
  batch, channels, width = 2, 16, 8
  rng = np.random.default_rng(0)
  taps = [jnp.asarray(rng.normal(size=(batch, *grid, channels)), jnp.float32) for _ in range(4)]
  cls = [jnp.asarray(rng.normal(size=(batch, channels)), jnp.float32) for _ in range(4)]
  model = dpt.DPT(width=width, reassemble_widths=(4, 8, 12, 16))

  def run(taps, cls):
    variables = model.init(jax.random.key(0), taps, cls)
    shifted = [c + 1.0 for c in cls]
    return variables, model.apply(variables, taps, cls), model.apply(variables, taps, shifted)

  variables, out, out2 = run_fast(run, taps, cls)
  assert out.shape == (batch, 8 * grid[0], 8 * grid[1], width)
  assert bool(jnp.all(jnp.isfinite(out)))
  params = variables["params"]
  assert params["readout_project_0"]["kernel"].shape == (2 * channels, channels)
  # Reassemble resamplers: x4 / x2 transposed convs, identity, strided conv.
  assert params["reassemble_resize_0"]["kernel"].shape == (4, 4, 4, 4)
  assert params["reassemble_resize_1"]["kernel"].shape == (2, 2, 8, 8)
  assert "reassemble_resize_2" not in params
  assert params["reassemble_resize_3"]["kernel"].shape == (3, 3, 16, 16)
  assert bool(jnp.any(out2 != out))  # The readout reads the cls token.


def test_bf16_compute_keeps_fp32_params():
  taps = [jnp.ones((1, 2, 2, 8))] * 4
  model = dpt.DPT(width=8, reassemble_widths=(8, 8, 8, 8), dtype=jnp.bfloat16)
  variables = jax.eval_shape(model.init, jax.random.key(0), taps, jnp.ones((1, 8)))
  assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(variables))
  out = jax.eval_shape(model.apply, variables, taps, jnp.ones((1, 8)))
  assert out.dtype == jnp.bfloat16 and out.shape == (1, 16, 16, 8)
