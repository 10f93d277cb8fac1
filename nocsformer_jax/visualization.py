"""Drawing predictions: NOCS colours, 3D box wireframes, object axes, PLY clouds.

The one visualisation module, used by `predict`, the eval loop and the main
job's PNGs. Geometry comes from `nocsformer_jax.geometry` (projection, box
corners, the pixel-centre convention), so a drawn corner lands exactly in the
pixel `project` names: continuous `(u, v)` is drawn at OpenCV's integer pixel
`(u - 0.5, v - 0.5)` with sub-pixel precision (`shift` bits).
"""

import pathlib
from typing import Any, Iterable, Sequence

import cv2
import numpy as np

from nocsformer_jax import geometry

# OpenCV's sub-pixel drawing: coordinates are fixed-point with this many bits.
_SHIFT = 4
# Axis colours (RGB): object X (front) red, Y (left) green, Z (up) blue.
AXIS_COLORS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))
# Front-face edges (corners 4..7, object +X) are drawn in a second colour.
_FRONT = {4, 5, 6, 7}
BOX_COLOR, FRONT_COLOR = (255, 255, 0), (255, 0, 255)  # RGB: box edges, front face.


def nocs_to_rgb(nocs: np.ndarray) -> np.ndarray:
  """`(..., 3)` NOCS in [0, 1] -> `(..., 3)` uint8 RGB (the usual NOCS colouring)."""
  return np.clip(np.round(np.asarray(nocs) * 255.0), 0, 255).astype(np.uint8)


def _cv_point(uv: np.ndarray) -> tuple[int, int]:
  """Continuous `(u, v)` -> cv2's fixed point (pixel centres at integers, `_SHIFT` bits).

  Floored, not rounded, onto the 1/16 grid: cv2 rounds the fixed-point value half up, so a
  point in pixel n (u in [n, n + 1)) then lands in pixel n exactly as `geometry.pixel_index`
  says. Rounding put u = 148.977 (pixel 148; 148.477 in cv2's coordinates) at 148.5, which
  cv2 drew in pixel 149."""
  scale = 1 << _SHIFT
  return (int(np.floor((uv[0] - geometry.PIXEL_CENTER_OFFSET) * scale)),
          int(np.floor((uv[1] - geometry.PIXEL_CENTER_OFFSET) * scale)))


def overlay_nocs(image: np.ndarray, nocs: np.ndarray, mask: np.ndarray,
                 alpha: float = 0.7) -> np.ndarray:
  """Blends NOCS colours into an image where `mask` is set.

  Args:
    image: `(H, W, 3)` uint8 RGB.
    nocs: `(H, W, 3)` NOCS in [0, 1] at image resolution.
    mask: `(H, W)` bool.
    alpha: weight of the NOCS colour.

  Returns:
    `(H, W, 3)` uint8 RGB.
  """
  out = np.array(image, np.uint8)  # Only the masked pixels are converted and blended.
  mask = np.asarray(mask, bool)
  colors = nocs_to_rgb(np.asarray(nocs)[mask]).astype(np.float32)
  blended = (1 - alpha) * out[mask].astype(np.float32) + alpha * colors
  out[mask] = np.clip(np.round(blended), 0, 255).astype(np.uint8)
  return out


def draw_box(image: np.ndarray, rotation: Any, translation: Any, size: Any,
             intrinsics: Any, color=BOX_COLOR, front_color=FRONT_COLOR,
             thickness: int = 1, corner_radius: int = 0) -> np.ndarray:
  """Draws a 3D box's wireframe (front face in `front_color`); returns a copy.

  Boxes with any corner behind the camera are skipped: their projection is
  not a box.
  """
  out = np.ascontiguousarray(image.copy())
  corners = geometry.box_corners(rotation, translation, size)
  if np.any(corners[:, 2] <= 1e-6):
    return out
  uv = geometry.project(corners, intrinsics)
  for a, b in geometry.BOX_EDGES:
    edge_color = front_color if (a in _FRONT and b in _FRONT) else color
    cv2.line(out, _cv_point(uv[a]), _cv_point(uv[b]), edge_color, thickness, cv2.LINE_8,
             _SHIFT)
  if corner_radius:
    for point in uv:
      cv2.circle(out, _cv_point(point), corner_radius << _SHIFT, color, -1, cv2.LINE_8, _SHIFT)
  return out


def draw_box2d(image: np.ndarray, box: Any, color=(160, 160, 160),
               thickness: int = 1) -> np.ndarray:
  """Draws a 2D box `(x1, y1, x2, y2)` (continuous pixels); returns a copy.

  The outline runs through the outermost pixels inside the box: columns
  `floor(x1)` and `ceil(x2) - 1`, rows `floor(y1)` and `ceil(y2) - 1` (the
  pixels containing the box's edges under the pixel-centre convention).
  """
  out = np.ascontiguousarray(image.copy())
  x1, y1, x2, y2 = (float(v) for v in box)
  if not all(np.isfinite([x1, y1, x2, y2])) or x2 <= x1 or y2 <= y1:
    return out
  c1, r1 = int(np.floor(x1)), int(np.floor(y1))
  c2, r2 = max(int(np.ceil(x2)) - 1, c1), max(int(np.ceil(y2)) - 1, r1)
  cv2.rectangle(out, (c1, r1), (c2, r2), color, thickness, cv2.LINE_8)
  return out


