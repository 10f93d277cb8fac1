"""RoIAlign (He et al. 2017) with `aligned=True`, as separable interpolation matrices.

Semantics are exactly torchvision's `roi_align(..., aligned=True)` kernel with a
fixed `sampling_ratio > 0`:

  * a box `(x1, y1, x2, y2)` in input pixels maps to feature coordinates
    `x1 * spatial_scale - 0.5` etc. (the `-0.5` pixel offset of `aligned=True`;
    with the project's pixel convention — pixel `j` centred at `j + 0.5`,
    `geometry.cameras` — a feature pixel `j` is sampled exactly at index `j`);
  * output cell `(i, j)` of the `S x S` grid averages `r x r` bilinear samples
    placed at the centres of an `r x r` sub-grid of the cell, so with `r = 1`
    the sample is the cell centre `geometry.roi_grid_centers(boxes, S)`, and for
    any `r` the samples' mean position is that cell centre;
  * boundary rule per sample coordinate: `y < -1` or `y > H` -> the sample is 0;
    otherwise `y` is clamped to `[0, H - 1]` (same for x with W) before the
    bilinear weights are computed.

Every term of the bilinear sample factorises over the two axes (the weights,
and the validity test `valid(y, x) = valid(y) * valid(x)`), so each box's output
is `out = Wy @ F @ Wx^T` with two small `(S, H)` and `(S, W)` interpolation
matrices whose rows average the `r` samples of a cell. This is exact, uses no
gathers (fast on CPU and on matrix units), is trivially differentiable w.r.t.
the features (the gradient is `Wy^T G Wx`) and jit-able with any number of
boxes. Its cost is `R * S * H * W * C` multiply-adds per image (the first
contraction), which is the dominant term for large feature maps.
"""

from typing import Any

import jax
import jax.numpy as jnp


def interpolation_matrix(start: jax.Array, length: jax.Array, size: int, output_size: int,
                         sampling_ratio: int) -> jax.Array:
  """Per-axis RoIAlign weights.

  Args:
    start: `(...)` RoI start on this axis in feature coordinates (already
      scaled and offset by -0.5).
    length: `(...)` RoI extent on this axis in feature pixels (may be <= 0:
      degenerate boxes sample a single line / point, as torchvision does).
    size: feature-map extent `H` (or `W`) on this axis.
    output_size: number of output cells `S` on this axis.
    sampling_ratio: samples per cell on this axis `r` (> 0).

  Returns:
    `(..., S, size)` weights; row `i` is `1/r` times the sum over the cell's `r`
    samples of the (boundary-ruled) linear-interpolation weights.
  """
  dtype = start.dtype
  bin_size = length / output_size  # (...)
  cell = jnp.arange(output_size, dtype=dtype)
  sub = (jnp.arange(sampling_ratio, dtype=dtype) + 0.5) / sampling_ratio
  offsets = cell[:, None] + sub[None, :]  # (S, r) in units of bins
  coord = start[..., None, None] + offsets * bin_size[..., None, None]  # (..., S, r)
  valid = (coord >= -1.0) & (coord <= size)
  coord = jnp.clip(coord, 0.0, size - 1)
  low = jnp.floor(coord)
  frac = coord - low  # 0 where clamped to size - 1 (low == high == size - 1)
  low_i = low.astype(jnp.int32)
  high_i = jnp.minimum(low_i + 1, size - 1)
  positions = jnp.arange(size, dtype=jnp.int32)
  w_low = jnp.where(valid, 1.0 - frac, 0.0).astype(dtype)
  w_high = jnp.where(valid, frac, 0.0).astype(dtype)
  # One-hot of two indices times their weights; when low == high == size - 1
  # frac is 0, so the (zero) high weight adds nothing and the low weight is 1.
  weights = (w_low[..., None] * (positions == low_i[..., None]).astype(dtype)
             + w_high[..., None] * (positions == high_i[..., None]).astype(dtype))
  return jnp.mean(weights, axis=-2)  # average of the r samples: (..., S, size)


def roi_align(features: jax.Array, boxes: jax.Array, output_size: int,
              spatial_scale: float, sampling_ratio: int = 2,
              precision: Any = jax.lax.Precision.HIGHEST) -> jax.Array:
  """RoIAlign (`aligned=True`, fixed sampling ratio), batched over images and boxes.

  Args:
    features: `(B, H, W, C)` feature maps.
    boxes: `(B, R, 4)` boxes `(x1, y1, x2, y2)` in input-image pixels.
    output_size: output grid side `S` (e.g. 28).
    spatial_scale: feature resolution / input resolution (e.g. 512 / 896).
    sampling_ratio: samples per output cell along each axis (> 0; the
      adaptive `ceil(roi / S)` rule of torchvision is not jit-able and is not
      supported).
    precision: matmul precision of the two contractions.

  Returns:
    `(B, R, S, S, C)` pooled features in the dtype of `features`.
  """
  if features.ndim != 4 or boxes.ndim != 3 or boxes.shape[-1] != 4:
    raise ValueError(f"roi_align expects features (B, H, W, C) and boxes (B, R, 4), got "
                     f"{features.shape} and {boxes.shape}")
  if boxes.shape[0] != features.shape[0]:
    raise ValueError(f"roi_align: batch of boxes {boxes.shape} != batch of features "
                     f"{features.shape}")
  if not isinstance(sampling_ratio, int) or sampling_ratio <= 0:
    raise ValueError(f"roi_align needs a fixed sampling_ratio > 0, got {sampling_ratio!r}")
  _, height, width, _ = features.shape
  # Geometry in at least fp32 even under bf16 compute: box coordinates of a few
  # hundred pixels need more than bf16's 8 bits of mantissa.
  geom_dtype = jnp.promote_types(boxes.dtype, jnp.float32)
  b = boxes.astype(geom_dtype) * spatial_scale - 0.5
  x1, y1, x2, y2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
  wy = interpolation_matrix(y1, y2 - y1, height, output_size, sampling_ratio)  # (B, R, S, H)
  wx = interpolation_matrix(x1, x2 - x1, width, output_size, sampling_ratio)  # (B, R, S, W)
  wy, wx = wy.astype(features.dtype), wx.astype(features.dtype)
  rows = jnp.einsum("brih,bhwc->briwc", wy, features, precision=precision)
  return jnp.einsum("brjw,briwc->brijc", wx, rows, precision=precision)
