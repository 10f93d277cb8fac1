"""A simulated LiDAR scan: where the sparse ground truth of the LiDAR subsets has NOCS.

The LiDAR subsets of OmniNOCS (KITTI, nuScenes, Waymo) have NOCS only where a scan point
landed, with dense masks (human-labelled or from a segmentation model, paper Table 2).
`render.render_frame(..., lidar=LidarPattern())` imitates them: the depth handed to
`nocs_prep` is kept only on the returns of a spinning LiDAR at the camera, while the
rendered instance ids stay the dense mask.
"""

import dataclasses
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class LidarPattern:
  """Where a spinning LiDAR at the camera centre returns points, in image terms.

  Beams at equal elevation steps (`line_spacing_px` apart at the principal
  point: the curves `v = cy - fy tan(el) sqrt(1 + x^2)` with `x = (u - cx) / fx`),
  points along each beam at equal azimuth steps (`point_spacing_px` apart at
  the principal point), each return lost with probability `dropout`. A pixel
  of a grid of pitch `step` gets a return where a beam point falls within half
  a pitch of its centre in both directions. Defaults: 1 / (8 x 3) of the
  pixels less 10 % dropout, ~3.8 %, KITTI's order (its projected HDL-64 scans
  cover about 4-5 % of the image pixels they reach).
  """
  line_spacing_px: float = 8.0
  point_spacing_px: float = 3.0
  dropout: float = 0.1

  def returns(self, phase: tuple[float, float], uv: np.ndarray, intrinsics: Any,
              rng: np.random.Generator, step: float = 1.0) -> np.ndarray:
    """`(N, 2)` pixel centres `(u, v)` of a grid of pitch `step` -> `(N,)` bool hit.

    `phase`: the beam and azimuth grids' offsets as fractions of a step, in
    [0, 1)^2 (a frame draws them once); `rng` draws the dropout (one per pixel).
    """
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    d_el = np.arctan(self.line_spacing_px / fy)
    d_az = np.arctan(self.point_spacing_px / fx)
    el0, az0 = phase[0] * d_el, phase[1] * d_az
    x = (uv[:, 0] - cx) / fx
    y = -(uv[:, 1] - cy) / fy
    stretch = np.sqrt(1.0 + x * x)
    # The beam nearest in elevation, and where it crosses this pixel's column.
    beam = el0 + d_el * np.round((np.arctan2(y, stretch) - el0) / d_el)
    v_beam = cy - fy * np.tan(beam) * stretch
    az = az0 + d_az * np.round((np.arctan(x) - az0) / d_az)
    u_point = cx + fx * np.tan(az)
    hit = (np.abs(uv[:, 1] - v_beam) < step / 2) & (np.abs(uv[:, 0] - u_point) < step / 2)
    return hit & (rng.uniform(size=len(uv)) >= self.dropout)
