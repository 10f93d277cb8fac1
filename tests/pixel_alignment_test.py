"""Pixel alignment end to end: OpenCV intrinsics in the files, maps of either rule.

A release whose metadata holds OpenCV-convention intrinsics (pixel (i, j)
centred at (j, i)) and whose maps are block-centred or `[::d]` subsamples at
downscales 1, 2 and 4 must be read exactly: the RoI targets,
the maps pasted back from the RoI grid and the reprojection residual all have
zero mean offset. The maps here are built by hand from a fronto-parallel plane
(NOCS is then affine in the pixel coordinates, so bilinear resampling is exact
and any offset is the convention's), with the pixel centres written out in the
test itself, not taken from the library.
"""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax import input_pipeline
from nocsformer_jax import losses
from nocsformer_jax.data import release
from nocsformer_jax.data import synthetic
from nocsformer_jax.data import validation

H, W = 96, 128
S = 28  # RoI output grid.
OPENCV_K = {"fx": 110.0, "fy": 104.0, "cx": 61.3, "cy": 45.8}  # As a calibration gives it.
PLANE_DEPTH = 3.0
BOX = np.asarray([21.3, 17.6, 93.1, 71.9])  # Inside the image and the plane.
OBJECT_ID = 7


def _release_entry(downscale: float) -> dict:
  # A 6 x 6 x 0.5 m box, identity pose, its -Z face the plane Z = PLANE_DEPTH: the
  # whole image sees that face.
  return {"image_name": "a.png", "omninocs_name": f"synthetic/val/d{downscale:g}",
          "nocs_image_downscale": downscale, "intrinsics": OPENCV_K, "image_size": [H, W],
          "objects": [{"object_id": OBJECT_ID, "category": "car",
                       "rotation": np.eye(3).tolist(),
                       "translation": [0.0, 0.0, PLANE_DEPTH + 0.25],
                       "size": [6.0, 6.0, 0.5]}]}


