"""The overlay draws where `project` says; PLY files read back with plyfile."""

import numpy as np
import plyfile

from nocsformer_jax import geometry
from nocsformer_jax import visualization

K = np.array([300.0, 300.0, 80.0, 60.0])


def test_box_corners_land_where_project_says():
  rotation = geometry.axis_angle_to_matrix([0.2, 1.0, 0.1], 0.6)
  translation, size = np.array([0.1, -0.05, 3.0]), np.array([0.8, 0.5, 0.6])
  blank = np.zeros((120, 160, 3), np.uint8)
  drawn = visualization.draw_box(blank, rotation, translation, size, K, color=(255, 255, 255),
                                 front_color=(255, 255, 255), corner_radius=0)
  uv = geometry.project(geometry.box_corners(rotation, translation, size), K)
  for row, col in geometry.pixel_index(uv):
    # The pixel containing each projected corner is painted (edges end there).
    assert drawn[row, col].any(), (row, col)
  # Far from every edge nothing is drawn.
  assert not drawn[0:5, 0:5].any()


def test_corner_dot_is_centred_on_its_pixel():
  # A corner whose projection is exactly a pixel centre gets that pixel.
  rotation, size = np.eye(3), np.array([0.2, 0.2, 0.2])
  translation = np.array([0.0, 0.0, 3.0])
  corners = geometry.box_corners(rotation, translation, size)
  uv0 = geometry.project(corners[:1], K)[0]
  # Shift the principal point so corner 0 lands on the centre of (40, 50).
  k = K.copy()
  k[2] += 50.5 - uv0[0]
  k[3] += 40.5 - uv0[1]
  drawn = visualization.draw_box(np.zeros((120, 160, 3), np.uint8), rotation, translation, size,
                                 k, corner_radius=0)
  assert drawn[40, 50].any()
  assert not drawn[38, 48].any()


def test_overlay_and_axes():
  image = np.full((20, 20, 3), 100, np.uint8)
  nocs = np.zeros((20, 20, 3))
  nocs[..., 0] = 1.0
  mask = np.zeros((20, 20), bool)
  mask[5:10, 5:10] = True
  out = visualization.overlay_nocs(image, nocs, mask, alpha=1.0)
  np.testing.assert_array_equal(out[5, 5], [255, 0, 0])
  np.testing.assert_array_equal(out[0, 0], [100, 100, 100])
  axes = visualization.draw_axes(np.zeros((120, 160, 3), np.uint8), np.eye(3),
                                 np.array([0, 0, 3.0]), 0.3, K)
  # Object +X is camera +X: the red axis runs right from the centre pixel.
  row, col = geometry.pixel_index(geometry.project(np.array([[0.15, 0, 3.0]]), K))[0]
  np.testing.assert_array_equal(axes[row, col], [255, 0, 0])


def test_write_ply_reads_back(tmp_path):
  points = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
  colors = visualization.nocs_to_rgb(np.random.default_rng(1).uniform(size=(50, 3)))
  visualization.write_ply(tmp_path / "cloud.ply", points, colors)
  data = plyfile.PlyData.read(str(tmp_path / "cloud.ply"))["vertex"]
  np.testing.assert_array_equal(np.stack([data["x"], data["y"], data["z"]], -1), points)
  np.testing.assert_array_equal(np.stack([data["red"], data["green"], data["blue"]], -1), colors)


def test_tile():
  grid = visualization.tile([np.zeros((4, 5, 3), np.uint8)] * 5, columns=2)
  assert grid.shape == (12, 10, 3)


def test_draw_box2d_outlines_the_pixels_containing_the_edges():
  blank = np.zeros((60, 80, 3), np.uint8)
  drawn = visualization.draw_box2d(blank, [10.3, 20.0, 50.0, 40.7], color=(1, 2, 3))
  # Edges at x = 10.3 (pixel col 10), x = 50.0 (last col inside: 49), y = 20.0 (row 20),
  # y = 40.7 (row 40).
  painted = np.argwhere(drawn.any(-1))
  assert set(painted[:, 1]) == set(range(10, 50))
  assert set(painted[:, 0]) == set(range(20, 41))
  for row, col in ((20, 30), (40, 30), (30, 10), (30, 49), (20, 10), (40, 49)):
    np.testing.assert_array_equal(drawn[row, col], [1, 2, 3])
  assert not drawn[21:40, 11:49].any()  # Inside stays untouched.
  # The whole-image box (0, 0, W, H) outlines the border pixels.
  full = visualization.draw_box2d(blank, [0, 0, 80, 60], color=(9, 9, 9))
  assert full[0].all() and full[59].all() and full[:, 0].all() and full[:, 79].all()
  assert not full[1:59, 1:79].any()
  # Degenerate and non-finite boxes draw nothing.
  assert not visualization.draw_box2d(blank, [5, 5, 5, 9]).any()
  assert not visualization.draw_box2d(blank, [np.nan, 5, 9, 9]).any()


def test_comparison_figure_is_labelled_upscaled_and_draws_where_project_says(tmp_path):
  image = np.full((120, 160, 3), 90, np.uint8)
  rotation = geometry.axis_angle_to_matrix([0.2, 1.0, 0.1], 0.6)
  obj = {"rotation": rotation, "translation": np.array([0.1, -0.05, 3.0]),
         "size": np.array([0.8, 0.5, 0.6]), "object_id": 7, "category": "car"}
  nocs = np.zeros((120, 160, 3))
  mask = np.zeros((120, 160), bool)
  figure = visualization.comparison_figure(image, K, ([obj], nocs, mask), ([obj], nocs, mask),
                                           {7: "car 0.42"})
  factor = 5  # ceil(512 / 120).
  assert figure.shape == (30 + 120 * factor + 52, 3 * 160 * factor, 3)
  panel_w = 160 * factor
  body = figure[30:30 + 120 * factor]
  # The input panel is the image, upscaled, untouched.
  assert np.all(body[:, :panel_w] == 90)
  # The boxes are drawn at the upscaled intrinsics: each corner's pixel (x5) is painted
  # in the prediction and in the ground-truth panel.
  uv = geometry.project(geometry.box_corners(obj["rotation"], obj["translation"], obj["size"]),
                        K * factor)
  for panel in (1, 2):
    for row, col in geometry.pixel_index(uv):
      assert np.any(body[row, panel * panel_w + col] != 90), (panel, row, col)
  # Headers and the legend are drawn (text pixels on the dark bars).
  assert (figure[:30] > 200).any() and (figure[-52:] > 200).any()
  # Each panel's header differs (three titles).
  headers = [figure[:30, k * panel_w:(k + 1) * panel_w] for k in range(3)]
  assert not np.array_equal(headers[1], headers[2])
  visualization.write_png(tmp_path / "f.png", figure)
  np.testing.assert_array_equal(visualization.read_png(tmp_path / "f.png"), figure)
