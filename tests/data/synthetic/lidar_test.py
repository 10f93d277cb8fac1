"""The simulated LiDAR pattern against hand-computed returns."""

import numpy as np

from nocsformer_jax.data import synthetic


def test_lidar_pattern_hand_computed():
  """Beam el = 0 is the row through the principal point; azimuth steps atan(3 / f)."""
  pattern = synthetic.LidarPattern(line_spacing_px=10.0, point_spacing_px=3.0, dropout=0.0)
  k = (100.0, 100.0, 50.0, 50.0)
  uv = np.stack(np.meshgrid(np.arange(45, 62) + 0.0, np.arange(45, 56) + 0.0), -1).reshape(-1, 2)
  hit = pattern.returns((0.0, 0.0), uv, k, np.random.default_rng(0))
  # Points at u = 50 + 100 tan(m atan(.03)): 50, 53, 56.005, 59.016 (and 47, 43.995 ...).
  want = {(u, 50.0) for u in (47.0, 50.0, 53.0, 56.0, 59.0)}
  assert {tuple(p) for p in uv[hit]} == want
  # Half a step of phase moves the beams to el = +-atan(10 / 100) / 2: v = 50 -+ 4.99.
  hit = pattern.returns((0.5, 0.0), uv, k, np.random.default_rng(0))
  half = 100 * np.tan(np.arctan(0.1) / 2)
  assert set(uv[hit][:, 1]) == {np.round(50 - half), np.round(50 + half)} == {45.0, 55.0}
  # Dropout loses that share of the returns.
  dense = synthetic.LidarPattern(line_spacing_px=1.0, point_spacing_px=1.0, dropout=0.25)
  grid = np.stack(np.meshgrid(np.arange(200.0), np.arange(200.0)), -1).reshape(-1, 2)
  kept = dense.returns((0.3, 0.6), grid, (1000.0, 1000.0, 100.0, 100.0), np.random.default_rng(1))
  assert abs(kept.mean() - 0.75) < 0.02