def draw_axes(image: np.ndarray, rotation: Any, translation: Any, length: float,
              intrinsics: Any, thickness: int = 2) -> np.ndarray:
  """Draws the object X (red), Y (green), Z (blue) axes from the box centre."""
  out = np.ascontiguousarray(image.copy())
  rotation = np.asarray(rotation, np.float64)
  translation = np.asarray(translation, np.float64)
  points = np.concatenate([translation[None], translation + length * rotation.T], 0)
  if np.any(points[:, 2] <= 1e-6):
    return out
  uv = geometry.project(points, intrinsics)
  for axis in range(3):
    cv2.line(out, _cv_point(uv[0]), _cv_point(uv[axis + 1]), AXIS_COLORS[axis], thickness,
             cv2.LINE_8, _SHIFT)
  return out


def render_predictions(image: np.ndarray, intrinsics: Any, objects: Sequence[dict],
                       nocs: np.ndarray | None = None,
                       mask: np.ndarray | None = None) -> np.ndarray:
  """The standard overlay: NOCS colours in the masks, box wireframes, axes.

  Args:
    image: `(H, W, 3)` uint8 RGB.
    intrinsics: `[fx, fy, cx, cy]` of `image`.
    objects: dicts with `rotation (3, 3)`, `translation (3,)`, `size (3,)`
      and optionally `valid` (False: not drawn in 3D).
    nocs: optional `(H, W, 3)` NOCS image (e.g. pasted predictions).
    mask: optional `(H, W)` bool union of the instance masks.

  Returns:
    `(H, W, 3)` uint8 RGB.
  """
  out = image
  if nocs is not None and mask is not None:
    out = overlay_nocs(out, nocs, mask)
  for obj in objects:
    if not obj.get("valid", True):
      continue
    out = draw_box(out, obj["rotation"], obj["translation"], obj["size"], intrinsics)
    out = draw_axes(out, obj["rotation"], obj["translation"],
                    0.5 * float(np.min(obj["size"])), intrinsics)
  return out


# The eval loop's comparison figure: panels at least this tall (nearest-neighbour upscaled).
PANEL_MIN_HEIGHT = 512
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def put_label(image: np.ndarray, text: str, origin: tuple[int, int], scale: float = 0.5,
              color=(255, 255, 255), outline: bool = True) -> np.ndarray:
  """Text at integer pixel `origin` (its baseline's left end), kept inside the image,
  with a dark outline (readable on any background) unless `outline=False`; modifies and
  returns `image`."""
  (w, h), base = cv2.getTextSize(text, _FONT, scale, 1)
  x = int(np.clip(origin[0], 0, max(image.shape[1] - w - 1, 0)))
  y = int(np.clip(origin[1], h + 1, max(image.shape[0] - base - 1, h + 1)))
  if outline:
    cv2.putText(image, text, (x, y), _FONT, scale, (0, 0, 0), 3, cv2.LINE_AA)
  cv2.putText(image, text, (x, y), _FONT, scale, color, 1, cv2.LINE_AA)
  return image


def upscale(array: np.ndarray, factor: int) -> np.ndarray:
  """`(H, W, ...)` -> `(H * factor, W * factor, ...)`, nearest neighbour."""
  return np.repeat(np.repeat(np.asarray(array), factor, 0), factor, 1)


def _label_objects(panel: np.ndarray, objects: Sequence[dict], intrinsics: np.ndarray,
                   labels: dict) -> np.ndarray:
  """Each object's label (`labels[object_id]`, else its category) at its projected centre."""
  for obj in objects:
    if not obj.get("valid", True) or float(obj["translation"][2]) <= 1e-6:
      continue
    text = labels.get(obj.get("object_id"), obj.get("category", ""))
    u, v = geometry.project(np.asarray(obj["translation"], np.float64)[None], intrinsics)[0]
    put_label(panel, text, (int(u) - 4 * len(text), int(v)))
  return panel


def _header(width: int, text: str, height: int = 30) -> np.ndarray:
  bar = np.full((height, width, 3), 32, np.uint8)
  return put_label(bar, text, (8, height - 10), 0.6, outline=False)


