"""Projection, unprojection and the pixel-centre convention."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax import geometry

K = np.array([500.0, 400.0, 320.0, 240.0])


def test_projected_point_lands_in_the_pixel_the_convention_says():
  # The centre of pixel (row 10, col 20) is (20.5, 10.5); a point on the ray
  # through it projects there and lands in that pixel.
  uv = np.array([[20.5, 10.5]])
  point = geometry.unproject(uv, np.array([3.0]), K)
  np.testing.assert_allclose(point, [[(20.5 - 320) / 500 * 3, (10.5 - 240) / 400 * 3, 3]])
  projected = geometry.project(point, K)
  np.testing.assert_allclose(projected, uv)
  np.testing.assert_array_equal(geometry.pixel_index(projected), [[10, 20]])
  # Pixel edges: u = 21.0 belongs to column 21, not 20.
  np.testing.assert_array_equal(geometry.pixel_index([[21.0, 10.99]]), [[10, 21]])
  centers = geometry.pixel_centers(480, 640)
  np.testing.assert_allclose(centers[10, 20], [20.5, 10.5])


def test_project_by_hand():
  # u = fx X / Z + cx, v = fy Y / Z + cy.
  np.testing.assert_allclose(geometry.project(np.array([[1.0, -2.0, 4.0]]), K),
                             [[500 / 4 + 320, -800 / 4 + 240]])


def test_round_trip_batched_and_jax():
  rng = np.random.default_rng(0)
  points = rng.normal(size=(2, 30, 3)) + [0, 0, 6]
  ks = np.stack([K, K * 1.5])
  uv = geometry.project(points, ks)
  np.testing.assert_allclose(geometry.unproject(uv, points[..., 2], ks), points, atol=1e-10)
  uv_jax = geometry.project(jnp.asarray(points), jnp.asarray(ks))
  np.testing.assert_allclose(np.asarray(uv_jax), uv, rtol=1e-5)


def test_intrinsics_forms_agree():
  as_dict = dict(zip(("fx", "fy", "cx", "cy"), K))
  matrix = geometry.intrinsics_matrix(K)
  np.testing.assert_allclose(matrix, [[500, 0, 320], [0, 400, 240], [0, 0, 1]])
  np.testing.assert_allclose(geometry.intrinsics_vector(as_dict), K)
  np.testing.assert_allclose(geometry.intrinsics_vector(matrix), K)
  with pytest.raises(ValueError, match="intrinsics"):
    geometry.intrinsics_vector(np.ones(5))


def test_scaled_intrinsics_follow_resized_pixels():
  # Under the half-pixel convention, pixel (i, j)'s centre at resolution s
  # times larger is at s * (j + 0.5); a 3D point keeps its relative position.
  point = np.array([[0.3, -0.2, 2.0]])
  uv = geometry.project(point, K)
  uv2 = geometry.project(point, geometry.scale_intrinsics(K, 2.0))
  np.testing.assert_allclose(uv2, 2 * uv)
  downscaled = geometry.pixel_centers(2, 3, downscale=4.0)
  np.testing.assert_allclose(downscaled[1, 2], [4 * 2.5, 4 * 1.5])


def test_roi_grid_centers():
  grid = geometry.roi_grid_centers(np.array([10.0, 20.0, 18.0, 24.0]), 4)
  assert grid.shape == (4, 4, 2)
  # Cell (i, j) centre: x1 + (j + .5) * w / S, y1 + (i + .5) * h / S.
  np.testing.assert_allclose(grid[0, 0], [11.0, 20.5])
  np.testing.assert_allclose(grid[3, 1], [13.0, 23.5])
  # A full-image box with S = image size gives exactly the pixel centres.
  np.testing.assert_allclose(geometry.roi_grid_centers(np.array([0.0, 0.0, 5.0, 5.0]), 5),
                             geometry.pixel_centers(5, 5))


def test_intrinsics_from_fov():
  k = geometry.intrinsics_from_fov(640, 480, 90.0)
  np.testing.assert_allclose(k, [320, 320, 320, 240])


def test_paste_roi_map_inverts_grid_sampling():
  # A map that is linear in image coordinates, sampled at the RoI cell
  # centres, pastes back to the same linear function at pixel centres
  # (bilinear is exact for linear functions away from the clamped border).
  box = np.array([4.0, 2.0, 20.0, 14.0])
  grid = geometry.roi_grid_centers(box, 8)
  roi_map = np.stack([grid[..., 0] * 0.5, grid[..., 1] * 2.0 + 1.0], -1)
  values, inside = geometry.paste_roi_map(roi_map, box, 16, 24)
  centers = geometry.pixel_centers(16, 24)
  # Pixel centres inside the box: cols 4..19, rows 2..13.
  assert inside.sum() == 16 * 12
  assert inside[2, 4] and inside[13, 19] and not inside[1, 4] and not inside[2, 20]
  interior = inside & (centers[..., 0] > 5) & (centers[..., 0] < 19) & (
      centers[..., 1] > 3) & (centers[..., 1] < 13)
  np.testing.assert_allclose(values[interior, 0], centers[interior, 0] * 0.5, atol=1e-12)
  np.testing.assert_allclose(values[interior, 1], centers[interior, 1] * 2 + 1, atol=1e-12)
  assert np.all(values[~inside] == 0)


def test_paste_roi_map_at_downscale_and_degenerate_box():
  values, inside = geometry.paste_roi_map(np.ones((4, 4)), [0, 0, 8, 8], 8, 8, downscale=2.0)
  # At downscale 2 the 8x8 image box covers map pixels 0..3.
  assert inside[:4, :4].all() and inside.sum() == 16
  np.testing.assert_allclose(values[inside], 1.0)
  _, inside = geometry.paste_roi_map(np.ones((4, 4)), [5, 5, 5, 9], 8, 8)
  assert not inside.any()


def test_paste_roi_map_box_is_half_open():
  # A box is the half-open region [x1, x2) x [y1, y2), like a pixel (module
  # docstring): a pixel centre exactly on the left/top edge is inside, one on
  # the right/bottom edge is not. Pixel centres of a 4 x 4 map are 0.5 .. 3.5.
  _, inside = geometry.paste_roi_map(np.ones((2, 2)), [0.5, 0.5, 2.5, 2.5], 4, 4)
  expected = np.zeros((4, 4), bool)
  expected[:2, :2] = True  # Centres 0.5 and 1.5; 2.5 lies on the edge.
  np.testing.assert_array_equal(inside, expected)
  # So boxes that share an edge split the pixels: each pixel is in exactly one.
  for a, b in (([0, 0, 2.5, 4], [2.5, 0, 4, 4]), ([0, 0, 4, 1.5], [0, 1.5, 4, 4])):
    _, in_a = geometry.paste_roi_map(np.ones((2, 2)), a, 4, 4)
    _, in_b = geometry.paste_roi_map(np.ones((2, 2)), b, 4, 4)
    np.testing.assert_array_equal(in_a.astype(int) + in_b, np.ones((4, 4), int))
  # At downscale 2 the map pixel centres are at image 1 and 3; 3 is on the edge.
  _, inside = geometry.paste_roi_map(np.ones((2, 2)), [0, 0, 3, 3], 2, 2, downscale=2.0)
  np.testing.assert_array_equal(inside, [[True, False], [False, False]])


def test_paste_instances_probability_at_the_threshold_is_background():
  # "Highest probability above mask_threshold": strictly above, the same rule
  # as predict's `mask = prob > mask_threshold`. A probability equal to the
  # threshold leaves the pixel background; one just above takes it.
  nocs = np.full((2, 4, 4, 3), 0.3)
  boxes = np.array([[0, 0, 4, 4], [4, 0, 8, 4]], np.float64)
  for threshold in (0.5, 0.25):
    probs = np.stack([np.full((4, 4), threshold), np.full((4, 4), np.nextafter(threshold, 1))])
    _, ids = geometry.paste_instances(probs, nocs, boxes, [5, 7], 4, 8,
                                      mask_threshold=threshold)
    np.testing.assert_array_equal(ids[:, :4], 0)
    np.testing.assert_array_equal(ids[:, 4:], 7)

def test_paste_instances_highest_probability_wins():
  # Two overlapping boxes with constant probabilities 0.9 and 0.7 and
  # constant NOCS: the overlap goes to the first, pixels below 0.5 stay 0.
  probs = np.stack([np.full((4, 4), 0.9), np.full((4, 4), 0.7), np.full((4, 4), 0.4)])
  nocs = np.stack([np.full((4, 4, 3), 0.1), np.full((4, 4, 3), 0.2), np.full((4, 4, 3), 0.3)])
  boxes = np.array([[0, 0, 6, 6], [4, 4, 10, 10], [0, 8, 2, 10]], np.float64)
  values, ids = geometry.paste_instances(probs, nocs, boxes, [5, 7, 9], 10, 10)
  assert ids[5, 5] == 5 and ids[7, 7] == 7 and ids[0, 0] == 5
  assert ids[9, 0] == 0 and ids[9, 9] == 7  # Box 3 is below the threshold.
  np.testing.assert_allclose(values[5, 5], 0.1)
  np.testing.assert_allclose(values[7, 7], 0.2)
  assert (ids == 0).sum() == 100 - 36 - 36 + 4


def test_intrinsics_vector_refuses_a_k_that_is_not_pinhole():
  k = np.array([[500.0, 0.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]])
  np.testing.assert_array_equal(geometry.intrinsics_vector(k), [500, 480, 320, 240])
  np.testing.assert_array_equal(geometry.intrinsics_vector(np.stack([k, k]))[1],
                                [500, 480, 320, 240])
  for bad in (k.T, k * 2, np.array([[500.0, 3.0, 320.0], [0.0, 480.0, 240.0], [0, 0, 1]])):
    with pytest.raises(ValueError, match=r"\(transposed\?\)"):
      geometry.intrinsics_vector(bad)
  with pytest.raises(ValueError, match="transposed"):
    geometry.intrinsics_vector(np.stack([k, k.T]))  # One bad camera of a batch.
  # Traced JAX values cannot be checked; they pass through as before.
  got = jax.jit(geometry.intrinsics_vector)(jnp.asarray(k, jnp.float32))
  np.testing.assert_allclose(got, [500, 480, 320, 240])


def test_paste_roi_window_is_the_inside_rectangle_of_the_whole_map():
  roi_map = np.random.default_rng(3).random((5, 5, 3))
  box = [3.2, 1.7, 17.9, 11.4]
  rows, cols, window = geometry.paste_roi_window(roi_map, box, 12, 20, downscale=1.0)
  # Centres j + 0.5 in [3.2, 17.9): columns 3..17; i + 0.5 in [1.7, 11.4): rows 2..10.
  assert (rows, cols) == (slice(2, 11), slice(3, 18)) and window.shape == (9, 15, 3)
  values, inside = geometry.paste_roi_map(roi_map, box, 12, 20)
  np.testing.assert_array_equal(values[rows, cols], window)
  assert inside[rows, cols].all() and inside.sum() == 9 * 15
  assert not values[~inside].any()
  rows, cols, window = geometry.paste_roi_window(roi_map, [5.6, 1, 5.9, 4], 12, 20)
  assert window.shape == (3, 0, 3)  # No column centre in [5.6, 5.9).


def test_opencv_intrinsics_are_half_a_pixel_smaller_and_convert_back():
  # OpenCV centres pixel (i, j) at (j, i); here at (j + 0.5, i + 0.5): same fx, fy, and
  # the principal point half a pixel further on.
  cv = np.asarray([500.0, 490.0, 319.5, 239.5])
  inside = geometry.intrinsics_from_opencv(cv)
  np.testing.assert_array_equal(inside, [500.0, 490.0, 320.0, 240.0])
  np.testing.assert_array_equal(geometry.intrinsics_to_opencv(inside), cv)
  # A point projecting to OpenCV's (u, v) = (12, 7), the centre of pixel (row 7, col 12)
  # there, lands at that pixel's centre here, (12.5, 7.5).
  point = np.asarray([[(12 - cv[2]) / cv[0] * 2.0, (7 - cv[3]) / cv[1] * 2.0, 2.0]])
  np.testing.assert_allclose(geometry.project(point, inside), [[12.5, 7.5]], atol=1e-9)
  # JAX arrays and K matrices convert too.
  np.testing.assert_allclose(geometry.intrinsics_from_opencv(jnp.asarray(cv)), inside)
  np.testing.assert_array_equal(geometry.intrinsics_from_opencv(geometry.intrinsics_matrix(cv)),
                                inside)


def test_map_pixel_centres_of_block_and_subsampled_maps():
  # Block: map pixel j of a downscale-4 map covers image pixels 4j..4j+3, centre 4j + 2.
  np.testing.assert_array_equal(geometry.map_pixel_centres_1d(3, 4.0, "block"), [2, 6, 10])
  # Subsample ([::4]): map pixel j is image pixel 4j, centre 4j + 0.5.
  np.testing.assert_array_equal(geometry.map_pixel_centres_1d(3, 4.0, "subsample"),
                                [0.5, 4.5, 8.5])
  assert geometry.map_pixel_shift(4.0, "block") == 0.0
  assert geometry.map_pixel_shift(4.0, "subsample") == 0.375  # (4j + 0.5) / 4 = j + 0.125.
  # At downscale 1 both rules are the same pixels.
  np.testing.assert_array_equal(geometry.pixel_centers(2, 3, 1.0, "subsample"),
                                geometry.pixel_centers(2, 3, 1.0, "block"))
  with pytest.raises(ValueError, match="map alignment 'centre'"):
    geometry.map_pixel_shift(2.0, "centre")


def test_paste_roi_window_takes_the_pixels_whose_centre_is_inside_for_either_alignment():
  roi = np.ones((4, 4))
  box = [4.2, 0.0, 8.6, 16.0]  # u in [4.2, 8.6)
  # Block, d = 4: centres 2, 6, 10, ... -> only column 1 (6.0).
  _, cols, _ = geometry.paste_roi_window(roi, box, 4, 4, 4.0, "block")
  assert (cols.start, cols.stop) == (1, 2)
  # Subsample, d = 4: centres 0.5, 4.5, 8.5, 12.5 -> columns 1 and 2.
  _, cols, _ = geometry.paste_roi_window(roi, box, 4, 4, 4.0, "subsample")
  assert (cols.start, cols.stop) == (1, 3)
