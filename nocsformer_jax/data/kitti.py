"""KITTI object-detection frames (image, calibration, labels, LiDAR) to release frames.

Reads the KITTI object format of one folder (`image_2/<id>.png`, `calib/<id>.txt`,
`label_2/<id>.txt`, `velodyne/<id>.bin`) and gives what the release holds:

Camera. KITTI's rectified cameras share one orientation; camera 2 (the left colour
camera, `image_2`) projects rectified camera-0 points `x` as `P2 [x; 1]` with
`P2 = K2 [I | b]`, so `K2 = P2[:, :3]` (its intrinsics, OpenCV pixel convention: pixel
`(i, j)` centred at `(j, i)`, the release's) and `b = K2^-1 P2[:, 3]`: a point's
camera-2 coordinates are `x + b` (`camera2`). Labels and LiDAR points are taken to
that frame.

Boxes (`label_pose`). A KITTI label gives `h, w, l`, the box's bottom-face centre
`location` and `rotation_y` in the rectified camera-0 frame; its object frame has +x
along the length (the front), +y down, +z along the width, turned by `rotation_y`
about the camera's +Y axis: `R_y(ry) = [[c, 0, s], [0, 1, 0], [-s, 0, c]]`. The release's
object frame is +X front, +Y left, +Z up (SPEC §2), the KITTI axes `x, z, -y`:

  R = R_y(ry) @ KITTI_FROM_OBJECT,  KITTI_FROM_OBJECT = [[1, 0, 0], [0, 0, -1], [0, 1, 0]],
  size = (l, w, h),  t = location - (0, h / 2, 0) + b   (the box centre, camera 2).

So at `rotation_y = 0` the front (+X) is the camera's +X, the left (+Y) the camera's +Z
(away from the camera) and up (+Z) the camera's -Y.

NOCS (`frame_maps`). The LiDAR points (`velodyne -> Tr_velo_to_cam -> R0_rect -> + b`)
in front of camera 2 are projected with `geometry.project` and rounded to the nearest
pixel (OpenCV centres); where several land on one pixel the nearest (smallest camera
Z) wins, whether or not it is on an object. The resulting sparse depth map goes
through `nocs_prep.compute_maps` without a mask and without a box margin: a pixel's
point is the ray through the pixel centre at the LiDAR point's depth (at most half a
pixel from the return, so NOCS and pixel agree exactly), it belongs to the box that
contains it (the nearest box centre among several), its NOCS is
`geometry.nocs_from_camera` with the chosen normalisation. Instance map: the object's
`object_id` at its points, 0 at the other LiDAR returns, 65535 (unknown) where no
return landed and at returns without a box inside the 2D box of a `DontCare` or of a
skipped label (an unlabelled object may be there). The instances are as sparse as the
NOCS: the objects have no dense masks.
"""

import dataclasses
import pathlib
from typing import Any

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data import nocs_prep
from nocsformer_jax.data import release

# KITTI object types -> release categories; DontCare and Misc (and anything else) are skipped.
CATEGORIES: dict[str, str] = {
    "Car": "car", "Van": "van", "Truck": "truck", "Pedestrian": "pedestrian",
    "Person_sitting": "person", "Cyclist": "cyclist", "Tram": "tram",
}
# Columns of the release's object axes (+X front, +Y left, +Z up) in KITTI's object axes
# (+x front, +y down, +z width): x, z and -y.
KITTI_FROM_OBJECT = np.array([[1., 0., 0.], [0., 0., -1.], [0., 1., 0.]])
SUBSET = "kitti"
MIN_DEPTH = 0.1  # Metres: LiDAR points nearer to camera 2's image plane are dropped.


class KittiError(release.ReleaseError):
  """A KITTI file is missing or malformed; the message names it."""


@dataclasses.dataclass(frozen=True)
class Calibration:
  """A frame's `calib/<id>.txt`: the matrices the import uses."""
  p2: np.ndarray  # (3, 4) camera-2 projection of rectified camera-0 points.
  r0_rect: np.ndarray  # (3, 3) rectifying rotation of camera 0.
  velo_to_cam: np.ndarray  # (3, 4) LiDAR -> (unrectified) camera 0.

  def camera2(self) -> tuple[np.ndarray, np.ndarray]:
    """`(K2 (3, 3), b (3,))` with `P2 = K2 [I | b]` (module doc)."""
    k2 = self.p2[:, :3]
    geometry.intrinsics_vector(k2)  # Refuses a P2 whose left 3x3 is not a pinhole K.
    return k2, np.linalg.solve(k2, self.p2[:, 3])

  def lidar_to_camera2(self, points: np.ndarray) -> np.ndarray:
    """`(N, 3)` LiDAR points -> camera-2 frame."""
    points = np.asarray(points, np.float64)[:, :3]
    cam0 = points @ self.velo_to_cam[:, :3].T + self.velo_to_cam[:, 3]
    return cam0 @ self.r0_rect.T + self.camera2()[1]


