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


def convert_nocs(nocs: Any, size: Any, source: str, target: str):
  """NOCS of one normalisation as the other's, for the same box.

  `(nocs - 0.5) * nocs_scale(size, source) / nocs_scale(size, target) + 0.5`, and
  `nocs` itself when `source == target` (bit for bit).

  Args:
    nocs: `(..., N, 3)` (or `(..., 3)` with `size` of the same leading shape).
    size: `(..., 3)` box extents.
    source, target: `"diagonal"` or `"per_axis"`.
  """
  xp = array_namespace(nocs)
  nocs = xp.asarray(nocs)
  if source == target:
    nocs_scale(size, source)  # Checks the name.
    return nocs
  ratio = nocs_scale(size, source) / nocs_scale(size, target)  # (..., 3)
  if nocs.ndim > xp.asarray(size).ndim:
    ratio = ratio[..., None, :]
  return (nocs - 0.5) * ratio + 0.5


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


def z_turns(num_turns: int):
  """`(K, 3, 3)` float64 rotations about the object +Z (up) axis by `2 pi k / K`.

  `k = 0` is exactly the identity and, for even `K`, `k = K / 2` exactly the half
  turn, so a symmetry group's hypotheses (`data.categories.symmetry_turn_mask`)
  include the label itself bit for bit.
  """
  import numpy as np  # pylint: disable=g-import-not-at-top
  if num_turns < 1:
    raise ValueError(f"z_turns needs num_turns >= 1, got {num_turns}")
  angles = 2 * np.pi * np.arange(num_turns) / num_turns
  c, s = np.cos(angles), np.sin(angles)
  c[0], s[0] = 1.0, 0.0
  if num_turns % 2 == 0:
    c[num_turns // 2], s[num_turns // 2] = -1.0, 0.0
  turns = np.zeros((num_turns, 3, 3))
  turns[:, 0, 0], turns[:, 0, 1], turns[:, 1, 0], turns[:, 1, 1] = c, -s, s, c
  turns[:, 2, 2] = 1.0
  return turns


def turn_nocs(nocs: Any, turn: Any):
  """The NOCS of the same surface points labelled in an object frame turned by `turn`.

  For a symmetry `g` of the object (a rotation about +Z that maps the shape onto
  itself), the label `(R, n)` and the label `(R g^T, 0.5 + g (n - 0.5))` describe
  the same object: camera points `R (n - 0.5) s + t` are unchanged. This is the NOCS
  half, exact under the diagonal normalisation and under per-axis for any half turn
  or equal X / Y extents (which a Z-symmetric shape has); the pose half is
  `rotation @ turn^T`.

  Args:
    nocs: `(..., 3)` NOCS.
    turn: `(..., 3, 3)` rotation(s), broadcast against `nocs`'s leading axes.

  Returns:
    `(..., 3)` turned NOCS.
  """
  xp = array_namespace(nocs, turn)
  nocs, turn = xp.asarray(nocs), xp.asarray(turn)
  return xp.einsum("...ij,...j->...i", turn.astype(nocs.dtype), nocs - 0.5) + 0.5
