"""DPT neck (Ranftl et al. 2021, "Vision Transformers for Dense Prediction").

Follows isl-org/DPT (`vit.py`, `blocks.py`) and the Hugging Face `DPTNeck`
(`DPTReassembleStage` -> `convs` -> `DPTFeatureFusionStage`):

  1. Readout (per tap, on the cls token), DPT's `project`: the cls token is
     concatenated to every patch token, then `Dense(C) + GELU` (exact GELU, as
     `nn.GELU()` in PyTorch).
  2. Reassemble to 4 scales relative to the patch grid `g`: a 1x1 conv to
     `reassemble_widths[i]`, then x4 (transposed conv, kernel = stride = 4),
     x2 (transposed conv 2/2), x1 (identity), x0.5 (3x3 conv, stride 2, pad 1).
  3. A 3x3 conv (no bias) per scale to the fusion width.
  4. Fusion, deepest scale first: block `k` adds `RCU1(reassembled_k)` to the
     running map, applies `RCU2`, upsamples bilinearly with
     `align_corners=True` and applies a 1x1 conv. RCU = pre-activation
     residual conv unit `x + conv(relu(conv(relu(x))))` (3x3 convs with bias,
     no batch norm — DPT's default `use_bn=False`).

How the neck reaches 8x the patch grid: the four reassembled maps are at
`4g, 2g, g, g/2`; every one of the four fusion blocks ends with a x2 upsample,
including the last, so the fusion output is `2 * 4g = 8g` (a ViT/16 image at
1/2 resolution; DPT's depth head then adds one more x2 to reach full
resolution, which NOCSformer does not use). For 896 input and /14 patches,
`g = 64` -> 512 x 512 x `width`. Each block upsamples to the *next* scale's
exact size (and the last to twice its own), as MiDaS v3.1 / Depth Anything do,
so odd grids (e.g. 37 at 518 input, where `g/2` rounds up) still fuse and still
give exactly `8g`; for even grids this is exactly DPT's `scale_factor=2`.
"""

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nocsformer_jax.models import layers

def _align_corners_indices(in_size: int, out_size: int):
  """Source indices and weights of a 1D `align_corners=True` linear resize.

  PyTorch (`upsample_bilinear2d`): `src = dst * (in - 1) / (out - 1)` (0 when
  `out == 1`), `lo = floor(src)`, `hi = min(lo + 1, in - 1)`, `w = src - lo`.
  """
  if out_size > 1:
    src = np.arange(out_size, dtype=np.float64) * ((in_size - 1) / (out_size - 1))
  else:
    src = np.zeros((1,), np.float64)
  lo = np.minimum(np.floor(src).astype(np.int32), in_size - 1)
  hi = np.minimum(lo + 1, in_size - 1)
  return lo, hi, src - lo


def _align_corners_matrix(in_size: int, out_size: int) -> np.ndarray:
  """`(out, in)` float64 matrix of the 1D `align_corners=True` linear resize."""
  lo, hi, w = _align_corners_indices(in_size, out_size)
  matrix = np.zeros((out_size, in_size), np.float64)
  rows = np.arange(out_size)
  np.add.at(matrix, (rows, lo), 1.0 - w)
  np.add.at(matrix, (rows, hi), w)
  return matrix


def resize_bilinear_align_corners(x: jax.Array, size: tuple[int, int]) -> jax.Array:
  """Bilinear resize of `(B, H, W, C)` to `(B, *size, C)` with `align_corners=True`.

  Exactly `torch.nn.functional.interpolate(x, size, mode="bilinear",
  align_corners=True)` (separable: rows, then columns), which neither
  `jax.image.resize` (half-pixel) nor `scale_and_translate` reproduces.
  Each axis is a product with a static `(out, in)` interpolation matrix (two
  non-zeros per row): on CPU its forward + backward take less than half the time
  of the equivalent gathers and their scatter-add gradient (bench/RESULTS.md,
  section 7). HIGHEST precision keeps float32 exact on TPU / GPU, whose default
  would round the operands to bfloat16 / TF32.
  """
  for axis, out in ((1, size[0]), (2, size[1])):
    matrix = jnp.asarray(_align_corners_matrix(x.shape[axis], out), dtype=x.dtype)
    spec = "oh,bhwc->bowc" if axis == 1 else "ow,bhwc->bhoc"
    x = jnp.einsum(spec, matrix, x, precision=jax.lax.Precision.HIGHEST)
  return x


