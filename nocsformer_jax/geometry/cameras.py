"""Pinhole cameras: the one pixel-centre convention, projection and unprojection.

Pixel-centre convention (used everywhere: renderer, NOCS preparation, RoI
targets, reprojection loss, RoIAlign, augmentation):

  Image coordinates are continuous. The pixel in row `i`, column `j` covers
  `[j, j + 1) x [i, i + 1)` and its centre is at `(u, v) = (j + 0.5, i + 0.5)`.
  A point that projects to `(u, v)` lands in pixel `(floor(v), floor(u))`.
  A 2D box `(x1, y1, x2, y2)` covering a whole W x H image is `(0, 0, W, H)`.

This is the convention of RoIAlign with `aligned=True` and of half-pixel
image resizing (OpenCV `INTER_LINEAR`, `tf.image.resize`), so resizing an
image by a factor `s` scales every continuous coordinate by `s`: the
intrinsics scale as `fx, fy, cx, cy -> s * (fx, fy, cx, cy)` with no offset.

Intrinsics at the library's boundary are in the OpenCV convention instead (the
source datasets' calibrations, OpenCV's camera functions): there pixel
`(i, j)` has its centre at `(j, i)`, so the principal point is half a pixel
smaller. They are converted once, where they cross: release metadata
(`data.release` reads and writes), `predict --intrinsics` and
`Predictor.predict`, `prepare_nocs` manifests (`intrinsics_from_opencv`,
`intrinsics_to_opencv`). Everything inside (release `Frame`s, TFDS examples,
the model, the losses) holds intrinsics in the convention above.

A map at `1/d` of the image resolution (NOCS maps, `nocs_image_downscale = d`)
sits on the image grid by one of `MAP_ALIGNMENTS`, measured from each release
(`data.conventions`):

  * `"block"`: map pixel `(i, j)` stands for the `d x d` block of image
    pixels it covers, centred at `(d * (j + 0.5), d * (i + 0.5))` (an
    area-resized or block-splatted map);
  * `"subsample"`: it is image pixel `(d * i, d * j)` (a `[::d, ::d]` slice),
    centred at `(d * j + 0.5, d * i + 0.5)`: `(d - 1) / 2` image pixels up and
    left of the block centre.

Both agree at `d = 1`. `map_pixel_shift` gives the difference as an offset in
map pixels, so every user of the map grid (RoI targets, pasting, the renderer,
the validator) converts image to map coordinates the same way.

Intrinsics are `(..., 4)` vectors `[fx, fy, cx, cy]` in pixels (a dict with
those keys or a 3x3 matrix is accepted wherever intrinsics are taken).
Projection: `u = fx * X / Z + cx`, `v = fy * Y / Z + cy` (camera +X right,
+Y down, +Z forward).
"""

from typing import Any, Mapping

import numpy as np

from nocsformer_jax.geometry._array import array_namespace

# Offset from a pixel's integer index to its centre in continuous coordinates.
PIXEL_CENTER_OFFSET = 0.5
# Principal point in this convention minus the same point in OpenCV's (centres at integers).
OPENCV_PRINCIPAL_POINT_SHIFT = 0.5
MAP_ALIGNMENTS = ("block", "subsample")


def intrinsics_from_opencv(intrinsics: Any):
  """OpenCV-convention `[fx, fy, cx, cy]` (dict / 3x3 accepted) -> this module's `(..., 4)`."""
  k = intrinsics_vector(intrinsics)
  xp = array_namespace(k)
  shift = OPENCV_PRINCIPAL_POINT_SHIFT
  return k + xp.asarray([0.0, 0.0, shift, shift], dtype=k.dtype)


def intrinsics_to_opencv(intrinsics: Any):
  """This module's `[fx, fy, cx, cy]` -> the OpenCV convention (the inverse of the above)."""
  k = intrinsics_vector(intrinsics)
  xp = array_namespace(k)
  shift = OPENCV_PRINCIPAL_POINT_SHIFT
  return k - xp.asarray([0.0, 0.0, shift, shift], dtype=k.dtype)


def map_pixel_shift(downscale: float, alignment: str = "block") -> float:
  """`m - u / d` for a map at downscale `d`: image coordinate `u` -> map coordinate `m`.

  Map coordinates are continuous with map pixel `j` covering `[j, j + 1)`
  (centre `j + 0.5`). `"block"`: 0; `"subsample"`: `0.5 - 0.5 / d` (pixel `j`'s
  centre, image `d * j + 0.5`, maps to `j + 0.5`).

  Raises:
    ValueError: an alignment not in `MAP_ALIGNMENTS`.
  """
  if alignment == "block":
    return 0.0
  if alignment == "subsample":
    return 0.5 - 0.5 / float(downscale)
  raise ValueError(f"map alignment {alignment!r}; expected one of {MAP_ALIGNMENTS}")


