"""Layers shared by the backbone, the neck and the heads."""

from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp


class PixelShuffleConvTranspose(nn.Module):
  """`nn.ConvTranspose(features, (k, k), strides=(k, k), padding="VALID")`, computed as a matmul.

  With kernel size equal to the stride the transposed convolution has no
  overlap: every input pixel writes its own `k x k` output block,
  `out[k i + a, k j + b] = x[i, j] @ kernel[a, b] + bias`. Written as one
  einsum plus a depth-to-space reshape it is the same function with the same
  parameters (`kernel (k, k, C_in, C_out)`, `bias (C_out,)`, identical to
  flax's; tests compare the two), but ~10x faster than XLA's transposed
  convolution on CPU, forward and backward.
  """
  features: int
  factor: int
  dtype: Any = jnp.float32
  kernel_init: Any = nn.initializers.lecun_normal()

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """`(B, H, W, C_in)` -> `(B, k H, k W, features)`."""
    k = self.factor
    batch, height, width, channels = x.shape
    kernel = self.param("kernel", self.kernel_init, (k, k, channels, self.features), jnp.float32)
    bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
    x, kernel, bias = (a.astype(self.dtype) for a in (x, kernel, bias))
    # flax's ConvTranspose (transpose_kernel=False) applies the kernel
    # spatially flipped: output offset (a, b) uses kernel[k-1-a, k-1-b].
    y = jnp.einsum("nijc,abco->niajbo", x, kernel[::-1, ::-1])
    return y.reshape(batch, height * k, width * k, self.features) + bias


ATTENTION_IMPLS = (None, "einsum", "xla", "cudnn")
_LOG2_E = 1.4426950408889634  # exp(x) = exp2(x log2(e)).


def dot_product_attention(q: jax.Array, k: jax.Array, v: jax.Array, *,
                          scale: Optional[float] = None,
                          implementation: Optional[str] = None) -> jax.Array:
  """Multi-head `softmax(scale q k^T) v`, the semantics of `jax.nn.dot_product_attention`.

  Args:
    q: `(B, T, N, H)` queries; k, v: `(B, S, N, H)`.
    scale: logit scale (default `H ** -0.5`).
    implementation: `None` picks `"einsum"` on CPU and jax's own choice elsewhere;
      `"xla"` / `"cudnn"` go to `jax.nn.dot_product_attention` (cuDNN flash on GPU);
      `"einsum"` is the plain formulation below.

  Returns:
    `(B, T, N, H)` in the dtype of `v`.

  Why an einsum path: XLA:CPU has no fused attention, and `jax.nn`'s XLA
  formulation (B, T, N, H layout, softmax in the input layout) ran the DINOv2
  attention core 1.8x slower than two plain batched matmuls in (B, N, T, H)
  layout with a float32 softmax (bench/RESULTS.md, 896 px). Both write the
  `T x S` logits; the einsum layout makes both contractions contiguous GEMMs.
  The softmax is left unnormalised until after the second matmul (the row sums
  divide `T x H` outputs instead of `T x S` probabilities) and uses `exp2` with
  `log2(e)` folded into the query scale: one pass less over the logits, 5-10 %
  of the core at 1370-4097 tokens (bench/RESULTS.md).
  """
  if implementation not in ATTENTION_IMPLS:
    raise ValueError(f"attention implementation must be one of {ATTENTION_IMPLS}, "
                     f"got {implementation!r}")
  if implementation in ("xla", "cudnn") or (implementation is None
                                            and jax.default_backend() != "cpu"):
    return jax.nn.dot_product_attention(q, k, v, scale=scale, implementation=implementation)
  scale = q.shape[-1] ** -0.5 if scale is None else scale
  q = jnp.swapaxes(q, 1, 2) * jnp.asarray(scale * _LOG2_E, q.dtype)  # (B, N, T, H)
  k, v = jnp.swapaxes(k, 1, 2), jnp.swapaxes(v, 1, 2)  # (B, N, S, H)
  logits = jnp.einsum("bnth,bnsh->bnts", q, k, preferred_element_type=jnp.float32)  # log2 units.
  # Softmax is shift-invariant, so the max needs no gradient (as in jax.nn.softmax).
  row_max = jax.lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True))
  weights = jnp.exp2(logits - row_max)  # (B, N, T, S) in [0, 1].
  row_sum = jnp.sum(weights, axis=-1, keepdims=True)  # >= 1: the max contributes 1.
  out = jnp.einsum("bnts,bnsh->bnth", weights.astype(v.dtype), v,
                   preferred_element_type=jnp.float32) / row_sum
  return jnp.swapaxes(out, 1, 2).astype(v.dtype)
