"""`tools/loss_shares`: each weighted term's value and gradient norms (tiny model and data)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from nocsformer_jax import input_pipeline
from nocsformer_jax import losses
from nocsformer_jax import train_state
from nocsformer_jax.models import registry
from nocsformer_jax.tools import loss_shares


def test_term_values_and_gradients_match_the_total(tiny_config):
  config = input_pipeline.with_data_conventions(tiny_config)
  with config.unlocked():
    config.loss.w_ss = 0.5
    config.loss.w_size = 0.0
  model = registry.build_model(config)
  params = train_state.init_params(config, model, jax.random.PRNGKey(0))
  batch = {k: jnp.asarray(v) for k, v in next(input_pipeline.create_train_iterator(config)).items()
           if np.asarray(v).dtype.kind in "biuf"}
  shares = loss_shares.term_gradient_norms(model, params, batch, config)
  # `tiny` (like `synthetic`) trains with the solved-depth term: it is counted too.
  assert config.loss.w_solved_depth > 0
  assert set(shares) == set(losses.NOCSFORMER_WEIGHTS) | {"solved_depth"}

  def total_and_terms(p):
    outputs = model.apply({"params": p}, batch["image"], batch["boxes"], batch["box_valid"],
                          batch["intrinsics"], train=False)
    return registry.compute_losses(outputs, batch, config)

  total, terms = jax.jit(total_and_terms)(params)
  # The weighted values add up to the total.
  np.testing.assert_allclose(sum(v[0] for v in shares.values()), total, rtol=1e-5)
  np.testing.assert_allclose(shares["ss"][0], 0.5 * terms["ss"], rtol=1e-5)
  # A zero weight pulls on nothing; the size head is not the NOCS head.
  assert shares["size"][1] == 0.0
  ss_grad = jax.jit(jax.grad(lambda p: 0.5 * total_and_terms(p)[1]["ss"]))(params)
  np.testing.assert_allclose(shares["ss"][1], optax.global_norm(ss_grad), rtol=1e-4)
  np.testing.assert_allclose(shares["ss"][2], optax.global_norm(ss_grad["nocs_head"]), rtol=1e-4)
  assert shares["ss"][2] > 0 and shares["nocs"][2] > 0
