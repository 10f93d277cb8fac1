"""One synthetic frame: a random scene ray cast, shaded, and annotated in release format.

Shading is Lambertian under the scene's light, with a little pixel noise. The NOCS and
instance maps are computed by `nocs_prep.compute_maps` from the rendered depth and the
rendered instance ids, the same code that prepares real RGB-D data; objects with fewer than
`min_pixels` visible pixels are dropped from the annotation and their pixels become
unknown (65535).

Symmetric categories are labelled the way real annotations are: the label frame of a
bottle, bowl or can (`"z"` in `data.categories`) is the rendered frame turned about +Z by a
uniform angle, that of a table, box or books (`"z180"`) by 0 or 180 degrees with equal
odds, so the label's heading is arbitrary while the image is the same (the shape maps onto
itself; the texture stays with the rendered frame). The turn comes from its own stream
(`rng.spawn`), so the image and every other label are those of
`symmetric_labels="as_rendered"`.

With a `lidar.LidarPattern` the NOCS are sparse (on the scan's returns) and the masks dense;
the image, the boxes and the mask are those of the dense frame (the pattern is drawn after
everything else).
"""

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data import categories
from nocsformer_jax.data import nocs_prep
from nocsformer_jax.data import release
from nocsformer_jax.data.synthetic import raycast
from nocsformer_jax.data.synthetic import scenes
from nocsformer_jax.data.synthetic.lidar import LidarPattern

SYMMETRIC_LABELS = ("arbitrary", "as_rendered")


def _label_turn(rng: np.random.Generator, category: str) -> np.ndarray | None:
  """The turn about +Z from the rendered frame to the label frame (None: the same)."""
  kind = categories.symmetry(category)
  if kind == "z":
    return scenes.rot_z(rng.uniform(0, 2 * np.pi))
  if kind == "z180":
    return geometry.z_turns(2)[int(rng.random() < 0.5)]
  return None


def check_symmetric_labels(symmetric_labels: str) -> None:
  """Raises ValueError unless `symmetric_labels` is one of `SYMMETRIC_LABELS`."""
  if symmetric_labels not in SYMMETRIC_LABELS:
    raise ValueError(f"symmetric_labels must be one of {SYMMETRIC_LABELS}, got "
                     f"{symmetric_labels!r}")