def intrinsics_vector(intrinsics: Any):
  """Returns intrinsics as a `(..., 4)` `[fx, fy, cx, cy]` array.

  Accepts a `{fx, fy, cx, cy}` mapping, a `(..., 4)` vector or a `(..., 3, 3)`
  pinhole matrix `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`; NumPy or JAX. A
  NumPy K of another layout (transposed, skewed, not homogeneous-normalised) is
  refused: its fx/fy/cx/cy entries would be silently wrong.

  Raises:
    ValueError: a wrong shape, or a NumPy 3x3 that is not a pinhole K.
  """
  if isinstance(intrinsics, Mapping):
    return np.asarray([intrinsics[k] for k in ("fx", "fy", "cx", "cy")], np.float64)
  xp = array_namespace(intrinsics)
  k = xp.asarray(intrinsics)
  if k.shape[-2:] == (3, 3):
    if xp is np:  # Traced JAX values cannot be checked; NumPy is where files come in.
      kf = k.astype(np.float64)
      zeros = kf[..., [0, 1, 2, 2], [1, 0, 0, 1]]  # Skew, and the zeros below the diagonal.
      tolerance = 1e-9 * np.maximum(np.abs(kf[..., 0, 0]), 1.0)[..., None]
      if not (np.all(np.abs(zeros) <= tolerance) and np.all(kf[..., 2, 2] == 1)):
        raise ValueError(f"a 3x3 K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got "
                         f"{kf.tolist()} (transposed?)")
    return xp.stack([k[..., 0, 0], k[..., 1, 1], k[..., 0, 2], k[..., 1, 2]], axis=-1)
  if k.shape[-1] != 4:
    raise ValueError(f"intrinsics must be [fx, fy, cx, cy] or 3x3, got shape {k.shape}")
  return k


def intrinsics_matrix(intrinsics: Any):
  """Returns the `(..., 3, 3)` camera matrix `K` for the given intrinsics."""
  k = intrinsics_vector(intrinsics)
  xp = array_namespace(k)
  fx, fy, cx, cy = (k[..., i] for i in range(4))
  zero, one = xp.zeros_like(fx), xp.ones_like(fx)
  rows = [xp.stack([fx, zero, cx], -1), xp.stack([zero, fy, cy], -1),
          xp.stack([zero, zero, one], -1)]
  return xp.stack(rows, axis=-2)


def scale_intrinsics(intrinsics: Any, scale_x: float, scale_y: float | None = None):
  """Intrinsics of the image resized by `(scale_x, scale_y)` (half-pixel resize)."""
  k = intrinsics_vector(intrinsics)
  xp = array_namespace(k)
  scale_y = scale_x if scale_y is None else scale_y
  return k * xp.asarray([scale_x, scale_y, scale_x, scale_y], dtype=k.dtype)


def project(points: Any, intrinsics: Any):
  """Projects camera-frame points to continuous pixel coordinates.

  Args:
    points: `(..., N, 3)` camera-frame points (Z > 0 in front of the camera).
    intrinsics: `(..., 4)` `[fx, fy, cx, cy]` (or a dict / 3x3 matrix).

  Returns:
    `(..., N, 2)` pixel coordinates `(u, v)`.
  """
  k = intrinsics_vector(intrinsics)
  xp = array_namespace(points, k)
  points = xp.asarray(points)
  k = xp.asarray(k)[..., None, :]
  z = points[..., 2]
  u = k[..., 0] * points[..., 0] / z + k[..., 2]
  v = k[..., 1] * points[..., 1] / z + k[..., 3]
  return xp.stack([u, v], axis=-1)


def unproject(pixels: Any, depth: Any, intrinsics: Any):
  """Lifts pixel coordinates with depth (camera Z) to camera-frame points.

  Args:
    pixels: `(..., N, 2)` continuous pixel coordinates `(u, v)`.
    depth: `(..., N)` depth along the camera Z axis (metres).
    intrinsics: `(..., 4)` `[fx, fy, cx, cy]` (or a dict / 3x3 matrix).

  Returns:
    `(..., N, 3)` camera-frame points.
  """
  k = intrinsics_vector(intrinsics)
  xp = array_namespace(pixels, depth, k)
  pixels, depth = xp.asarray(pixels), xp.asarray(depth)
  k = xp.asarray(k)[..., None, :]
  x = (pixels[..., 0] - k[..., 2]) / k[..., 0] * depth
  y = (pixels[..., 1] - k[..., 3]) / k[..., 1] * depth
  return xp.stack([x, y, depth], axis=-1)