@dataclasses.dataclass(frozen=True)
class Label:
  """One line of `label_2/<id>.txt`."""
  type: str
  truncated: float
  occluded: int
  alpha: float
  bbox: np.ndarray  # (4,) x1, y1, x2, y2 in image_2 pixels.
  dimensions: np.ndarray  # (3,) h, w, l metres.
  location: np.ndarray  # (3,) bottom-face centre, rectified camera 0.
  rotation_y: float

  @property
  def category(self) -> str | None:
    """The release category, None for a skipped type (DontCare, Misc, unknown)."""
    return CATEGORIES.get(self.type)


def read_calibration(path: Any) -> Calibration:
  """Parses a KITTI `calib/<id>.txt` (also the raw/tracking names `R_rect`, `Tr_velo_cam`)."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise KittiError(f"calibration {str(path)!r} is missing")
  rows = {}
  for line in path.read_text().splitlines():
    key, sep, values = line.partition(":")
    if sep and values.strip():
      try:
        rows[key.strip()] = np.array([float(v) for v in values.split()])
      except ValueError:
        raise KittiError(f"{path}: {key.strip()} is not numeric") from None

  def matrix(names, shape):
    for name in names:
      if name in rows:
        if rows[name].size != shape[0] * shape[1]:
          raise KittiError(f"{path}: {name} has {rows[name].size} values, expected "
                           f"{shape[0] * shape[1]}")
        return rows[name].reshape(shape)
    raise KittiError(f"{path}: lacks {names[0]}")

  return Calibration(p2=matrix(("P2",), (3, 4)), r0_rect=matrix(("R0_rect", "R_rect"), (3, 3)),
                     velo_to_cam=matrix(("Tr_velo_to_cam", "Tr_velo_cam"), (3, 4)))


def read_labels(path: Any) -> list[Label]:
  """Parses a KITTI `label_2/<id>.txt` (15 fields a line; a 16th, a score, is ignored)."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise KittiError(f"labels {str(path)!r} are missing")
  labels = []
  for number, line in enumerate(path.read_text().splitlines(), 1):
    fields = line.split()
    if not fields:
      continue
    if len(fields) < 15:
      raise KittiError(f"{path}:{number}: {len(fields)} fields, expected 15")
    try:
      v = [float(f) for f in fields[1:15]]
    except ValueError:
      raise KittiError(f"{path}:{number}: a field is not numeric") from None
    labels.append(Label(type=fields[0], truncated=v[0], occluded=int(v[1]), alpha=v[2],
                        bbox=np.array(v[3:7]), dimensions=np.array(v[7:10]),
                        location=np.array(v[10:13]), rotation_y=v[13]))
  return labels


