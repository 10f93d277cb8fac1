"""Exact oriented 3D IoU against hand-derived values, invariants and Monte Carlo."""

import numpy as np
import pytest

from nocsformer_jax import geometry

I = np.eye(3)
UNIT = np.ones(3)


def rot(axis, degrees):
  return geometry.axis_angle_to_matrix(np.eye(3)[axis], np.deg2rad(degrees))


def iou(ta, sa, tb, sb, ra=I, rb=I):
  return geometry.iou_3d(ra, ta, sa, rb, tb, sb)


class TestHandDerived:

  @pytest.mark.parametrize("axis", [0, 1, 2])
  @pytest.mark.parametrize("offset", [0.25, 0.5, 0.9])
  def test_offset_along_one_axis(self, axis, offset):
    # Overlap is a (1 - d) x 1 x 1 slab: IoU = (1 - d) / (1 + d).
    t = np.zeros(3)
    t[axis] = offset
    assert iou(np.zeros(3), UNIT, t, UNIT) == pytest.approx((1 - offset) / (1 + offset), abs=1e-12)

  def test_offset_along_several_axes(self):
    # Overlap 0.5 x 0.75 x 0.9 = 0.3375; union 2 - 0.3375.
    inter = 0.5 * 0.75 * 0.9
    assert iou(np.zeros(3), UNIT, [0.5, -0.25, 0.1], UNIT) == pytest.approx(
        inter / (2 - inter), abs=1e-12)

  @pytest.mark.parametrize("axis", [0, 1, 2])
  def test_rotation_45_about_each_axis(self, axis):
    # A unit square rotated by 45 degrees about its centre overlaps the
    # original in a regular octagon of area 2 (sqrt 2 - 1); extruded by 1.
    inter = 2 * (np.sqrt(2) - 1)
    assert iou(np.zeros(3), UNIT, np.zeros(3), UNIT, rb=rot(axis, 45)) == pytest.approx(
        inter / (2 - inter), abs=1e-12)

  @pytest.mark.parametrize("axis", [0, 1, 2])
  def test_rotation_90_about_each_axis_of_a_cuboid(self, axis):
    # A 2x1x1-type cuboid turned 90 degrees about an axis along which it is
    # not long: the long side now lies along another axis.
    size = np.ones(3)
    size[(axis + 1) % 3] = 2.0
    # Overlap is 1 x 1 x 1 (the long extents cross); union 2 + 2 - 1.
    assert iou(np.zeros(3), size, np.zeros(3), size, rb=rot(axis, 90)) == pytest.approx(
        1 / 3, abs=1e-12)

  def test_containment(self):
    assert iou(np.zeros(3), [2, 2, 2], [0.3, -0.2, 0.1], UNIT) == pytest.approx(1 / 8, abs=1e-12)
    # A rotated small box entirely inside a big one.
    assert iou(np.zeros(3), [4, 4, 4], [0.5, 0, 0], UNIT, rb=rot(2, 30)) == pytest.approx(
        1 / 64, abs=1e-12)

  def test_shared_faces(self):
    # B is the +X half of A: three faces coplanar with A's (-Y, +Y, ...).
    assert iou(np.zeros(3), [2, 1, 1], [0.5, 0, 0], UNIT) == pytest.approx(0.5, abs=1e-12)
    # Identical footprint, stacked halfway: coplanar side faces all round.
    assert iou(np.zeros(3), UNIT, [0, 0, 0.5], UNIT) == pytest.approx(1 / 3, abs=1e-12)

  def test_touching_is_zero(self):
    assert iou(np.zeros(3), UNIT, [1, 0, 0], UNIT) == 0.0
    assert iou(np.zeros(3), UNIT, [1, 1, 1], UNIT) == 0.0  # Corner contact.
    assert iou(np.zeros(3), UNIT, [1, 0.3, 0], UNIT) == 0.0

  def test_disjoint_is_zero(self):
    assert iou(np.zeros(3), UNIT, [3, 0, 0], UNIT) == 0.0
    assert iou(np.zeros(3), UNIT, [1.2, 0, 0], UNIT, rb=rot(2, 10)) == 0.0

  def test_zero_size_is_zero(self):
    assert iou(np.zeros(3), [1, 1, 0], np.zeros(3), [1, 1, 0]) == 0.0
    assert iou(np.zeros(3), UNIT, np.zeros(3), [0, 1, 1]) == 0.0

  def test_identical(self):
    assert iou(np.zeros(3), [1, 2, 3], np.zeros(3), [1, 2, 3], ra=rot(0, 33), rb=rot(0, 33)) == (
        pytest.approx(1.0, abs=1e-12))

  def test_large_coordinates(self):
    far = np.array([1e6, -2e6, 3e6])
    assert iou(far, UNIT, far + [0.5, 0, 0], UNIT) == pytest.approx(1 / 3, abs=1e-9)


