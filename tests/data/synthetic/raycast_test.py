"""Synthetic ray casting: the slab test bit for bit, culling that changes no pixel."""

import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.data import synthetic
from nocsformer_jax.data.synthetic import raycast


def test_image_rectangle_culling_changes_no_pixel(monkeypatch):
  def render_cases():  # Fresh generators each time: rendering consumes them.
    # Frames at the generator's size and a downscaled-map frame (rays off the pixel grid).
    cases = [(synthetic.frame_rng(0, "train", i), (192, 192), 1.0) for i in range(4)]
    cases.append((np.random.default_rng(7), (96, 128), 2.0))
    return [synthetic.render_frame(rng, size, nocs_downscale=d) for rng, size, d in cases]

  culled = render_cases()
  monkeypatch.setattr(raycast, "rays_near_box", lambda uv, *_: np.arange(len(uv)))
  for a, b in zip(culled, render_cases()):
    for key in ("image", "depth", "instance_ids", "nocs_raw", "instances", "object_coords"):
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize("height,width,downscale,alignment",
                         [(96, 128, 1.0, "block"), (48, 64, 2.0, "block"),
                          (48, 64, 2.0, "subsample")])
def test_rays_near_box_on_a_grid_selects_the_same_rays(height, width, downscale, alignment):
  intr = np.array([100.0, 100.0, 64.0, 48.0])
  uv = geometry.pixel_centers(height, width, downscale, alignment).reshape(-1, 2)
  rng = np.random.default_rng(height + int(downscale))
  for _ in range(30):  # Boxes inside, across and outside the image, some behind it.
    rot = geometry.random_rotations(rng, 1)[0]
    trans = rng.uniform([-2.0, -1.5, -0.5], [2.0, 1.5, 6.0])
    half = rng.uniform(0.05, 0.8, 3)
    grid = raycast.rays_near_box(uv, intr, rot, trans, half, grid_width=width)
    # The point test: every centre inside the projected corners' rectangle grown by a
    # pixel, or every centre for a box reaching behind the image plane.
    corners = geometry.box_corners(rot, trans, 2 * half)
    if np.any(corners[:, 2] <= 1e-3):
      expected = np.arange(len(uv))
    else:
      projected = geometry.project(corners, intr)
      lo, hi = projected.min(0) - 1, projected.max(0) + 1
      expected = np.nonzero(np.all((uv >= lo) & (uv <= hi), axis=-1))[0]
    np.testing.assert_array_equal(grid, expected)


def test_ray_box_is_the_slab_test_bit_for_bit():
  # The renders are pinned by the dataset version: `ray_box` must give exactly what the
  # row reductions of the slab test give (`max` / `min` / `argmax` over the 3 slabs),
  # ties included (rays through an edge or a corner enter two or three slabs at once).
  rng = np.random.default_rng(7)
  half = np.array([0.3, 0.3, 0.4])
  o = np.array([-0.9, -0.9, -1.3])
  d = rng.normal(size=(4000, 3))
  # Equal x and y: the x and y slabs give the same t, bit for bit (edges, corners).
  d[:1000, 1] = d[:1000, 0] = np.abs(d[:1000, 0])
  safe = np.where(np.abs(d) < 1e-15, 1e-15, d)
  inv_d = 1.0 / safe
  t, normal = raycast.ray_box(o, safe, inv_d, np.zeros(3), half)
  t1, t2 = (-half - o) * inv_d, (half - o) * inv_d
  tn = np.minimum(t1, t2)
  tnear, tfar = tn.max(1), np.maximum(t1, t2).min(1)
  expected_t = np.where((tfar >= tnear) & (tnear > raycast.EPS), tnear, np.inf)
  axis = tn.argmax(1)
  assert len(np.unique(axis)) == 3 and np.any(np.sum(tn == tnear[:, None], 1) > 1)  # Ties.
  expected_normal = np.zeros_like(d)
  expected_normal[np.arange(len(d)), axis] = -np.sign(safe[np.arange(len(d)), axis])
  np.testing.assert_array_equal(t, expected_t)
  np.testing.assert_array_equal(normal, expected_normal)
  t_only, none = raycast.ray_box(o, safe, inv_d, np.zeros(3), half, with_normal=False)
  np.testing.assert_array_equal(t_only, expected_t)
  assert none is None


def test_rays_near_box_keeps_every_ray_that_hits_and_skips_far_ones():
  intr = np.array([100.0, 100.0, 64.0, 48.0])
  uv = geometry.pixel_centers(96, 128).reshape(-1, 2)
  rot = geometry.axis_angle_to_matrix([0.3, 1.0, 0.2], 0.7)
  half = np.array([0.3, 0.2, 0.4])
  d = np.stack([(uv[:, 0] - intr[2]) / intr[0], (uv[:, 1] - intr[3]) / intr[1],
                np.ones(len(uv))], -1)
  for trans, all_kept in (([0.2, -0.1, 3.0], False), ([0.3, 0.0, 0.45], True)):
    trans = np.asarray(trans)
    near = raycast.rays_near_box(uv, intr, rot, trans, half, grid_width=128)
    d_obj = d @ rot
    safe = np.where(np.abs(d_obj) < 1e-15, 1e-15, d_obj)
    t, _ = raycast.ray_box(-trans @ rot, safe, 1.0 / safe, np.zeros(3), half)
    hits = np.nonzero(np.isfinite(t))[0]
    assert len(hits) and np.isin(hits, near).all()
    # In front of the camera only the box's image rectangle; reaching behind it: all.
    assert (len(near) == len(uv)) == all_kept
    if not all_kept:
      assert len(near) < 2 * len(hits)
