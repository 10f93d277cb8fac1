"""Layers shared by the neck and the heads."""

from typing import Any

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
