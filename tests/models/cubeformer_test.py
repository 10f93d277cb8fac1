"""Cubeformer baseline: build_model dispatch, output keys / shapes, decoding, finiteness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax.models import cubeformer
from nocsformer_jax.models import registry


def test_cubeformer_dispatch_and_outputs(tiny_model_config, tiny_inputs, run_fast):
  model = registry.build_model(tiny_model_config("cubeformer"))
  inputs = tiny_inputs

  def run(rng, x):
    variables = registry.init_variables(model, rng, 1, 28, 1)
    return variables, model.apply(variables, **x)

  variables, out = run_fast(run, jax.random.key(0), inputs)
  assert isinstance(model, cubeformer.Cubeformer)
  assert set(variables["params"]) == {"backbone", "dpt", "roi_norm", "image_skip",
                                      "image_skip_norm", "cube_head"}
  b, r = 2, 3
  want = {"rotation_6d_allo": (b, r, 6), "rotation_allo": (b, r, 3, 3), "rotation": (b, r, 3, 3),
          "centroid_offset": (b, r, 2), "centroid_2d": (b, r, 2), "log_depth": (b, r),
          "depth": (b, r), "translation": (b, r, 3), "log_size": (b, r, 3), "size": (b, r, 3),
          "pose_valid": (b, r)}
  assert {k: tuple(v.shape) for k, v in out.items()} == want
  assert all(bool(jnp.all(jnp.isfinite(v))) for v in out.values())
  np.testing.assert_allclose(jnp.log(out["depth"]), out["log_depth"], atol=1e-5)
  np.testing.assert_allclose(out["translation"][..., 2], out["depth"], rtol=1e-6)
  np.testing.assert_array_equal(out["pose_valid"], inputs["box_valid"])
  with pytest.raises(ValueError, match="kind"):
    cfg = tiny_model_config()
    cfg.model.kind = "detr"
    registry.build_model(cfg)
