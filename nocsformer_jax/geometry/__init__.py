"""Geometry conventions of nocsformer_jax (SPEC §2): one definition each.

NumPy in / NumPy out unless a function says it also takes JAX arrays.
"""

from nocsformer_jax.geometry.boxes import BOX_EDGES
from nocsformer_jax.geometry.boxes import BOX_FACES
from nocsformer_jax.geometry.boxes import box_corners
from nocsformer_jax.geometry.boxes import intersection_volume
from nocsformer_jax.geometry.boxes import iou_3d
from nocsformer_jax.geometry.boxes import iou_3d_matrix
from nocsformer_jax.geometry.cameras import MAP_ALIGNMENTS
from nocsformer_jax.geometry.cameras import OPENCV_PRINCIPAL_POINT_SHIFT
from nocsformer_jax.geometry.cameras import PIXEL_CENTER_OFFSET
from nocsformer_jax.geometry.cameras import intrinsics_from_fov
from nocsformer_jax.geometry.cameras import intrinsics_from_opencv
from nocsformer_jax.geometry.cameras import intrinsics_matrix
from nocsformer_jax.geometry.cameras import intrinsics_to_opencv
from nocsformer_jax.geometry.cameras import intrinsics_vector
from nocsformer_jax.geometry.cameras import map_pixel_centre
from nocsformer_jax.geometry.cameras import map_pixel_centres_1d
from nocsformer_jax.geometry.cameras import map_pixel_shift
from nocsformer_jax.geometry.cameras import pixel_centers
from nocsformer_jax.geometry.cameras import paste_instances
from nocsformer_jax.geometry.cameras import paste_roi_map
from nocsformer_jax.geometry.cameras import paste_roi_window
from nocsformer_jax.geometry.cameras import pixel_index
from nocsformer_jax.geometry.cameras import project
from nocsformer_jax.geometry.cameras import roi_grid_centers
from nocsformer_jax.geometry.cameras import scale_intrinsics
from nocsformer_jax.geometry.cameras import unproject
from nocsformer_jax.geometry.nocs import NORMALIZATIONS
from nocsformer_jax.geometry.nocs import camera_from_nocs
from nocsformer_jax.geometry.nocs import convert_nocs
from nocsformer_jax.geometry.nocs import nocs_from_camera
from nocsformer_jax.geometry.nocs import nocs_scale
from nocsformer_jax.geometry.nocs import object_from_nocs
from nocsformer_jax.geometry.nocs import turn_nocs
from nocsformer_jax.geometry.nocs import z_turns
from nocsformer_jax.geometry.rotations import allocentric_to_egocentric
from nocsformer_jax.geometry.rotations import angle_between_axes
from nocsformer_jax.geometry.rotations import axis_angle_to_matrix
from nocsformer_jax.geometry.rotations import egocentric_to_allocentric
from nocsformer_jax.geometry.rotations import matrix_to_rotation_6d
from nocsformer_jax.geometry.rotations import random_rotations
from nocsformer_jax.geometry.rotations import ray_rotation
from nocsformer_jax.geometry.rotations import rotation_6d_to_matrix
from nocsformer_jax.geometry.rotations import rotation_error
