"""RoIAlign against a loop-based port of torchvision's kernel and tf.image.crop_and_resize."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.models import roi_align as roi_align_lib


def _bilinear_torchvision(feat, y, x):
  """torchvision `bilinear_interpolate` (roi_align_kernel.cpp), one sample, (C,)."""
  height, width = feat.shape[:2]
  if y < -1.0 or y > height or x < -1.0 or x > width:
    return np.zeros(feat.shape[-1])
  y = max(y, 0.0)
  x = max(x, 0.0)
  y_low, x_low = int(y), int(x)
  if y_low >= height - 1:
    y_high = y_low = height - 1
    y = float(y_low)
  else:
    y_high = y_low + 1
  if x_low >= width - 1:
    x_high = x_low = width - 1
    x = float(x_low)
  else:
    x_high = x_low + 1
  ly, lx = y - y_low, x - x_low
  hy, hx = 1.0 - ly, 1.0 - lx
  return (hy * hx * feat[y_low, x_low] + hy * lx * feat[y_low, x_high]
          + ly * hx * feat[y_high, x_low] + ly * lx * feat[y_high, x_high])


def _roi_align_reference(feat, box, out_size, spatial_scale, ratio):
  """torchvision `roi_align_forward_kernel_impl`, aligned=True, (S, S, C), loops."""
  offset = 0.5
  x1, y1, x2, y2 = (float(v) * spatial_scale - offset for v in box)
  roi_w, roi_h = x2 - x1, y2 - y1  # aligned=True: no max(., 1)
  bin_h, bin_w = roi_h / out_size, roi_w / out_size
  count = max(ratio * ratio, 1)
  out = np.zeros((out_size, out_size, feat.shape[-1]))
  for ph in range(out_size):
    for pw in range(out_size):
      acc = np.zeros(feat.shape[-1])
      for iy in range(ratio):
        yy = y1 + ph * bin_h + (iy + 0.5) * bin_h / ratio
        for ix in range(ratio):
          xx = x1 + pw * bin_w + (ix + 0.5) * bin_w / ratio
          acc += _bilinear_torchvision(feat, yy, xx)
      out[ph, pw] = acc / count
  return out


@pytest.fixture(scope="module")
def x64():
  with jax.enable_x64(True):
    yield


def _cases(rng, height, width, scale):
  h_in, w_in = height / scale, width / scale
  boxes = [
      [0.0, 0.0, w_in, h_in],  # whole image
      [3.3, 2.1, 17.9, 11.4],  # interior
      [-8.0, -5.0, 9.0, 7.5],  # partly outside top-left (samples in [-1, 0] and < -1)
      [w_in - 6.0, h_in - 4.0, w_in + 9.0, h_in + 6.0],  # partly outside bottom-right
      [-30.0, 4.0, -20.0, 9.0],  # fully outside -> zeros
      [5.2, 6.7, 5.2, 6.7],  # degenerate point box
      [4.0, 3.0, 4.3, 3.1],  # tiny box (sub-pixel)
      [9.0, 8.0, 2.0, 1.0],  # inverted box (negative extent), torchvision allows it
      [w_in - 0.2, h_in - 0.3, w_in + 0.1, h_in + 0.9],  # samples in (H-1, H] and > H
  ]
  for _ in range(5):
    x1, y1 = rng.uniform(-0.3, 1.0, 2) * [w_in, h_in]
    bw, bh = rng.uniform(0.05, 1.0, 2) * [w_in, h_in]
    boxes.append([x1, y1, x1 + bw, y1 + bh])
  return np.asarray(boxes)


@pytest.mark.parametrize("ratio,out_size", [(2, 5), (1, 4), (3, 3)])
def test_matches_torchvision_port(x64, ratio, out_size):
  rng = np.random.default_rng(ratio)
  batch, height, width, channels, scale = 2, 9, 13, 3, 0.5
  feats = rng.normal(size=(batch, height, width, channels))
  boxes = np.stack([_cases(rng, height, width, scale), _cases(rng, height, width, scale)[::-1]])
  got = jax.jit(roi_align_lib.roi_align, static_argnums=(2, 3, 4))(
      jnp.asarray(feats), jnp.asarray(boxes), out_size, scale, ratio)
  assert got.dtype == jnp.float64
  assert got.shape == (batch, boxes.shape[1], out_size, out_size, channels)
  want = np.stack([np.stack([_roi_align_reference(feats[b], box, out_size, scale, ratio)
                             for box in boxes[b]]) for b in range(batch)])
  np.testing.assert_allclose(np.asarray(got), want, atol=1e-10, rtol=0)
  # The fully-outside box is exactly zero, and not everything else is.
  assert np.all(np.asarray(got)[0, 4] == 0) and np.abs(want[0, 1]).max() > 0.1


def test_ratio_one_samples_roi_grid_centers(x64):
  """With r = 1 the sample of cell (i, j) is geometry.roi_grid_centers (pixel convention)."""
  height, width, scale, size = 12, 16, 0.25, 6
  # A linear feature map f(row, col) = (col, row) in feature pixels, whose pixel
  # centres are at input coordinates (col + 0.5) / scale: bilinear sampling of
  # it returns the sample position exactly (away from the borders).
  rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
  feats = np.stack([cols, rows], -1)[None].astype(np.float64)
  boxes = np.asarray([[[5.0, 7.0, 50.0, 40.0], [10.3, 4.1, 20.7, 33.3]]])
  got = roi_align_lib.roi_align(jnp.asarray(feats), jnp.asarray(boxes), size, scale, 1)
  centers = geometry.roi_grid_centers(boxes, size)  # input pixels (u, v)
  want = centers * scale - 0.5  # feature index coordinates
  np.testing.assert_allclose(np.asarray(got), want, atol=1e-12)


def test_matches_tf_crop_and_resize():
  """sampling_ratio=1 RoIAlign == crop_and_resize where samples stay inside [0, H-1]."""
  tf = pytest.importorskip("tensorflow")
  rng = np.random.default_rng(0)
  batch, height, width, channels, size, scale = 2, 10, 14, 4, 7, 0.5
  feats = rng.normal(size=(batch, height, width, channels)).astype(np.float32)
  # Boxes in input pixels, inside the image so all samples fall in [0, H-1].
  boxes = np.asarray([[[2.0, 2.0, 20.0, 16.0], [5.0, 3.0, 11.0, 9.0]],
                      [[1.5, 1.5, 26.5, 18.5], [8.0, 1.0, 24.0, 17.0]]], np.float32)
  got = roi_align_lib.roi_align(jnp.asarray(feats), jnp.asarray(boxes), size, scale, 1)
  # RoIAlign samples feature coordinate y = s - 0.5 + (i + 0.5) * (e - s) / S for
  # i = 0..S-1; crop_and_resize samples y1n (H-1) + i (y2n - y1n) (H-1) / (S-1).
  b = boxes.astype(np.float64) * scale - 0.5
  bin_x = (b[..., 2] - b[..., 0]) / size
  bin_y = (b[..., 3] - b[..., 1]) / size
  first_x, last_x = b[..., 0] + 0.5 * bin_x, b[..., 0] + (size - 0.5) * bin_x
  first_y, last_y = b[..., 1] + 0.5 * bin_y, b[..., 1] + (size - 0.5) * bin_y
  assert first_x.min() >= 0 and last_x.max() <= width - 1
  assert first_y.min() >= 0 and last_y.max() <= height - 1
  tf_boxes = np.stack([first_y / (height - 1), first_x / (width - 1),
                       last_y / (height - 1), last_x / (width - 1)], -1).reshape(-1, 4)
  want = tf.image.crop_and_resize(feats, tf_boxes.astype(np.float32),
                                  np.repeat(np.arange(batch), 2).astype(np.int32),
                                  (size, size), method="bilinear").numpy()
  np.testing.assert_allclose(np.asarray(got).reshape(want.shape), want, atol=2e-5)


def test_gradient_is_the_adjoint():
  rng = np.random.default_rng(1)
  feats = jnp.asarray(rng.normal(size=(1, 6, 7, 2)), jnp.float32)
  boxes = jnp.asarray([[[1.0, 1.0, 9.0, 10.0], [0.0, 0.0, 14.0, 12.0], [3.0, 2.0, 3.5, 2.5]]])
  cot = jnp.asarray(rng.normal(size=(1, 3, 4, 4, 2)), jnp.float32)
  fn = lambda f: jnp.sum(roi_align_lib.roi_align(f, boxes, 4, 0.5, 2) * cot)
  grad = jax.grad(fn)(feats)
  # Linear in the features: <grad, f> == <cot, roi_align(f)> for any f.
  probe = jnp.asarray(rng.normal(size=feats.shape), jnp.float32)
  np.testing.assert_allclose(jnp.sum(grad * probe), fn(probe), rtol=1e-5)
  assert bool(jnp.all(jnp.isfinite(grad)))


def test_bad_input_raises():
  with pytest.raises(ValueError, match="sampling_ratio"):
    roi_align_lib.roi_align(jnp.zeros((1, 4, 4, 1)), jnp.zeros((1, 1, 4)), 2, 1.0, 0)
  with pytest.raises(ValueError, match="boxes"):
    roi_align_lib.roi_align(jnp.zeros((1, 4, 4, 1)), jnp.zeros((1, 4)), 2, 1.0, 1)