def read_velodyne(path: Any) -> np.ndarray:
  """`(N, 4)` float32 x, y, z, reflectance of a KITTI `velodyne/<id>.bin`."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise KittiError(f"point cloud {str(path)!r} is missing")
  data = np.fromfile(path, np.float32)
  if data.size % 4:
    raise KittiError(f"{path}: {data.size} floats, not a multiple of 4 (x, y, z, reflectance)")
  return data.reshape(-1, 4)


def rotation_y_matrix(rotation_y: float) -> np.ndarray:
  """KITTI's `R_y`: rotation by `rotation_y` about the camera's +Y (down) axis."""
  c, s = np.cos(rotation_y), np.sin(rotation_y)
  return np.array([[c, 0., s], [0., 1., 0.], [-s, 0., c]])


def label_pose(label: Label, camera_offset: Any = (0., 0., 0.)
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """`(rotation, translation, size)` of a label in the release convention (module doc).

  Args:
    label: the KITTI label.
    camera_offset: `b` of `Calibration.camera2` (rectified camera 0 -> camera 2); zero
      gives the pose in rectified camera 0.
  """
  h, w, l = (float(v) for v in label.dimensions)
  rotation = rotation_y_matrix(label.rotation_y) @ KITTI_FROM_OBJECT
  centre = np.asarray(label.location, np.float64) - np.array([0., h / 2, 0.])
  return rotation, centre + np.asarray(camera_offset, np.float64), np.array([l, w, h])


def sparse_depth(points_cam: np.ndarray, intrinsics: Any, image_hw: tuple[int, int]
                 ) -> np.ndarray:
  """`(H, W)` depth (camera Z, 0 = none) of camera-frame points, the nearest per pixel.

  `intrinsics` are the library's (`geometry.cameras`); a point lands in the pixel
  containing its projection (`geometry.pixel_index`), i.e. OpenCV's nearest pixel.
  """
  h, w = image_hw
  points_cam = np.asarray(points_cam, np.float64)
  points_cam = points_cam[points_cam[:, 2] > MIN_DEPTH]
  rc = geometry.pixel_index(geometry.project(points_cam, intrinsics))
  inside = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
  cell, z = rc[inside, 0] * w + rc[inside, 1], points_cam[inside, 2]
  order = np.lexsort((z, cell))  # By pixel, then depth: the first of each pixel wins.
  cell, z = cell[order], z[order]
  first = np.unique(cell, return_index=True)[1]
  depth = np.zeros(h * w)
  depth[cell[first]] = z[first]
  return depth.reshape(h, w)


@dataclasses.dataclass
class ImportedFrame:
  """One imported frame: the release frame, its maps and what was skipped."""
  frame: release.Frame
  nocs_raw: np.ndarray  # (H, W, 4) uint16.
  instances: np.ndarray  # (H, W) uint16.
  boxes2d: list[np.ndarray]  # (4,) KITTI 2D box (OpenCV pixel coordinates) per object.
  skipped: list[str]  # KITTI types of the labels left out (DontCare, Misc, ...).
  num_points: int  # LiDAR points that landed on a pixel of the image.


def import_frame(calibration: Calibration, labels: list[Label], velodyne: np.ndarray,
                 image_hw: tuple[int, int], *, image_name: str, omninocs_name: str,
                 split: str, normalization: str = "per_axis") -> ImportedFrame:
  """A release frame (camera 2, full resolution) and its NOCS / instance maps.

  Objects get ids 1, 2, ... in label order; labels of types outside `CATEGORIES` are
  skipped (returned in `skipped`).
  """
  k2, offset = calibration.camera2()
  intrinsics = geometry.intrinsics_from_opencv(k2)
  objects, boxes2d, skipped, unknown_boxes = [], [], [], []
  for label in labels:
    if label.category is None:
      skipped.append(label.type)
      unknown_boxes.append(label.bbox)
      continue
    rotation, translation, size = label_pose(label, offset)
    objects.append(release.ObjectAnnotation(
        object_id=len(objects) + 1, category=label.category, rotation=rotation,
        translation=translation, size=size))
    boxes2d.append(np.asarray(label.bbox, np.float64))
  frame = release.Frame(image_name=image_name, omninocs_name=omninocs_name,
                        nocs_image_downscale=1.0, intrinsics=intrinsics, objects=objects,
                        subset=SUBSET, split=split, image_size=tuple(int(v) for v in image_hw))
  depth = sparse_depth(calibration.lidar_to_camera2(velodyne), intrinsics, image_hw)
  nocs_raw, instances = nocs_prep.compute_maps(depth, intrinsics, objects,
                                               normalization=normalization, box_margin=0.0)
  # Returns without a box inside an unlabelled object's 2D box become unknown. KITTI's 2D
  # boxes are in OpenCV pixel coordinates: pixel (i, j) is inside when x1 <= j <= x2, y1 <= i <= y2.
  cols_at, rows_at = np.arange(image_hw[1]), np.arange(image_hw[0])
  for x1, y1, x2, y2 in unknown_boxes:
    window = np.ix_((rows_at >= y1) & (rows_at <= y2), (cols_at >= x1) & (cols_at <= x2))
    part = instances[window]
    part[part == release.BACKGROUND_ID] = release.UNKNOWN_ID
    instances[window] = part
  return ImportedFrame(frame=frame, nocs_raw=nocs_raw, instances=instances, boxes2d=boxes2d,
                       skipped=skipped, num_points=int(np.count_nonzero(depth)))
