"""Procedural ray-cast scenes in release format: the embedded, no-download dataset.

Each frame is a pinhole camera above a ground plane looking at 3-6 objects of composite
shapes with a semantic front, ray cast exactly and annotated by the same code that
prepares real RGB-D data. The modules, one concept each:

  shapes          the 12 categories' composite shapes in their canonical frame
  appearance      colours, palettes and procedural textures
  scenes          camera, regimes (tabletop, room, street), object placement
  raycast         analytic ray-box / ray-cylinder casting over all pixels at once
  lidar           `LidarPattern`: a spinning LiDAR's returns (sparse NOCS, dense masks)
  render          `render_frame`: shading, symmetric labels, the maps via `nocs_prep`
  release_writer  `generate_release`: frames on a process pool, written in release format

The names below are the API (`from nocsformer_jax.data import synthetic`).
"""

from nocsformer_jax.data.synthetic.appearance import CATEGORY_HUE_PROB
from nocsformer_jax.data.synthetic.appearance import CATEGORY_HUES
from nocsformer_jax.data.synthetic.lidar import LidarPattern
from nocsformer_jax.data.synthetic.release_writer import DEPTH_DIR
from nocsformer_jax.data.synthetic.release_writer import DEPTH_UNITS
from nocsformer_jax.data.synthetic.release_writer import IMAGES_DIR
from nocsformer_jax.data.synthetic.release_writer import RELEASE_DIR
from nocsformer_jax.data.synthetic.release_writer import SPLIT_SEEDS
from nocsformer_jax.data.synthetic.release_writer import SUBSET
from nocsformer_jax.data.synthetic.release_writer import depth_root
from nocsformer_jax.data.synthetic.release_writer import frame_names
from nocsformer_jax.data.synthetic.release_writer import frame_rng
from nocsformer_jax.data.synthetic.release_writer import generate_release
from nocsformer_jax.data.synthetic.release_writer import images_root
from nocsformer_jax.data.synthetic.render import SYMMETRIC_LABELS
from nocsformer_jax.data.synthetic.render import render_frame
from nocsformer_jax.data.synthetic.scenes import FACING_PROB
from nocsformer_jax.data.synthetic.scenes import FACING_SPREAD_DEG
from nocsformer_jax.data.synthetic.scenes import FOV_RANGE_DEG
from nocsformer_jax.data.synthetic.scenes import REGIMES
from nocsformer_jax.data.synthetic.shapes import CATEGORIES
from nocsformer_jax.data.synthetic.shapes import Part
from nocsformer_jax.data.synthetic.shapes import sample_shape