def _legend(width: int) -> np.ndarray:
  """The colour key of the comparison figure: one line per item."""
  items = [(BOX_COLOR, "3D box edges"), (FRONT_COLOR, "front face (+X)"),
           (AXIS_COLORS[0], "axis X (front)"), (AXIS_COLORS[1], "axis Y (left)"),
           (AXIS_COLORS[2], "axis Z (up)")]
  bar = np.full((52, width, 3), 32, np.uint8)
  x = 8
  for color, text in items:
    cv2.line(bar, (x, 14), (x + 22, 14), color, 3)
    put_label(bar, text, (x + 28, 19), outline=False)
    x += 40 + cv2.getTextSize(text, _FONT, 0.5, 1)[0][0]
  put_label(bar, "NOCS (x, y, z) drawn as (R, G, B) in the mask; label: category and the "
            "prediction's 3D IoU with its ground truth", (8, 44), outline=False)
  return bar


def comparison_figure(image: np.ndarray, intrinsics: Any, predicted: tuple, ground_truth: tuple,
                      labels: dict | None = None,
                      min_height: int = PANEL_MIN_HEIGHT) -> np.ndarray:
  """Input | prediction | ground truth, labelled, upscaled, with a colour legend.

  Args:
    image: `(H, W, 3)` uint8 RGB.
    intrinsics: `[fx, fy, cx, cy]` of `image`.
    predicted: `(objects, nocs (H, W, 3), mask (H, W) bool)`; objects as in
      `render_predictions`, with `object_id` and `category` for the labels.
    ground_truth: the same for the ground truth.
    labels: `object_id -> text` of the predicted objects (e.g. "car 0.42");
      default their categories. Ground-truth objects are labelled by category.
    min_height: panels are upscaled by the smallest integer factor reaching it
      (nearest neighbour; boxes and text drawn at the upscaled size).

  Returns:
    `(30 + H * f + 52, 3 * W * f, 3)` uint8 RGB, `f = ceil(min_height / H)`.
  """
  height, width = image.shape[:2]
  factor = max(1, -(-int(min_height) // height))
  # Continuous pixel coordinates scale exactly with the image (pixel-centre convention).
  k = np.asarray(intrinsics, np.float64) * factor
  big = upscale(image, factor)
  panels = [big.copy()]
  for (objects, nocs, mask), names in ((predicted, labels or {}), (ground_truth, {})):
    panel = render_predictions(big, k, objects, upscale(nocs, factor), upscale(mask, factor))
    panel = np.ascontiguousarray(panel)
    panels.append(_label_objects(panel, objects, k, names))
  titles = ("input", "prediction: NOCS + 3D boxes", "ground truth: NOCS + 3D boxes")
  columns = [np.concatenate([_header(big.shape[1], t), p], 0) for t, p in zip(titles, panels)]
  body = np.concatenate(columns, 1)
  return np.concatenate([body, _legend(body.shape[1])], 0)


def write_png(path: str | pathlib.Path, image_rgb: np.ndarray) -> None:
  """Writes an RGB uint8 image as PNG (OpenCV wants BGR)."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  if not cv2.imwrite(str(path), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)):
    raise OSError(f"could not write {path}")


def read_png(path: str | pathlib.Path) -> np.ndarray:
  """An RGB uint8 PNG written by `write_png`, as `(H, W, 3)` RGB."""
  image = cv2.imread(str(path), cv2.IMREAD_COLOR)
  if image is None:
    raise OSError(f"could not read {path}")
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def write_ply(path: str | pathlib.Path, points: np.ndarray, colors: np.ndarray) -> None:
  """Writes a coloured point cloud as binary little-endian PLY.

  Args:
    path: output file.
    points: `(N, 3)` float positions (metres, camera frame).
    colors: `(N, 3)` uint8 RGB.
  """
  points = np.asarray(points, np.float32).reshape(-1, 3)
  colors = np.asarray(colors, np.uint8).reshape(-1, 3)
  if len(points) != len(colors):
    raise ValueError(f"{len(points)} points but {len(colors)} colours")
  vertex = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                        ("red", "u1"), ("green", "u1"), ("blue", "u1")])
  vertex["x"], vertex["y"], vertex["z"] = points.T
  vertex["red"], vertex["green"], vertex["blue"] = colors.T
  header = ("ply\nformat binary_little_endian 1.0\n"
            f"element vertex {len(points)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\n"
            "end_header\n")
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  with open(path, "wb") as f:
    f.write(header.encode("ascii"))
    f.write(vertex.tobytes())


def tile(images: Iterable[np.ndarray], columns: int = 4) -> np.ndarray:
  """Tiles same-size `(H, W, 3)` images into a grid (for summaries)."""
  images = list(images)
  if not images:
    raise ValueError("nothing to tile")
  h, w, c = images[0].shape
  rows = -(-len(images) // columns)
  grid = np.zeros((rows * h, min(columns, len(images)) * w, c), images[0].dtype)
  for k, img in enumerate(images):
    r, col = divmod(k, columns)
    grid[r * h:(r + 1) * h, col * w:(col + 1) * w] = img
  return grid
