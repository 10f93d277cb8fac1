"""PixelShuffleConvTranspose is flax's non-overlapping ConvTranspose, exactly; the attention
matches an independent softmax reference and jax.nn's XLA formulation."""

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


def _qkv(dtype=jnp.float32, tokens=(7, 9)):
  keys = jax.random.split(jax.random.PRNGKey(3), 3)
  t, s = tokens
  shapes = ((2, t, 3, 8), (2, s, 3, 8), (2, s, 3, 8))
  return tuple(jax.random.normal(k, shape, dtype) for k, shape in zip(keys, shapes))


def _reference_attention(q, k, v, scale):
  """Independent NumPy float64 softmax(scale q k^T) v."""
  q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
  logits = np.einsum("btnh,bsnh->bnts", q, k) * scale
  probs = np.exp(logits - logits.max(-1, keepdims=True))
  probs /= probs.sum(-1, keepdims=True)
  return np.einsum("bnts,bsnh->btnh", probs, v)


@pytest.mark.parametrize("implementation", [None, "einsum", "xla"])
def test_attention_matches_softmax_reference(implementation):
  q, k, v = _qkv()
  with jax.default_matmul_precision("highest"):
    got = layers.dot_product_attention(q, k, v, scale=0.3, implementation=implementation)
  assert got.shape == q.shape and got.dtype == q.dtype
  np.testing.assert_allclose(got, _reference_attention(q, k, v, 0.3), rtol=1e-5, atol=1e-6)


def test_attention_default_scale():
  q, k, v = _qkv()
  with jax.default_matmul_precision("highest"):
    got = layers.dot_product_attention(q, k, v, implementation="einsum")
  np.testing.assert_allclose(got, _reference_attention(q, k, v, 8 ** -0.5), rtol=1e-5,
                             atol=1e-6)


def test_attention_bfloat16_keeps_dtype_and_float32_softmax():
  q, k, v = _qkv(jnp.bfloat16)
  got = layers.dot_product_attention(q, k, v, implementation="einsum")
  assert got.dtype == jnp.bfloat16
  want = _reference_attention(q.astype(jnp.float32), k.astype(jnp.float32),
                              v.astype(jnp.float32), 8 ** -0.5)
  np.testing.assert_allclose(np.asarray(got, np.float32), want, atol=3e-2)


def test_attention_gradients_match_xla():
  q, k, v = _qkv()
  loss = lambda impl: lambda *a: jnp.sum(jnp.sin(layers.dot_product_attention(
      *a, implementation=impl)))
  with jax.default_matmul_precision("highest"):
    got = jax.grad(loss("einsum"), argnums=(0, 1, 2))(q, k, v)
    want = jax.grad(loss("xla"), argnums=(0, 1, 2))(q, k, v)
  for g, w in zip(got, want):
    np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5)


def test_attention_rejects_unknown_implementation():
  q, k, v = _qkv()
  with pytest.raises(ValueError, match="attention implementation"):
    layers.dot_product_attention(q, k, v, implementation="flash")