def _hand_maps(frame: release.Frame, alignment: str) -> tuple[np.ndarray, np.ndarray]:
  """Maps whose pixel (i, j) holds the NOCS of the plane point seen at its centre.

  The centre in OpenCV image coordinates (image pixel (i, j) at (j, i)):
  block-centred maps d j + (d - 1) / 2; subsampled maps d j.
  """
  d = frame.nocs_image_downscale
  h, w = int(H // d), int(W // d)
  first = (d - 1) / 2 if alignment == "block" else 0.0
  u = d * np.arange(w) + first
  v = d * np.arange(h) + first
  uu, vv = np.meshgrid(u, v)
  k = OPENCV_K
  points = np.stack([(uu - k["cx"]) / k["fx"] * PLANE_DEPTH,
                     (vv - k["cy"]) / k["fy"] * PLANE_DEPTH,
                     np.full_like(uu, PLANE_DEPTH)], -1)
  obj = frame.objects[0]
  nocs = geometry.nocs_from_camera(points.reshape(-1, 3), obj.rotation, obj.translation,
                                   obj.size, "diagonal").reshape(h, w, 3)
  raw = release.raw_from_nocs(nocs, np.ones((h, w), bool))
  return raw, np.full((h, w), OBJECT_ID, np.uint16)


def _params(alignment: str) -> input_pipeline.Params:
  return input_pipeline.Params(
      image_size=W, max_instances=2, roi_output_size=S, scale_range=(1.0, 1.0),
      shuffle_buffer=1, seed=0, map_alignment=alignment)


def _targets(frame, raw, instances, alignment):
  obj = frame.objects[0]
  out = input_pipeline.compute_targets_tf(
      intrinsics=frame.intrinsics, downscale=frame.nocs_image_downscale, nocs_raw=raw,
      instances=instances, category=np.zeros(1, np.int32),
      object_id=np.asarray([obj.object_id]), rotation=obj.rotation[None],
      translation=obj.translation[None], size=obj.size[None], box2d=BOX[None],
      has_mask=np.ones(1, bool), scale=(1.0, 1.0), offset=(0.0, 0.0),
      visible=(float(W), float(H)), params=_params(alignment))
  return {k: np.asarray(v) for k, v in out.items()}


def _offset_of_nocs(nocs, uv, frame):
  """Mean (projected NOCS point - where it should be), image pixels, float64."""
  obj = frame.objects[0]
  points = geometry.camera_from_nocs(np.asarray(nocs, np.float64).reshape(-1, 3), obj.rotation,
                                     obj.translation, obj.size, "diagonal")
  return (geometry.project(points, frame.intrinsics) - uv.reshape(-1, 2)).mean(0)


def _frame(downscale):
  return release.frame_from_json(json.loads(json.dumps(_release_entry(downscale))),
                                 "synthetic", "val")


CASES = [(d, a) for d in (1.0, 2.0, 4.0) for a in geometry.MAP_ALIGNMENTS]


@pytest.mark.parametrize("downscale,alignment", CASES)
def test_roi_targets_pasted_maps_and_reprojection_have_zero_offset(downscale, alignment):
  frame = _frame(downscale)
  raw, instances = _hand_maps(frame, alignment)
  grid = geometry.roi_grid_centers(BOX, S)  # (S, S, 2) image pixels (scale 1, no crop).
  t = _targets(frame, raw, instances, alignment)
  assert t["nocs_valid"][0].all()
  offset = _offset_of_nocs(t["nocs"][0], grid, frame)
  assert np.abs(offset).max() <= 1e-3, offset

  # Pasted back onto the map grid: the map pixels between the outermost RoI cell
  # centres (beyond them pasting clamps to the edge cells).
  rows, cols, values = geometry.paste_roi_window(t["nocs"][0], BOX, raw.shape[0], raw.shape[1],
                                                 downscale, alignment)
  d = downscale
  first = (d - 1) / 2 if alignment == "block" else 0.0
  u = d * np.arange(raw.shape[1])[cols] + first + 0.5  # OpenCV centre -> the library's.
  v = d * np.arange(raw.shape[0])[rows] + first + 0.5
  uu, vv = np.meshgrid(u, v)
  cell_w, cell_h = (BOX[2] - BOX[0]) / S, (BOX[3] - BOX[1]) / S
  hull = ((uu >= BOX[0] + cell_w / 2) & (uu <= BOX[2] - cell_w / 2) &
          (vv >= BOX[1] + cell_h / 2) & (vv <= BOX[3] - cell_h / 2))
  assert hull.sum() > 20
  offset = _offset_of_nocs(values[hull], np.stack([uu, vv], -1)[hull], frame)
  assert np.abs(offset).max() <= 1e-3, offset

  # The reprojection residual of the targets themselves (the loss, in pixels).
  per_instance, _ = losses.reprojection_loss(
      jnp.asarray(t["nocs"])[None], jnp.full((1, 2, S, S), 30.0), jnp.asarray(t["boxes"])[None],
      jnp.asarray(t["intrinsics"])[None], jnp.asarray(t["rotation"])[None],
      jnp.asarray(t["translation"])[None], jnp.asarray(t["size"])[None],
      jnp.asarray(t["box_valid"])[None])
  # A mean of norms: the maps' uint16 quantisation does not cancel in it. One step of NOCS
  # (diagonal / 65535 metres on the plane) is ~4.8e-3 px here; a misreading is >= 0.5 px.
  step_px = OPENCV_K["fx"] / PLANE_DEPTH * np.linalg.norm(frame.objects[0].size) / 65535
  assert float(per_instance[0, 0]) <= step_px


@pytest.mark.parametrize("downscale", [2.0, 4.0])
def test_reading_maps_with_the_other_rule_is_off_by_half_the_block(downscale):
  # The control: the same targets under the wrong rule are off by (d - 1) / 2 px.
  frame = _frame(downscale)
  raw, instances = _hand_maps(frame, "subsample")
  t = _targets(frame, raw, instances, "block")
  offset = _offset_of_nocs(t["nocs"][0][t["nocs_valid"][0]],
                           geometry.roi_grid_centers(BOX, S)[t["nocs_valid"][0]], frame)
  np.testing.assert_allclose(offset, -(downscale - 1) / 2, atol=1e-3)


def test_intrinsics_read_unconverted_would_be_half_a_pixel_off():
  # The control for the boundary: the OpenCV numbers taken as the library's.
  frame = _frame(1.0)
  raw, instances = _hand_maps(frame, "block")
  naive = release.Frame(**{**frame.__dict__,
                           "intrinsics": geometry.intrinsics_vector(OPENCV_K)})
  t = _targets(naive, raw, instances, "block")
  offset = _offset_of_nocs(t["nocs"][0], geometry.roi_grid_centers(BOX, S), naive)
  np.testing.assert_allclose(offset, [-0.5, -0.5], atol=1e-3)  # The issue's -0.5 px.


@pytest.mark.parametrize("downscale,alignment", CASES)
def test_validator_measures_the_rule_of_rendered_releases(tmp_path, downscale, alignment):
  root = synthetic.generate_release(tmp_path, {"val": 3}, (72, 72), seed=3,
                                    nocs_downscale=downscale, map_alignment=alignment,
                                    write_depth=False)
  report = validation.validate_release(root)
  assert report.ok, report.format()
  tally = report.subset_alignment[synthetic.SUBSET]
  expected = 0.0 if alignment == "block" else -(downscale - 1) / 2
  np.testing.assert_allclose(tally.mean_offset(downscale), [expected] * 2, atol=1e-3)
  assert tally.convention == (alignment if downscale > 1 else "block")
  assert "map pixel alignment" in report.format()
