"""PixelShuffleConvTranspose is flax's non-overlapping ConvTranspose, exactly."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax.models import layers


@pytest.mark.parametrize("factor", [2, 4])
def test_matches_flax_conv_transpose(factor):
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 3, 5, 6))
  ours = layers.PixelShuffleConvTranspose(7, factor)
  reference = nn.ConvTranspose(7, (factor, factor), strides=(factor, factor), padding="VALID")
  params = ours.init(jax.random.PRNGKey(1), x)
  params = jax.tree.map(lambda p: p + 0.1, params)  # Non-zero bias.
  # Same parameter tree, so either module applies the other's params.
  ref_params = reference.init(jax.random.PRNGKey(1), x)
  assert jax.tree.map(jnp.shape, params) == jax.tree.map(jnp.shape, ref_params)
  with jax.default_matmul_precision("highest"):
    got = ours.apply(params, x)
    want = reference.apply(params, x)
    grad_got = jax.grad(lambda p: jnp.sum(ours.apply(p, x) ** 2))(params)
    grad_want = jax.grad(lambda p: jnp.sum(reference.apply(p, x) ** 2))(params)
  assert got.shape == (2, 3 * factor, 5 * factor, 7)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  for g, w in zip(jax.tree.leaves(grad_got), jax.tree.leaves(grad_want)):
    np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-4)