def _random_pair(rng):
  ra, rb = geometry.random_rotations(rng, 2)
  sa, sb = rng.uniform(0.3, 2.0, size=(2, 3))
  ta = rng.normal(size=3)
  tb = ta + rng.normal(scale=0.4, size=3)
  return ra, ta, sa, rb, tb, sb


class TestProperties:

  def test_symmetric_bounded_and_self_one(self):
    rng = np.random.default_rng(0)
    for _ in range(200):
      ra, ta, sa, rb, tb, sb = _random_pair(rng)
      ab = geometry.iou_3d(ra, ta, sa, rb, tb, sb)
      ba = geometry.iou_3d(rb, tb, sb, ra, ta, sa)
      assert 0.0 <= ab <= 1.0
      assert ab == pytest.approx(ba, abs=1e-10)
      assert geometry.iou_3d(ra, ta, sa, ra, ta, sa) == pytest.approx(1.0, abs=1e-10)

  def test_invariant_under_common_rigid_transform_far_away(self):
    rng = np.random.default_rng(1)
    for _ in range(50):
      ra, ta, sa, rb, tb, sb = _random_pair(rng)
      g = geometry.random_rotations(rng, 1)[0]
      shift = rng.normal(size=3) * 1e4
      before = geometry.iou_3d(ra, ta, sa, rb, tb, sb)
      after = geometry.iou_3d(g @ ra, g @ ta + shift, sa, g @ rb, g @ tb + shift, sb)
      assert after == pytest.approx(before, abs=1e-8)

  def test_matches_monte_carlo(self):
    rng = np.random.default_rng(2)
    checked = 0
    while checked < 5:
      ra, ta, sa, rb, tb, sb = _random_pair(rng)
      exact = geometry.iou_3d(ra, ta, sa, rb, tb, sb)
      if exact < 0.15:
        continue
      # Sample uniformly inside A; the fraction inside B estimates |A n B| / |A|.
      n = 2_000_000
      local = (rng.uniform(-0.5, 0.5, size=(n, 3)) * sa)
      points = local @ ra.T + ta
      in_b = np.all(np.abs((points - tb) @ rb) <= sb / 2, axis=-1)
      inter = in_b.mean() * np.prod(sa)
      mc = inter / (np.prod(sa) + np.prod(sb) - inter)
      assert exact == pytest.approx(mc, rel=0.01)
      checked += 1

  def test_matches_scipy_halfspace_intersection(self):
    # An independent exact volume: Qhull's half-space intersection of the 12 face planes
    # (interior point: the Chebyshev centre, by linear programming), then its hull.
    from scipy import optimize, spatial  # pylint: disable=g-import-not-at-top
    rng = np.random.default_rng(4)
    compared = 0
    for _ in range(60):
      ra, ta, sa, rb, tb, sb = _random_pair(rng)
      rows = []
      for r, t, s in ((ra, ta, sa), (rb, tb, sb)):
        normals = np.concatenate([r.T, -r.T])
        offsets = np.concatenate([r.T @ t + s / 2, -(r.T @ t) + s / 2])
        rows.append(np.concatenate([normals, -offsets[:, None]], 1))  # n . x - c <= 0
      hs = np.concatenate(rows)
      lp = optimize.linprog([0, 0, 0, -1.0], A_ub=np.hstack([hs[:, :3], np.ones((12, 1))]),
                            b_ub=-hs[:, 3], bounds=[(None, None)] * 3 + [(0, None)],
                            method="highs")
      ours = geometry.iou_3d(ra, ta, sa, rb, tb, sb)
      if not lp.success or lp.x[3] <= 1e-6:  # No interior: disjoint (or nearly touching).
        assert ours < 1e-5
        continue
      inter = spatial.ConvexHull(spatial.HalfspaceIntersection(hs, lp.x[:3]).intersections).volume
      assert ours == pytest.approx(inter / (np.prod(sa) + np.prod(sb) - inter), abs=1e-12)
      compared += 1
    assert compared >= 30

  def test_rotated_touching_and_coplanar_faces(self):
    # Turned about Z by 30 degrees and moved along Z by its height: a shared plane only.
    r = rot(2, 30)
    assert iou(np.zeros(3), UNIT, [0.1, 0.2, 1.0], UNIT, rb=r) == 0.0
    # Moved by half the height: the overlap is the footprints' intersection x 0.5.
    full = iou(np.zeros(3), UNIT, np.zeros(3), UNIT, rb=r)
    inter = full * 2 / (1 + full)  # IoU = i / (2 - i) for unit boxes.
    half = iou(np.zeros(3), UNIT, [0, 0, 0.5], UNIT, rb=r)
    assert half == pytest.approx((inter / 2) / (2 - inter / 2), abs=1e-12)

  def test_float32_rotations(self):
    # Annotations and model outputs come as float32: rotations orthonormal to ~1e-7 only.
    # The IoU must follow the boxes, not drop a corner that rounding put outside its own
    # box's face planes (that once cut an IoU of 0.10 to 0.02).
    rng = np.random.default_rng(5)
    for _ in range(100):
      pair = _random_pair(rng)
      rounded = [np.asarray(x, np.float32).astype(np.float64) for x in pair]
      assert geometry.iou_3d(*rounded) == pytest.approx(geometry.iou_3d(*pair), abs=1e-5)

  def test_matrix_matches_pairwise(self):
    rng = np.random.default_rng(3)
    boxes = [_random_pair(rng)[:3] for _ in range(5)]
    a = {"rotation": np.stack([b[0] for b in boxes]),
         "translation": np.stack([b[1] for b in boxes]),
         "size": np.stack([b[2] for b in boxes])}
    b = {k: v[::-1][:3] for k, v in a.items()}
    b["translation"] = b["translation"] + 0.2
    m = geometry.iou_3d_matrix(a, b)
    assert m.shape == (5, 3)
    for i in range(5):
      for j in range(3):
        assert m[i, j] == pytest.approx(geometry.iou_3d(
            a["rotation"][i], a["translation"][i], a["size"][i],
            b["rotation"][j], b["translation"][j], b["size"][j]), abs=1e-12)
    assert geometry.iou_3d_matrix(a, {k: v[:0] for k, v in b.items()}).shape == (5, 0)


def test_box_corners_order_and_extent():
  r = rot(2, 90)  # Object +X points along camera +Y.
  corners = geometry.box_corners(r, [1, 2, 3], [2, 4, 6])
  assert corners.shape == (8, 3)
  # Corner 0 is (-,-,-) in the object frame, corner 7 is (+,+,+).
  np.testing.assert_allclose(corners[0], r @ [-1, -2, -3] + [1, 2, 3], atol=1e-12)
  np.testing.assert_allclose(corners[7], r @ [1, 2, 3] + [1, 2, 3], atol=1e-12)
  # The front face (+X, corners 4..7) lies at +1 along object X = camera +Y.
  np.testing.assert_allclose(corners[4:, 1], 2 + 1, atol=1e-12)
  assert len(geometry.BOX_EDGES) == 12
  for a, b in geometry.BOX_EDGES:
    assert bin(a ^ b).count("1") == 1