class ResidualConvUnit(nn.Module):
  """Pre-activation residual unit `x + conv(relu(conv(relu(x))))`.

  DPT's `ResidualConvUnit_custom` with `bn=False` (3x3 convs with bias).
  """
  width: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    y = nn.Conv(self.width, (3, 3), padding=1, dtype=self.dtype, name="conv1")(nn.relu(x))
    y = nn.Conv(self.width, (3, 3), padding=1, dtype=self.dtype, name="conv2")(nn.relu(y))
    return x + y


class FusionBlock(nn.Module):
  """DPT `FeatureFusionBlock_custom`: add RCU(skip), RCU, upsample (align_corners), 1x1 conv."""
  width: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, skip, out_size):
    if skip is not None:
      x = x + ResidualConvUnit(self.width, self.dtype, name="residual1")(skip)
    x = ResidualConvUnit(self.width, self.dtype, name="residual2")(x)
    x = resize_bilinear_align_corners(x, out_size)
    return nn.Conv(self.width, (1, 1), dtype=self.dtype, name="projection")(x)


class DPT(nn.Module):
  """DPT neck over 4 ViT taps.

  Attributes:
    width: fusion width = output channels (512 in the paper).
    reassemble_widths: channels of the 4 reassembled maps (DPT ViT-B: 96, 192,
      384, 768).
    dtype: compute dtype (params stay float32).
  """
  width: int = 512
  reassemble_widths: Sequence[int] = (96, 192, 384, 768)
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, taps: Sequence[jax.Array], cls_token: Any) -> jax.Array:
    """Fuses the taps.

    Args:
      taps: 4 arrays `(B, g_h, g_w, C)` (shallow to deep).
      cls_token: a sequence of 4 `(B, C)` (the cls token at each tap, as DPT
        uses; `vit.DinoV2` output `tap_cls_tokens`) or one `(B, C)` shared by
        all taps.

    Returns:
      `(B, 8 g_h, 8 g_w, width)` features.
    """
    if len(taps) != 4 or len(self.reassemble_widths) != 4:
      raise ValueError(f"DPT needs 4 taps and 4 reassemble widths, got {len(taps)} and "
                       f"{len(self.reassemble_widths)}")
    if not isinstance(cls_token, (list, tuple)):
      cls_token = [cls_token] * 4
    grid_h, grid_w = taps[0].shape[1:3]
    reassembled = []
    for i, (tap, cls, factor) in enumerate(zip(taps, cls_token, (4, 2, 1, 0.5))):
      x = tap.astype(self.dtype)
      cls = jnp.broadcast_to(cls.astype(self.dtype)[:, None, None, :], x.shape)
      x = nn.Dense(tap.shape[-1], dtype=self.dtype, name=f"readout_project_{i}")(
          jnp.concatenate([x, cls], axis=-1))
      x = nn.gelu(x, approximate=False)
      ch = self.reassemble_widths[i]
      x = nn.Conv(ch, (1, 1), dtype=self.dtype, name=f"reassemble_project_{i}")(x)
      if factor > 1:
        x = layers.PixelShuffleConvTranspose(ch, factor, dtype=self.dtype,
                                             name=f"reassemble_resize_{i}")(x)
      elif factor < 1:
        x = nn.Conv(ch, (3, 3), strides=(2, 2), padding=1, dtype=self.dtype,
                    name=f"reassemble_resize_{i}")(x)
      x = nn.Conv(self.width, (3, 3), padding=1, use_bias=False, dtype=self.dtype,
                  name=f"neck_conv_{i}")(x)
      reassembled.append(x)
    # Deepest first; each block upsamples to the next (finer) scale's size.
    out = None
    for k, i in enumerate((3, 2, 1, 0)):
      skip = reassembled[i]
      out_size = (reassembled[i - 1].shape[1:3] if i > 0
                  else (2 * skip.shape[1], 2 * skip.shape[2]))
      block = FusionBlock(self.width, self.dtype, name=f"fusion_{k}")
      out = block(skip, None, out_size) if out is None else block(out, skip, out_size)
    assert out.shape[1:3] == (8 * grid_h, 8 * grid_w), (out.shape, grid_h, grid_w)
    return out