def render_frame(rng: np.random.Generator, image_size: tuple[int, int] = (256, 256), *,
                 num_objects: tuple[int, int] = (3, 6), nocs_downscale: float = 1.0,
                 min_pixels: int | None = None, first_object_id: int | None = None,
                 normalization: str = "diagonal", map_alignment: str = "block",
                 lidar: LidarPattern | None = None,
                 symmetric_labels: str = "arbitrary") -> dict:
  """Renders one random scene and its release-format maps.

  Args:
    rng: the frame's generator (all randomness comes from it).
    image_size: `(H, W)` of the rendered image.
    num_objects: inclusive range of objects tried per scene (placement may drop some).
    nocs_downscale: image / NOCS-map resolution.
    min_pixels: objects with fewer visible pixels are dropped (their pixels
      become unknown); default `max(10, H * W / 2000)`.
    first_object_id: ids are `first, first + 1, ...`; default random in
      [1, 1000] so ids are not always 1..K.
    normalization: NOCS normalisation for `nocs_prep`.
    map_alignment: where the maps' pixels sit at `nocs_downscale > 1`
      (`geometry.MAP_ALIGNMENTS`); the NOCS of a map pixel is the surface
      point seen through its centre.
    lidar: NOCS (and the returned depth) only at this pattern's returns,
      masks dense (the module doc); None = dense NOCS.
    symmetric_labels: `"arbitrary"` (a symmetric object's label frame is its
      rendered frame turned by a random symmetry, the module doc) or
      `"as_rendered"`.

  Returns:
    dict with `image` uint8 `(H, W, 3)`, `depth` float32 `(H, W)` metres
    (0 = no surface or, with `lidar`, no return), `instance_ids` uint16
    `(H, W)` rendered ids (0 sky/ground, 65535 dropped objects), `intrinsics` `(4,)`, `objects`
    (list[release.ObjectAnnotation], canonical boxes), `nocs_raw` uint16
    `(h, w, 4)` and `instances` uint16 `(h, w)` (from `nocs_prep`),
    `object_coords` float32 `(H, W, 3)` the renderer's hit points in the
    object's (label) frame (for tests; NaN off objects), `regime` str.
  """
  check_symmetric_labels(symmetric_labels)
  label_rng = rng.spawn(1)[0]  # Its own stream: the scene's draws are unchanged.
  height, width = image_size
  scene = scenes.sample_scene(rng, image_size, num_objects)
  intr = scene["intrinsics"]
  uv = geometry.pixel_centers(height, width).reshape(-1, 2)
  depth, owner, normal, colour, local, d = raycast.cast_rays(scene, uv, height, width).values()

  # Lambertian shading (normals facing the camera).
  hit_any = np.isfinite(depth)
  flip = np.sum(normal * d, -1) > 0
  normal[flip] *= -1
  lam = np.clip(-(normal @ scene["light"]), 0, 1)
  shade = np.where(hit_any, 0.35 + 0.65 * lam, 1.0)
  rgb = colour * shade[:, None] + rng.normal(0, 0.012, colour.shape)
  image = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(height, width, 3)
  depth = np.where(hit_any, depth, 0.0).reshape(height, width)

  # Annotations: visible objects only; ids from the rendered owner map.
  min_pixels = max(10, height * width // 2000) if min_pixels is None else min_pixels
  first = int(rng.integers(1, 1001)) if first_object_id is None else first_object_id
  owner = owner.reshape(height, width)
  instance_ids = np.zeros((height, width), np.uint16)
  objects = []
  id_of_owner = np.full(len(scene["objects"]) + 1, release.BACKGROUND_ID, np.int64)  # [-1]: none.
  for k, obj in enumerate(scene["objects"]):
    pixels = owner == k
    if pixels.sum() < min_pixels:
      instance_ids[pixels] = release.UNKNOWN_ID
      id_of_owner[k] = release.UNKNOWN_ID
      continue
    object_id = first + len(objects)
    instance_ids[pixels] = object_id
    id_of_owner[k] = object_id
    rotation = obj["rotation"]
    turn = _label_turn(label_rng, obj["category"]) if symmetric_labels == "arbitrary" else None
    if turn is not None:  # Label frame = rendered frame turned: (R g^T, turn_nocs(n, g)).
      rotation = rotation @ turn.T
      on_object = owner.reshape(-1) == k
      local[on_object] = local[on_object] @ turn.T  # Hit points in the label frame.
    objects.append(release.ObjectAnnotation(
        object_id=object_id, category=obj["category"], rotation=rotation,
        translation=obj["translation"], size=obj["size"]))
  if lidar is not None:  # Drawn last: the dense version of the frame is the same frame.
    phase = (float(rng.uniform()), float(rng.uniform()))
    depth = np.where(lidar.returns(phase, uv, intr, rng).reshape(height, width), depth, 0.0)
  if nocs_downscale == 1:
    nocs_raw, instances = nocs_prep.compute_maps(
        depth, intr, objects, instance_ids, normalization=normalization)
  else:
    # Maps at 1/d: rays through the map pixels' own centres (`map_alignment`), so each map
    # pixel's NOCS is the surface seen exactly there (a block-splat of the full-res points
    # would be off its block centre by up to (d - 1) / 2 px). The maps are then computed on
    # the map grid as an image of its own: intrinsics in map pixels.
    h, w = nocs_prep.map_size(image_size, nocs_downscale)
    map_uv = geometry.pixel_centers(h, w, nocs_downscale, map_alignment).reshape(-1, 2)
    cast = raycast.cast_rays(scene, map_uv, height, w)
    map_depth = np.where(np.isfinite(cast["depth"]), cast["depth"], 0.0).reshape(h, w)
    map_ids = id_of_owner[cast["owner"]].reshape(h, w)
    if lidar is not None:  # The same beams on the map grid (a return per map pixel pitch).
      hits = lidar.returns(phase, map_uv, intr, rng, nocs_downscale).reshape(h, w)
      map_depth = np.where(hits, map_depth, 0.0)
    shift = geometry.map_pixel_shift(nocs_downscale, map_alignment)
    map_k = np.asarray(intr, np.float64) / nocs_downscale + [0.0, 0.0, shift, shift]
    nocs_raw, instances = nocs_prep.compute_maps(
        map_depth, map_k, objects, map_ids, normalization=normalization)
  return dict(image=image, depth=depth.astype(np.float32), instance_ids=instance_ids,
              intrinsics=intr, objects=objects, nocs_raw=nocs_raw, instances=instances,
              object_coords=local.reshape(height, width, 3).astype(np.float32),
              regime=scene["regime"])