def map_pixel_centre(index: Any, downscale: float = 1.0, alignment: str = "block") -> np.ndarray:
  """Image coordinates (float64) of the centres of map pixels with integer `index` (any
  shape; a column, a row, or `(..., 2)` `(col, row)` pairs: both axes follow one rule)."""
  shift = map_pixel_shift(downscale, alignment)
  return (np.asarray(index, np.float64) + (PIXEL_CENTER_OFFSET - shift)) * downscale


def map_pixel_centres_1d(count: int, downscale: float = 1.0,
                         alignment: str = "block") -> np.ndarray:
  """`(count,)` image coordinates of map pixel centres along one axis (float64)."""
  return map_pixel_centre(np.arange(count), downscale, alignment)


def pixel_centers(height: int, width: int, downscale: float = 1.0,
                  alignment: str = "block") -> np.ndarray:
  """Continuous image coordinates of the pixel centres of an `(h, w)` map.

  Args:
    height: map height in pixels.
    width: map width in pixels.
    downscale: image resolution / map resolution.
    alignment: how the map sits on the image grid (`MAP_ALIGNMENTS`; with
      `"block"` the map's pixel `(i, j)` covers image pixels
      `[d*j, d*(j+1)) x [d*i, d*(i+1))`).

  Returns:
    `(height, width, 2)` float64 array of `(u, v)` in full-image pixels.
  """
  u = map_pixel_centres_1d(width, downscale, alignment)
  v = map_pixel_centres_1d(height, downscale, alignment)
  uu, vv = np.meshgrid(u, v)
  return np.stack([uu, vv], axis=-1)


def pixel_index(pixels: Any) -> np.ndarray:
  """`(..., 2)` continuous `(u, v)` -> `(..., 2)` integer `(row, col)` containing it."""
  pixels = np.asarray(pixels)
  return np.stack([np.floor(pixels[..., 1]), np.floor(pixels[..., 0])], -1).astype(np.int64)


def intrinsics_from_fov(width: int, height: int, fov_x_degrees: float) -> np.ndarray:
  """Square-pixel intrinsics with the principal point at the image centre."""
  fx = 0.5 * width / np.tan(np.deg2rad(fov_x_degrees) / 2)
  return np.asarray([fx, fx, width / 2.0, height / 2.0], np.float64)


def roi_grid_centers(boxes: Any, output_size: int):
  """Continuous image coordinates of the cell centres of an RoI's output grid.

  The RoI grid convention shared by RoIAlign (`aligned=True`), the per-object
  training targets, the reprojection loss and the PnP head: an
  `output_size x output_size` grid over box `(x1, y1, x2, y2)` has cell
  `(i, j)` centred at `(x1 + (j + 0.5) * (x2 - x1) / S, y1 + (i + 0.5) * (y2 - y1) / S)`.

  Args:
    boxes: `(..., 4)` boxes `(x1, y1, x2, y2)` in image pixels; NumPy or JAX.
    output_size: grid side `S`.

  Returns:
    `(..., S, S, 2)` `(u, v)` of the cell centres.
  """
  xp = array_namespace(boxes)
  boxes = xp.asarray(boxes)
  steps = (xp.arange(output_size, dtype=boxes.dtype) + PIXEL_CENTER_OFFSET) / output_size
  x1, y1, x2, y2 = (boxes[..., k, None] for k in range(4))
  u = x1 + steps * (x2 - x1)  # (..., S)
  v = y1 + steps * (y2 - y1)
  shape = boxes.shape[:-1] + (output_size, output_size)
  uu = xp.broadcast_to(u[..., None, :], shape)
  vv = xp.broadcast_to(v[..., :, None], shape)
  return xp.stack([uu, vv], axis=-1)


