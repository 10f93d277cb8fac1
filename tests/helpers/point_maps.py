"""Instance maps that are points, not masks: what a LiDAR importer writes.

`lidar_instance_release` writes synthetic scenes whose NOCS are on a simulated scan's
returns (`synthetic.LidarPattern`, as the `synthetic_sparse` config) and whose instance
maps keep an object's id only there: the instance map is the projected points.
`every_nth_pixel` thins a mask by hand.
"""

import pathlib

import numpy as np

from nocsformer_jax.data import release
from nocsformer_jax.data import synthetic


def lidar_instance_release(out_dir, num_frames_per_split, image_size=(64, 80), seed=0,
                           **kwargs) -> pathlib.Path:
  """A synthetic release (`generate_release` folder) whose instance maps are LiDAR points.

  Every split is LiDAR-sparse; each map pixel without a return loses its object id
  (background 0; unknown pixels stay unknown). Returns the release root.
  """
  out_dir = pathlib.Path(out_dir)
  synthetic.generate_release(out_dir, num_frames_per_split, image_size, seed,
                             write_depth=False, lidar_splits=tuple(num_frames_per_split),
                             **kwargs)
  root = out_dir / "omninocs"
  for split in num_frames_per_split:
    for frame in release.read_frames(root, "synthetic", split):
      raw = release.read_nocs_raw(root, frame)
      instances = release.read_instances(root, frame)
      keep = (raw[..., 3] > 0) | (instances == release.UNKNOWN_ID)
      release.write_frame_maps(root, frame, raw, np.where(keep, instances, 0).astype(np.uint16))
  return root


def every_nth_pixel(mask: np.ndarray, n: int = 5) -> np.ndarray:
  """`mask` `(h, w)` bool kept only at rows and columns that are multiples of `n`."""
  grid = np.zeros(mask.shape, bool)
  grid[::n, ::n] = True
  return mask & grid
