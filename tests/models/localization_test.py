"""Localization: closed-form depth, PnP, Umeyama on synthetic correspondences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.models import localization

K = np.asarray([600.0, 580.0, 320.0, 240.0])


def _scene(seed, n=400, normalization="diagonal", depth=6.0):
  """Points inside a random box, their NOCS, pixels, and the projected centre."""
  rng = np.random.default_rng(seed)
  rotation = geometry.random_rotations(rng, 1)[0]
  size = rng.uniform(0.5, 3.0, 3)
  translation = np.asarray([rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0), depth])
  local = rng.uniform(-0.5, 0.5, (n, 3)) * size
  points = local @ rotation.T + translation
  nocs = geometry.nocs_from_camera(points, rotation, translation, size, normalization)
  pixels = geometry.project(points, K)
  centroid = geometry.project(translation[None], K)[0]
  box = np.concatenate([pixels.min(0), pixels.max(0)])
  return dict(rotation=rotation, size=size, translation=translation, points=points, nocs=nocs,
              pixels=pixels, centroid=centroid, box=box)


def _solve(s, nocs=None, weights=None, normalization="diagonal", pixels=None, **kwargs):
  n = s["nocs"].shape[0]
  return localization.solve_depth(
      jnp.asarray(s["nocs"] if nocs is None else nocs),
      jnp.ones(n) if weights is None else jnp.asarray(weights),
      jnp.asarray(s["pixels"] if pixels is None else pixels), jnp.asarray(s["size"]),
      jnp.asarray(s["rotation"]), jnp.asarray(s["centroid"]), jnp.asarray(K),
      jnp.asarray(s["box"]), normalization=normalization, **kwargs)


@pytest.mark.parametrize("normalization", ["diagonal", "per_axis"])
def test_closed_form_depth_is_exact(normalization):
  with jax.enable_x64(True):
    for seed in range(3):
      s = _scene(seed, normalization=normalization, depth=3.0 + 4 * seed)
      out = _solve(s, normalization=normalization)
      assert bool(out["pose_valid"])
      np.testing.assert_allclose(out["depth"], s["translation"][2], rtol=1e-10)
      np.testing.assert_allclose(out["translation"], s["translation"], atol=1e-9)


def test_batched_and_jitted_matches_single():
  scenes = [_scene(seed) for seed in range(4)]
  stack = lambda key: jnp.asarray(np.stack([s[key] for s in scenes]).reshape(
      2, 2, *scenes[0][key].shape), jnp.float32)
  weights = jnp.ones((2, 2, scenes[0]["nocs"].shape[0]))
  fn = jax.jit(localization.solve_depth)
  out = fn(stack("nocs"), weights, stack("pixels"), stack("size"), stack("rotation"),
           stack("centroid"), jnp.broadcast_to(jnp.asarray(K, jnp.float32), (2, 2, 4)),
           stack("box"))
  want = np.asarray([s["translation"][2] for s in scenes]).reshape(2, 2)
  assert out["depth"].shape == (2, 2) and out["translation"].shape == (2, 2, 3)
  np.testing.assert_allclose(out["depth"], want, rtol=1e-4)  # float32


def test_degrades_gracefully_with_noise():
  """Relative depth error stays below a bound that grows with the NOCS noise."""
  with jax.enable_x64(True):
    errors = {}
    for sigma in (0.002, 0.01, 0.03):
      errs = []
      for seed in range(5):
        s = _scene(seed, n=600)
        rng = np.random.default_rng(100 + seed)
        noisy = s["nocs"] + rng.normal(scale=sigma, size=s["nocs"].shape)
        pix = s["pixels"] + rng.normal(scale=1.0, size=s["pixels"].shape)  # 1 px noise too
        out = _solve(s, nocs=noisy, pixels=pix)
        assert bool(out["pose_valid"])
        errs.append(abs(float(out["depth"]) / s["translation"][2] - 1))
      errors[sigma] = max(errs)
    # Zero-mean noise averages out over hundreds of cells: about 1% at 3% NOCS
    # noise (several centimetres on these boxes) plus 1 px pixel noise
    # (measured worst cases 0.24%, 0.43%, 0.89%).
    assert errors[0.002] < 0.005 and errors[0.01] < 0.01 and errors[0.03] < 0.02, errors


def test_empty_or_degenerate_mask_is_flagged_and_finite():
  s = _scene(0)
  n = s["nocs"].shape[0]
  empty = _solve(s, weights=np.zeros(n))
  assert not bool(empty["pose_valid"])
  # Fallback: sqrt(fx fy) * |size| / |box diagonal|.
  diag = np.hypot(*(s["box"][2:] - s["box"][:2]))
  fallback = np.sqrt(K[0] * K[1]) * np.linalg.norm(s["size"]) / diag
  np.testing.assert_allclose(empty["depth"], fallback, rtol=1e-5)
  # All cells on the centroid ray (zero spread): no depth information.
  on_ray = _solve(s, pixels=np.broadcast_to(s["centroid"], s["pixels"].shape))
  assert not bool(on_ray["pose_valid"])
  # NaN NOCS, zero size, zero box: still finite.
  bad = localization.solve_depth(jnp.full((1, 5, 3), jnp.nan), jnp.ones((1, 5)),
                                 jnp.zeros((1, 5, 2)), jnp.zeros((1, 3)), jnp.eye(3)[None],
                                 jnp.zeros((1, 2)), jnp.asarray(K, jnp.float32)[None],
                                 jnp.zeros((1, 4)))
  assert not bool(bad["pose_valid"][0])
  for out in (empty, on_ray, bad):
    assert bool(jnp.all(jnp.isfinite(out["depth"])))
    assert bool(jnp.all(jnp.isfinite(out["translation"])))
  # Gradients through an empty mask are finite (double-where).
  grad = jax.grad(lambda x: jnp.sum(_solve(s, nocs=x, weights=np.zeros(n))["depth"]))(
      jnp.asarray(s["nocs"], jnp.float32))
  assert bool(jnp.all(jnp.isfinite(grad)))


def test_zero_weight_cells_do_not_enter_the_fit():
  """Cells with weight 0 carry garbage NOCS; the depth is still the exact t_z."""
  with jax.enable_x64(True):
    s = _scene(1)
    n = s["nocs"].shape[0]
    rng = np.random.default_rng(7)
    nocs = s["nocs"].copy()
    nocs[::2] = rng.uniform(0, 1, (n // 2, 3))  # Wrong NOCS on every other cell...
    weights = np.ones(n)
    weights[::2] = 0.0  # ...which the mask switches off.
    out = _solve(s, nocs=nocs, weights=weights)
    assert bool(out["pose_valid"])
    np.testing.assert_allclose(out["depth"], s["translation"][2], rtol=1e-10)


def test_depth_residuals_are_in_pixels():
  """Each row is scaled by fx (x) or fy (y): with fx != fy the weighting shows.

  R = I, centroid on the principal point (ray (0, 0, 1)), per-axis NOCS of a
  2 m cube. Two cells at a = (u - cx) / fx = 0.1, b = 0 hold object point
  (0.4, 0, 0): their x rows read 0.1 z = 0.4 (z = 4), their y rows are 0 = 0.
  Two cells at a = 0, b = 0.1 hold (0, 0.6, 0): 0.1 z = 0.6 (z = 6), x rows 0 = 0.
  Least squares in pixels: z = (fx^2 * 0.04 + fy^2 * 0.06) / (0.01 (fx^2 + fy^2))
  = (4 fx^2 + 6 fy^2) / (fx^2 + fy^2); unscaled rows would give (4 + 6) / 2 = 5.
  """
  fx, fy, cx, cy = 500.0, 900.0, 320.0, 240.0
  size = np.full(3, 2.0)
  points = np.asarray([[0.4, 0, 0], [0.4, 0, 0], [0, 0.6, 0], [0, 0.6, 0]])
  nocs = points / size + 0.5  # per_axis: object = (n - 0.5) * size.
  pixels = np.asarray([[cx + 0.1 * fx, cy], [cx + 0.1 * fx, cy],
                       [cx, cy + 0.1 * fy], [cx, cy + 0.1 * fy]])
  with jax.enable_x64(True):
    out = localization.solve_depth(
        jnp.asarray(nocs), jnp.ones(4), jnp.asarray(pixels), jnp.asarray(size), jnp.eye(3),
        jnp.asarray([cx, cy]), jnp.asarray([fx, fy, cx, cy]),
        jnp.asarray([300.0, 200.0, 400.0, 350.0]), normalization="per_axis")
    assert bool(out["pose_valid"])
    want = (4 * fx**2 + 6 * fy**2) / (fx**2 + fy**2)  # 5.8600 / 1.06 = 5.5283...
    np.testing.assert_allclose(out["depth"], want, rtol=1e-12)
    np.testing.assert_allclose(out["translation"], [0.0, 0.0, want], rtol=1e-12)


def test_depth_at_or_below_min_depth_is_invalid():
  """A solution behind the camera (or under `min_depth`) is flagged, fallback used."""
  with jax.enable_x64(True):
    # Object 6 m *behind* the camera: the (sign-blind) pinhole equations are
    # still exact, so the fit returns z = -6 < min_depth.
    s = _scene(2, depth=-6.0)
    out = _solve(s)
    assert not bool(out["pose_valid"])
    diag = np.hypot(*(s["box"][2:] - s["box"][:2]))
    fallback = np.sqrt(K[0] * K[1]) * np.linalg.norm(s["size"]) / diag
    np.testing.assert_allclose(out["depth"], fallback, rtol=1e-10)
    # The exact z = 6 is valid for min_depth 5 but not for min_depth 7.
    s = _scene(2, depth=6.0)
    ok = _solve(s, min_depth=5.0)
    assert bool(ok["pose_valid"])
    np.testing.assert_allclose(ok["depth"], 6.0, rtol=1e-10)
    assert not bool(_solve(s, min_depth=7.0)["pose_valid"])


def test_umeyama_returns_a_rotation_for_mirrored_points():
  """Mirror-image correspondences: the best *rotation* (det +1), not the reflection.

  src = (+-3, 0, 0), (0, +-2, 0), (0, 0, +-1); dst = src with z negated.
  Weighted covariance dst^T src / 6 = diag(3, 4/3, -1/3): the unconstrained
  optimum is the reflection diag(1, 1, -1); the proper rotation flips the
  smallest singular direction, giving R = I, s = (3 + 4/3 - 1/3) / (14/3) = 6/7
  and t = 0 (both centroids at the origin).
  """
  src = np.concatenate([np.diag([3.0, 2.0, 1.0]), -np.diag([3.0, 2.0, 1.0])])
  dst = src * np.asarray([1.0, 1.0, -1.0])
  scale, rot, t = localization.umeyama(src, dst)
  np.testing.assert_allclose(np.linalg.det(rot), 1.0, rtol=1e-12)
  np.testing.assert_allclose(rot, np.eye(3), atol=1e-12)
  np.testing.assert_allclose(scale, 6 / 7, rtol=1e-12)
  np.testing.assert_allclose(t, np.zeros(3), atol=1e-12)


def test_solve_pnp_pose_behind_the_camera_is_invalid(monkeypatch):
  """`valid` requires t_z > 0: an exact pose behind the camera is not valid.

  The box straddles the camera plane (centre 0.2 m behind it). Whether
  OpenCV's EPnP + LM lands on that pose depends on the scene and the OpenCV
  build, so the solver is replaced by one returning the exact pose: what is
  tested is the validity rule applied to it.
  """
  import cv2  # pylint: disable=g-import-not-at-top
  s = _scene(0, n=300, depth=-0.2)
  rvec = cv2.Rodrigues(np.asarray(s["rotation"], np.float64))[0]
  tvec = np.asarray(s["translation"], np.float64).reshape(3, 1)
  monkeypatch.setattr(cv2, "solvePnP", lambda *args, **kwargs: (True, rvec, tvec))
  monkeypatch.setattr(cv2, "solvePnPRefineLM", lambda *args, **kwargs: (rvec, tvec))
  out = localization.solve_pnp(s["nocs"], s["pixels"], s["size"], K, ransac=False)
  np.testing.assert_allclose(out["translation"], s["translation"], atol=1e-12)
  assert not out["valid"]
  monkeypatch.undo()
  s = _scene(0, n=300)  # The same scene in front of the camera is valid.
  assert localization.solve_pnp(s["nocs"], s["pixels"], s["size"], K, ransac=False)["valid"]


def test_solve_pnp_recovers_pose_with_outliers():
  s = _scene(3, n=300)
  nocs = s["nocs"].copy()
  rng = np.random.default_rng(0)
  nocs[:30] = rng.uniform(0, 1, (30, 3))  # 10% gross outliers
  out = localization.solve_pnp(nocs, s["pixels"], s["size"], K)
  assert out["valid"]
  assert geometry.rotation_error(out["rotation"]) is None
  np.testing.assert_allclose(out["rotation"], s["rotation"], atol=1e-6)
  np.testing.assert_allclose(out["translation"], s["translation"], atol=1e-5)
  assert out["inliers"][30:].all() and out["inliers"][:30].mean() < 0.2
  plain = localization.solve_pnp(s["nocs"], s["pixels"], s["size"], K, ransac=False)
  np.testing.assert_allclose(plain["translation"], s["translation"], atol=1e-6)
  assert not localization.solve_pnp(nocs[:4], s["pixels"][:4], s["size"], K)["valid"]


@pytest.mark.parametrize("normalization", ["diagonal", "per_axis"])
def test_pose_from_depth_recovers_pose_and_size(normalization):
  s = _scene(5, normalization=normalization)
  wrong_size = s["size"] * 0.7  # right shape, wrong scale: the similarity fixes it
  out = localization.pose_from_depth(s["nocs"], s["points"], wrong_size, normalization)
  assert out["valid"]
  np.testing.assert_allclose(out["rotation"], s["rotation"], atol=1e-9)
  np.testing.assert_allclose(out["translation"], s["translation"], atol=1e-9)
  np.testing.assert_allclose(out["size"], s["size"], rtol=1e-9)
  scale, rot, t = localization.umeyama(s["points"], 2.0 * s["points"] + 1.0)
  np.testing.assert_allclose(scale, 2.0, rtol=1e-12)
  np.testing.assert_allclose(rot, np.eye(3), atol=1e-9)
  np.testing.assert_allclose(t, np.ones(3), atol=1e-9)
  assert not localization.pose_from_depth(s["nocs"][:2], s["points"][:2], s["size"])["valid"]


def test_boxes_and_points():
  s = _scene(1)
  out = localization.boxes_and_points(s["nocs"][None], np.ones((1, s["nocs"].shape[0]), bool),
                                      s["size"][None], s["rotation"][None],
                                      s["translation"][None])
  np.testing.assert_allclose(out["points"][0], s["points"], atol=1e-9)
  np.testing.assert_allclose(
      out["corners"][0], geometry.box_corners(s["rotation"], s["translation"], s["size"]))
  # Every object point is inside its box: NOCS of the corners span the points.
  local = (out["points"][0] - s["translation"]) @ s["rotation"]
  assert np.all(np.abs(local) <= s["size"] / 2 + 1e-9)