def paste_roi_window(roi_map: Any, box: Any, height: int, width: int,
                     downscale: float = 1.0, alignment: str = "block"
                     ) -> tuple[slice, slice, np.ndarray]:
  """Resamples a map on an RoI grid onto the map pixels inside `box` only.

  The inverse of sampling on `roi_grid_centers`: every map pixel whose
  centre lies inside `box` (half-open: `x1 <= u < x2`, `y1 <= v < y2`) reads
  the RoI map bilinearly at its position on the grid (cell centres at
  `(j + 0.5) * w / S`, edges clamped). Those pixels form one rectangle, so
  the cost is the box's area, not the image's.

  Args:
    roi_map: `(S, S)` or `(S, S, C)` values on the RoI grid (NumPy).
    box: `(4,)` `(x1, y1, x2, y2)` in full-image pixels.
    height: output map height.
    width: output map width.
    downscale: image resolution / output map resolution.
    alignment: how the output map sits on the image grid (`MAP_ALIGNMENTS`).

  Returns:
    `(rows, cols, values)`: the slices of the output map inside the box and
    `values (h, w[, C])` float64 there (`h` or `w` is 0 for a box covering no
    pixel centre).
  """
  roi_map = np.asarray(roi_map, np.float64)
  squeeze = roi_map.ndim == 2
  if squeeze:
    roi_map = roi_map[..., None]
  size = roi_map.shape[0]
  x1, y1, x2, y2 = (float(b) for b in box)

  def pixel_range(lo, hi, count):
    # Indices n whose centre c_n (image pixels) has lo <= c_n < hi, and those centres.
    centres = map_pixel_centres_1d(count, downscale, alignment)
    index = np.flatnonzero((centres >= lo) & (centres < hi))
    if hi <= lo or not index.size:
      return slice(0, 0), centres[:0]
    return slice(int(index[0]), int(index[-1]) + 1), centres[index]

  rows, v = pixel_range(y1, y2, height)
  cols, u = pixel_range(x1, x2, width)
  if not len(u) or not len(v):
    empty = np.zeros((len(v), len(u), roi_map.shape[-1]))
    return rows, cols, (empty[..., 0] if squeeze else empty)

  def weights(coords, lo, hi):
    g = np.clip((coords - lo) / (hi - lo) * size - PIXEL_CENTER_OFFSET, 0, size - 1)
    i0 = np.floor(g).astype(np.int64)
    i1 = np.minimum(i0 + 1, size - 1)
    return i0, i1, g - i0

  c0, c1, fc = weights(u, x1, x2)
  r0, r1, fr = weights(v, y1, y2)
  # Separable: along the columns on the S grid rows first (S x w), then along the rows:
  # two gathers of the window instead of four, with the same operations in the same order.
  along_cols = roi_map[:, c0] * (1 - fc)[None, :, None] + roi_map[:, c1] * fc[None, :, None]
  values = along_cols[r0] * (1 - fr)[:, None, None] + along_cols[r1] * fr[:, None, None]
  return rows, cols, (values[..., 0] if squeeze else values)


def paste_roi_map(roi_map: Any, box: Any, height: int, width: int,
                  downscale: float = 1.0, alignment: str = "block"):
  """`paste_roi_window` written into a whole `(height, width)` map.

  Args: as `paste_roi_window`.

  Returns:
    `(values, inside)`: `(height, width[, C])` float array (0 outside the
    box) and `(height, width)` bool, True for pixels whose centre is inside.
  """
  rows, cols, window = paste_roi_window(roi_map, box, height, width, downscale, alignment)
  out = np.zeros((height, width) + window.shape[2:], np.float64)
  inside = np.zeros((height, width), bool)
  out[rows, cols] = window
  inside[rows, cols] = True
  return out, inside


def paste_instances(mask_probs: Any, nocs: Any, boxes: Any, object_ids: Any, height: int,
                    width: int, downscale: float = 1.0, mask_threshold: float = 0.5,
                    alignment: str = "block"):
  """Per-box RoI predictions -> one image's NOCS and instance maps.

  Each box's mask probability and NOCS are pasted with `paste_roi_window`; a
  pixel belongs to the box with the highest probability above
  `mask_threshold` (the rule of the eval loop, `predict` and the release
  folders they write).

  Args:
    mask_probs: `(R, S, S)` mask probabilities on the RoI grids.
    nocs: `(R, S, S, 3)` NOCS on the RoI grids.
    boxes: `(R, 4)` boxes in full-image pixels.
    object_ids: `(R,)` ids written into the instance map (1..65534).
    height: output map height.
    width: output map width.
    downscale: image resolution / map resolution.
    mask_threshold: a pixel is foreground where its probability is strictly above this.
    alignment: how the output map sits on the image grid (`MAP_ALIGNMENTS`).

  Returns:
    `(nocs (h, w, 3) float64, instances (h, w) uint16)`, 0 = background.
  """
  best = np.full((height, width), float(mask_threshold))
  nocs_map = np.zeros((height, width, 3))
  instances = np.zeros((height, width), np.uint16)
  for prob_roi, nocs_roi, box, object_id in zip(mask_probs, nocs, boxes, object_ids):
    # Only the box's window is touched: cost ~ box area (a 6000 x 4000 image with a few
    # boxes took seconds per box when every box was pasted onto a whole-image array).
    # Probability and NOCS share the box's window and weights: pasted as one 4-channel map.
    rows, cols, window = paste_roi_window(
        np.concatenate([np.asarray(prob_roi)[..., None], nocs_roi], -1), box, height, width,
        downscale, alignment)
    prob, values = window[..., 0], window[..., 1:]
    wins = prob > best[rows, cols]
    best[rows, cols][wins] = prob[wins]
    nocs_map[rows, cols][wins] = values[wins]
    instances[rows, cols][wins] = int(object_id)
  return nocs_map, instances
