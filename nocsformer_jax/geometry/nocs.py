"""NOCS <-> camera coordinates (paper eq. 1), with the one normalisation switch.

`n = R^T (x_cam - t) / scale + 0.5`, where `scale = ||size||_2` for the
`"diagonal"` normalisation (default, the paper's unit-diagonal box) or
`scale = size` (element-wise) for `"per_axis"` (every extent maps to [0, 1]).
Under `"diagonal"` a box with extents `s` spans `0.5 ± s / (2 ||s||)` in NOCS.
"""

from typing import Any

from nocsformer_jax.geometry._array import array_namespace

NORMALIZATIONS = ("diagonal", "per_axis")


def nocs_scale(size: Any, normalization: str = "diagonal"):
  """`(..., 3)` size -> the divisor: `(..., 1)` diagonal or `(..., 3)` extents."""
  xp = array_namespace(size)
  size = xp.asarray(size)
  if normalization == "diagonal":
    return xp.linalg.norm(size, axis=-1, keepdims=True)
  if normalization == "per_axis":
    return size
  if normalization == "auto":  # data.conventions.AUTO (not imported: geometry depends on nothing).
    raise ValueError("NOCS normalization 'auto' is resolved from the prepared dataset "
                     "before use (input_pipeline.with_data_conventions); pass 'diagonal' or "
                     "'per_axis' where no dataset is read")
  raise ValueError(f"unknown NOCS normalization {normalization!r}; expected one of {NORMALIZATIONS}")


def nocs_from_camera(points: Any, rotation: Any, translation: Any, size: Any,
                     normalization: str = "diagonal"):
  """Camera-frame points -> NOCS.

  Args:
    points: `(..., N, 3)` camera-frame points.
    rotation: `(..., 3, 3)` object->camera rotation.
    translation: `(..., 3)` box centre in the camera frame.
    size: `(..., 3)` full box extents along object X, Y, Z.
    normalization: `"diagonal"` or `"per_axis"`.

  Returns:
    `(..., N, 3)` NOCS coordinates (the box interior maps into [0, 1]^3).
  """
  xp = array_namespace(points, rotation, translation, size)
  points, rotation = xp.asarray(points), xp.asarray(rotation)
  translation, size = xp.asarray(translation), xp.asarray(size)
  local = (points - translation[..., None, :]) @ rotation  # = R^T (x - t), row-wise
  return local / nocs_scale(size, normalization)[..., None, :] + 0.5


def camera_from_nocs(nocs: Any, rotation: Any, translation: Any, size: Any,
                     normalization: str = "diagonal"):
  """NOCS -> camera-frame points; the inverse of `nocs_from_camera`.

  Args:
    nocs: `(..., N, 3)` NOCS coordinates.
    rotation: `(..., 3, 3)`; translation: `(..., 3)`; size: `(..., 3)`.
    normalization: `"diagonal"` or `"per_axis"`.

  Returns:
    `(..., N, 3)` camera-frame points.
  """
  xp = array_namespace(nocs, rotation, translation, size)
  nocs, rotation = xp.asarray(nocs), xp.asarray(rotation)
  translation, size = xp.asarray(translation), xp.asarray(size)
  local = (nocs - 0.5) * nocs_scale(size, normalization)[..., None, :]
  return local @ xp.swapaxes(rotation, -1, -2) + translation[..., None, :]


def object_from_nocs(nocs: Any, size: Any, normalization: str = "diagonal"):
  """NOCS -> metric points in the object frame (centred at the box centre)."""
  xp = array_namespace(nocs, size)
  return (xp.asarray(nocs) - 0.5) * nocs_scale(size, normalization)[..., None, :]
