"""Semantic validation of release folders (SPEC §3) and the NOCS convention check.

Every problem is reported as `Problem(where, message)` with `where` the
frame's `omninocs_name` (or the metadata file for file-level problems), so one
bad entry never hides the others. Checks, per frame:

  * paths: `omninocs_name` (map prefix, relative to the release root) and
    `image_name` (relative to the source image root) must be relative and must
    not climb out of their root;
  * `nocs_image_downscale` finite and >= 1; intrinsics finite with fx, fy > 0;
    `image_size` (when present) positive;
  * objects: rotation orthonormal with det +1 (`geometry.rotation_error`),
    translation finite, size finite and > 0, object_id in 1..65534 (0 is the
    background and 65535 the unknown label of the instance map) and unique in
    the frame, a non-empty category name (any name: one the category table of
    `data.categories` does not know is listed, not a problem), score / box2d
    finite when present;
  * maps (unless `check_maps=False`): both PNGs exist and decode as 16-bit
    (NOCS with 4 channels, instances with 1), both have the same size, every
    id in the instance map other than 0 and 65535 is an object of the frame,
    and the map size matches the image size / downscale:

      - with `image_size = (H, W)` in the metadata: `h` must be
        `floor(H / d)` or `ceil(H / d)` (same for `w`);
      - without it, the image size is unknown and is estimated from the
        principal point, `(2 cy, 2 cx)`: the map must satisfy
        `|h d - 2 cy| <= 0.25 h d + d` (same for `w` with `cx`). This
        tolerates off-centre principal points (KITTI's is ~2% off) and still
        catches a wrong downscale (a factor of 1.5 or more).

  * the source image (only with `images_root`, `check_frame_image`): it exists
    under `<images_root>/<subset>/<image_name>`, decodes as `data.images`
    reads it for the TFDS build, matches `image_size` when present, and fits
    the maps at the downscale (the first rule above, with the decoded size).

  Frames with no objects are valid. Across frames, `omninocs_name` must be
  unique (the maps would overwrite each other).

NOCS convention: for each object with at least `MIN_CONVENTION_POINTS` valid
NOCS pixels, under `"diagonal"` its NOCS must lie inside the box
`0.5 ± s / (2 ||s||)`; under `"per_axis"` it fills `[0, 1]^3`. An object votes
`"per_axis"` when more than 2% of its valid NOCS lie outside the diagonal box
by more than `CONVENTION_TOLERANCE` on some axis, else `"diagonal"`. The
folder's convention is the vote of >= 90% of the objects, `"mixed"` otherwise,
`"unknown"` with no votes.

Map pixel alignment: each voting object's valid NOCS pixels, taken back to the
camera (its vote's normalisation) and projected with the frame's intrinsics,
land where the release sampled them; `object_alignment_offset` sums their
offset from the block centres `(d (j + 0.5), d (i + 0.5))`. A frame's mean
offset votes `"block"` (0) or `"subsample"` (`-(d - 1) / 2`) within
`ALIGNMENT_TOLERANCE_PX`, else `"other"` (`alignment_from_offset`);
`AlignmentTally` keeps them per subset and downscale (`data.conventions`).

Instance masks: an object's instance-map pixels are its mask annotation only when
they cover it densely. A LiDAR-derived instance map (the projected scan points)
holds isolated points or one-pixel scan lines. `object_mask_fill` measures each
object: `fill` (its pixels over the map-pixel area of its projected 3D box,
`projected_box`), `thin` (the share of its pixels that lack a 4-neighbour of the
object vertically or horizontally: a point, or on a one-pixel-thin line) and
`largest_piece` (the share in its largest 8-connected piece). It is point-like
when `thin >= POINT_LIKE_MIN_THIN` and `largest_piece <= POINT_LIKE_MAX_PIECE`:
many thin pieces. A dense mask is one thick piece or a few; a one-pixel sliver of
an occluded object is thin but one piece. The TFDS build gives objects that are
point-like or without pixels `has_mask = False`; `MaskTally` counts them per
subset for the build's record and the validator's report. `fill` is recorded,
not decided on: occluded dense objects fill under 1 % of their box.
"""

import collections
import dataclasses
import json
import math
import pathlib
from typing import Any, Iterable, NamedTuple

import cv2
import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data import categories
from nocsformer_jax.data import images
from nocsformer_jax.data import release

MIN_CONVENTION_POINTS = 20
CONVENTION_TOLERANCE = 0.01  # NOCS units; > uint16 quantisation and resampling noise.
_OUTSIDE_FRACTION = 0.02
_MAJORITY = 0.9
# A frame's mean map offset within this of a rule's (image pixels) votes for that rule; the
# rules differ by (d - 1) / 2 >= 0.5 px at d >= 2. Dense maps measure to ~1e-4 px; LiDAR maps
# splatted to the nearest pixel scatter +-d/2 per point and average out over a frame.
ALIGNMENT_TOLERANCE_PX = 0.2
_SHOWN_ALIGNMENT_FRAMES = 5
# Point-like instance maps (`object_mask_fill`). Simulated LiDAR scans as instance maps
# (`synthetic.LidarPattern`, 2.5-12 map px between lines) measure thin = 1.000 on every
# object; dense synthetic objects reach 0.8 only as slivers (2 of 7639 at 192x192).
POINT_LIKE_MIN_THIN = 0.8
# Scans fall apart into points or lines (99 % of objects <= 0.33-0.74 in one piece); a thin
# dense sliver stays one piece (>= 0.739 of the standard synthetic build's thin objects).
POINT_LIKE_MAX_PIECE = 0.5
# Near plane (metres) a 3D box is clipped to before projecting it (`projected_box`).
NEAR_PLANE = 1e-2
_SHOWN_MASK_OBJECTS = 5
MASK_KINDS = ("mask", "point_like", "absent")  # `MaskFill.kind`.


class AlignmentOffset(NamedTuple):
  """Sums over one frame's valid NOCS pixels of (projected point - block centre), pixels."""
  sum_du: float
  sum_dv: float
  pixels: int

  @property
  def mean(self) -> tuple[float, float]:
    return self.sum_du / self.pixels, self.sum_dv / self.pixels


def alignment_from_offset(offset: tuple[float, float], downscale: float) -> str:
  """The rule a mean offset (image pixels, from the block centre) fits at `downscale`.

  `"block"` (0) or `"subsample"` (`-(d - 1) / 2` on both axes); `"any"` at
  `d = 1`, where both are the same; `"other"` if it fits neither.
  """
  # Each rule's centre minus the block centre, image pixels (-shift in map pixels * d).
  rules = {name: -geometry.map_pixel_shift(downscale, name) * float(downscale)
           for name in geometry.MAP_ALIGNMENTS}
  fits = [name for name, r in rules.items()
          if max(abs(offset[0] - r), abs(offset[1] - r)) <= ALIGNMENT_TOLERANCE_PX]
  if not fits:
    return "other"
  return "any" if len(fits) > 1 else fits[0]


def object_alignment_offset(nocs: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                            obj: release.ObjectAnnotation, intrinsics: np.ndarray,
                            downscale: float, normalization: str) -> AlignmentOffset:
  """Offset sums of one object's valid NOCS pixels `nocs (N, 3)` at map `(rows, cols)`.

  Each pixel's NOCS + the object's box give a camera point; it projects (the
  library's intrinsics, converted from the release's OpenCV ones) to where the
  release sampled the pixel. The offset is that point minus the block centre
  `(d (j + 0.5), d (i + 0.5))`.
  """
  points = geometry.camera_from_nocs(nocs, obj.rotation, obj.translation, obj.size,
                                     normalization)
  front = points[:, 2] > 1e-6
  uv = geometry.project(points[front], intrinsics)
  centres = geometry.map_pixel_centre(np.stack([cols[front], rows[front]], -1), downscale)
  residual = uv - centres
  return AlignmentOffset(float(residual[:, 0].sum()), float(residual[:, 1].sum()),
                         int(front.sum()))


def projected_box(rotation: np.ndarray, translation: np.ndarray, size: np.ndarray,
                  intrinsics: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
  """2D extent of the projected 3D box, clipped to the image; `(4,)` x1, y1, x2, y2.

  The box's edges are clipped to the plane `Z = NEAR_PLANE` first, so a box that
  reaches behind the camera projects correctly. A box entirely behind the
  camera or outside the image gives a degenerate (zero-area) box.
  """
  corners = geometry.box_corners(rotation, translation, size)
  points = [c for c in corners if c[2] >= NEAR_PLANE]
  for a, b in geometry.BOX_EDGES:
    za, zb = corners[a, 2], corners[b, 2]
    if (za - NEAR_PLANE) * (zb - NEAR_PLANE) < 0:
      t = (NEAR_PLANE - za) / (zb - za)
      points.append(corners[a] + t * (corners[b] - corners[a]))
  h, w = image_hw
  if not points:
    return np.zeros(4, np.float32)
  uv = geometry.project(np.stack(points), intrinsics)
  x1, y1 = np.clip(uv.min(0), 0, [w, h])
  x2, y2 = np.clip(uv.max(0), 0, [w, h])
  return np.asarray([x1, y1, max(x1, x2), max(y1, y2)], np.float32)


@dataclasses.dataclass(frozen=True)
class MaskFill:
  """How one object's instance-map pixels fill it (`object_mask_fill`).

  pixels: its instance-map pixels; box_pixels: the area of its projected 3D box
  on the map grid (map pixels, clipped to the map); thin: the share of its
  pixels with no pixel of the object above or below, or none left or right
  (4-neighbours); largest_piece: the share in its largest 8-connected piece
  (0 without pixels).
  """
  pixels: int
  box_pixels: float
  thin: float
  largest_piece: float

  @property
  def fill(self) -> float | None:
    """pixels / box_pixels; None when the projected box has no area."""
    return self.pixels / self.box_pixels if self.box_pixels > 0 else None

  @property
  def absent(self) -> bool:
    return self.pixels == 0

  @property
  def point_like(self) -> bool:
    """Isolated points or one-pixel lines in several pieces (a LiDAR projection)."""
    return (not self.absent and self.thin >= POINT_LIKE_MIN_THIN
            and self.largest_piece <= POINT_LIKE_MAX_PIECE)

  @property
  def has_mask(self) -> bool:
    """The pixels are a mask annotation: present and not point-like."""
    return not self.absent and not self.point_like

  @property
  def kind(self) -> str:
    """One of `MASK_KINDS`."""
    return "absent" if self.absent else "point_like" if self.point_like else "mask"


def object_mask_fill(pixels: np.ndarray, obj: release.ObjectAnnotation, intrinsics: np.ndarray,
                     downscale: float) -> MaskFill:
  """Measures how an object's instance-map pixels fill it (the module doc).

  Args:
    pixels: `(h, w)` bool, the object's pixels of the instance map
      (`instances == obj.object_id`).
    obj: the object (its 3D box gives `box_pixels`).
    intrinsics: `(4,)` full-resolution intrinsics (the library's convention).
    downscale: the frame's `nocs_image_downscale`.
  """
  pixels = np.asarray(pixels, bool)
  h, w = pixels.shape
  d = float(downscale)
  box = projected_box(obj.rotation, obj.translation, obj.size, intrinsics, (h * d, w * d)) / d
  box_pixels = float((box[2] - box[0]) * (box[3] - box[1]))
  rows = np.flatnonzero(pixels.any(axis=1))
  if rows.size == 0:
    return MaskFill(0, box_pixels, 0.0, 0.0)
  cols = np.flatnonzero(pixels.any(axis=0))
  crop = np.pad(pixels[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1], 1)
  centre = crop[1:-1, 1:-1]
  vertical = crop[:-2, 1:-1] | crop[2:, 1:-1]
  horizontal = crop[1:-1, :-2] | crop[1:-1, 2:]
  n = int(centre.sum())
  thin = int((centre & ~(vertical & horizontal)).sum()) / n
  _, _, stats, _ = cv2.connectedComponentsWithStats(centre.astype(np.uint8), connectivity=8)
  largest = int(stats[1:, cv2.CC_STAT_AREA].max()) / n
  return MaskFill(n, box_pixels, thin, largest)


@dataclasses.dataclass
class MaskTally:
  """The instance masks of one subset: objects per `MaskFill.kind`, fills, examples."""
  subset: str
  counts: collections.Counter = dataclasses.field(default_factory=collections.Counter)
  fills: list[float] = dataclasses.field(default_factory=list)
  example_objects: dict[str, list[str]] = dataclasses.field(
      default_factory=lambda: collections.defaultdict(list))

  def add_object(self, name: str, kind: str, fill: float | None) -> None:
    """Adds one object (`name` e.g. `"<omninocs_name>#<object_id>"`): its kind and fill."""
    self.counts[kind] += 1
    if kind != "absent" and fill is not None:
      self.fills.append(float(fill))
    if kind != "mask" and len(self.example_objects[kind]) < _SHOWN_MASK_OBJECTS:
      self.example_objects[kind].append(name)

  @property
  def median_fill(self) -> float | None:
    """Median fill of the objects with pixels (None: none)."""
    return float(np.median(self.fills)) if self.fills else None

  def record(self) -> dict[str, Any]:
    """JSON-able summary: objects, with_mask, point_like, absent, median_fill, examples."""
    return {"objects": int(sum(self.counts.values())), "with_mask": int(self.counts["mask"]),
            "point_like": int(self.counts["point_like"]), "absent": int(self.counts["absent"]),
            "median_fill": self.median_fill,
            "example_objects": {k: list(v) for k, v in sorted(self.example_objects.items())}}

  def summary(self) -> str:
    """One line: the counts and the median fill."""
    fill = "-" if self.median_fill is None else f"{self.median_fill:.3f}"
    return (f"{sum(self.counts.values())} objects: {self.counts['mask']} with a mask, "
            f"{self.counts['point_like']} point-like, {self.counts['absent']} without pixels; "
            f"median fill {fill}")


def masks_record(tallies: dict[str, MaskTally]) -> dict[str, Any]:
  """The dataset's mask record: totals over the subsets and one `MaskTally.record` each."""
  subsets = {name: tally.record() for name, tally in sorted(tallies.items())}
  totals = {k: int(sum(r[k] for r in subsets.values()))
            for k in ("objects", "with_mask", "point_like", "absent")}
  return {**totals, "subsets": subsets}


@dataclasses.dataclass
class Problem:
  where: str  # Frame omninocs_name, or metadata file name.
  message: str

  def __str__(self) -> str:
    return f"{self.where}: {self.message}"


@dataclasses.dataclass
class ValidationReport:
  """What `validate_release` found."""
  root: str
  metadata_files: list[str] = dataclasses.field(default_factory=list)
  num_frames: int = 0
  num_frames_without_objects: int = 0
  num_objects: int = 0
  frames_per_file: dict[str, int] = dataclasses.field(default_factory=dict)
  categories: collections.Counter = dataclasses.field(default_factory=collections.Counter)
  # The same names per subset, as the TFDS build records them (`conventions.categories_record`).
  subset_categories: dict[str, collections.Counter] = dataclasses.field(
      default_factory=lambda: collections.defaultdict(collections.Counter))
  convention_votes: collections.Counter = dataclasses.field(default_factory=collections.Counter)
  # The same votes per subset: the TFDS build records one convention per subset.
  subset_convention_votes: dict[str, collections.Counter] = dataclasses.field(
      default_factory=lambda: collections.defaultdict(collections.Counter))
  # Map-alignment evidence per subset (`AlignmentTally`), as the build records it.
  subset_alignment: dict[str, "AlignmentTally"] = dataclasses.field(default_factory=dict)
  # "<omninocs_name>#<object_id>" of objects with no pixel in their instance map (allowed).
  objects_without_pixels: list[str] = dataclasses.field(default_factory=list)
  # Instance masks per subset (`MaskTally`), as the build records them.
  subset_masks: dict[str, MaskTally] = dataclasses.field(default_factory=dict)
  num_images_checked: int = 0  # Frames whose source image was looked for (`images_root`).
  problems: list[Problem] = dataclasses.field(default_factory=list)

  @property
  def ok(self) -> bool:
    return not self.problems

  @property
  def bad_frames(self) -> set[str]:
    return {p.where for p in self.problems}

  @property
  def convention(self) -> str:
    return convention_from_votes(self.convention_votes)

  def format(self, max_problems: int | None = None) -> str:
    """Human-readable report."""
    lines = [f"release root: {self.root}",
             f"metadata files: {len(self.metadata_files)}"]
    for name in self.metadata_files:
      lines.append(f"  {name}: {self.frames_per_file.get(name, 0)} frames")
    lines.append(f"frames: {self.num_frames} ({self.num_frames_without_objects} without objects)")
    lines.append(f"objects: {self.num_objects}")
    if self.num_images_checked:
      lines.append(f"source images checked: {self.num_images_checked}")
    if self.objects_without_pixels:
      shown = ", ".join(self.objects_without_pixels[:5])
      more = " ..." if len(self.objects_without_pixels) > 5 else ""
      lines.append(f"  without a pixel in the instance map (kept as box labels, no mask "
                   f"or NOCS targets): {len(self.objects_without_pixels)} ({shown}{more})")
    if self.subset_masks:
      lines.append("instance masks per subset (point-like: isolated points or one-pixel lines, "
                   "e.g. projected LiDAR; the TFDS build gives point-like objects and those "
                   "without pixels has_mask=False; fill: pixels / projected 3D box):")
    for subset, tally in sorted(self.subset_masks.items()):
      shown = "; ".join(f"{kind}: {', '.join(names)}"
                        for kind, names in sorted(tally.example_objects.items()))
      lines.append(f"  {subset}: {tally.summary()}" + (f" (e.g. {shown})" if shown else ""))
    unknown = sorted(n for n in self.categories if not categories.is_known(n))
    lines.append(f"categories: {len(self.categories)} ({len(unknown)} not in the category "
                 "table, kept with symmetry 'none': marked *)")
    for subset, names in sorted(self.subset_categories.items()):
      lines.append(f"  {subset}: " + ", ".join(
          f"{name}{'*' if name in unknown else ''} {count}"
          for name, count in sorted(names.items(), key=lambda kv: (-kv[1], kv[0]))))
    votes = ", ".join(f"{k} {v}" for k, v in sorted(self.convention_votes.items())) or "no objects with NOCS"
    lines.append(f"NOCS convention detected: {self.convention} ({votes})")
    for subset, subset_votes in sorted(self.subset_convention_votes.items()):
      total = sum(subset_votes.values())
      shares = ", ".join(f"{k} {v} = {100 * v / total:.1f} %"
                         for k, v in sorted(subset_votes.items()))
      lines.append(f"  {subset}: {convention_from_votes(subset_votes)} ({shares} of the "
                   "objects with NOCS)")
    if self.subset_alignment:
      lines.append("map pixel alignment (mean offset of the NOCS points from the block "
                   "centres; block 0, subsample -(d - 1) / 2):")
    for subset, tally in sorted(self.subset_alignment.items()):
      per_d = "; ".join(
          f"d={d:g}: ({tally.mean_offset(d)[0]:+.4f}, {tally.mean_offset(d)[1]:+.4f}) px over "
          f"{tally.offset_sums[d][2]} pixels, frames "
          + ", ".join(f"{k} {v}" for k, v in sorted(tally.frame_votes[d].items()))
          for d in sorted(tally.frame_votes))
      lines.append(f"  {subset}: {tally.convention} ({per_d})")
    lines.append(f"bad entries: {len(self.problems)}")
    shown = self.problems if max_problems is None else self.problems[:max_problems]
    lines.extend(f"  BAD {p}" for p in shown)
    if len(shown) < len(self.problems):
      lines.append(f"  ... and {len(self.problems) - len(shown)} more")
    lines.append("OK" if self.ok else "FAILED")
    return "\n".join(lines)


def convention_from_votes(votes: collections.Counter) -> str:
  total = sum(votes.values())
  if total == 0:
    return "unknown"
  best, count = max(votes.items(), key=lambda kv: kv[1])
  return best if count >= _MAJORITY * total else "mixed"


@dataclasses.dataclass
class AlignmentTally:
  """Map-alignment evidence of one subset: per downscale, offsets and frame votes."""
  subset: str
  # downscale -> [sum du, sum dv, pixels]; frame votes and example frames per downscale.
  offset_sums: dict[float, list[float]] = dataclasses.field(default_factory=dict)
  frame_votes: dict[float, collections.Counter] = dataclasses.field(default_factory=dict)
  example_frames: dict[float, dict[str, list[str]]] = dataclasses.field(default_factory=dict)

  def add_frame(self, frame_name: str, downscale: float,
                offset: "AlignmentOffset | None") -> None:
    """Adds one frame's `MapCheck.alignment` (None: no usable pixels)."""
    if offset is None:
      return
    d = float(downscale)
    sums = self.offset_sums.setdefault(d, [0.0, 0.0, 0])
    sums[0] += offset.sum_du
    sums[1] += offset.sum_dv
    sums[2] += offset.pixels
    kind = alignment_from_offset(offset.mean, d)
    self.frame_votes.setdefault(d, collections.Counter())[kind] += 1
    shown = self.example_frames.setdefault(d, collections.defaultdict(list))[kind]
    if len(shown) < _SHOWN_ALIGNMENT_FRAMES:
      shown.append(frame_name)

  def mean_offset(self, downscale: float) -> tuple[float, float]:
    du, dv, n = self.offset_sums[float(downscale)]
    return du / n, dv / n

  @property
  def convention(self) -> str:
    """`"block"`, `"subsample"`, `"mixed"`, `"other"` or `"unknown"` (no dense NOCS)."""
    kinds = set()
    for d, votes in self.frame_votes.items():
      kinds |= {k for k in votes if not (k == "any" and d == 1.0)}
    if "other" in kinds:
      return "other"
    if len(kinds) > 1:
      return "mixed"
    if kinds:
      return kinds.pop()
    return "block" if self.frame_votes else "unknown"  # Only d = 1: every rule is the same.

  def disagreement(self) -> str | None:
    """None unless `convention` is `"mixed"` or `"other"`; else a message with the numbers."""
    if self.convention not in ("mixed", "other"):
      return None
    parts = []
    for d in sorted(self.frame_votes):
      du, dv = self.mean_offset(d)
      votes = ", ".join(f"{kind}: {count} frame(s), e.g. {', '.join(self.example_frames[d][kind])}"
                        for kind, count in sorted(self.frame_votes[d].items()))
      parts.append(f"downscale {d:g}: mean offset ({du:+.3f}, {dv:+.3f}) px ({votes})")
    return (f"subset {self.subset!r}: its maps fit no single pixel alignment "
            f"({'; '.join(parts)}); expected 0 (block-centred maps) or -(d - 1) / 2 "
            "(subsampled maps) with OpenCV-convention intrinsics")

  def record(self) -> dict[str, Any]:
    """JSON-able summary: the rule and, per downscale, the mean offset and frame votes."""
    return {"convention": self.convention,
            "downscales": {f"{d:g}": {"mean_offset_px": list(self.mean_offset(d)),
                                      "pixels": int(self.offset_sums[d][2]),
                                      "frame_votes": dict(sorted(self.frame_votes[d].items())),
                                      "example_frames": {k: list(v) for k, v in sorted(
                                          self.example_frames[d].items())}}
                           for d in sorted(self.frame_votes)}}


def _finite(x: Any) -> bool:
  return bool(np.all(np.isfinite(np.asarray(x, np.float64))))


def check_frame_metadata(frame: release.Frame) -> list[str]:
  """Problems of one frame's metadata (no disk access)."""
  out = []
  for what, path in (("omninocs_name", frame.omninocs_name), ("image_name", frame.image_name)):
    try:
      release.resolve(".", path)
    except release.ReleaseError as e:
      out.append(f"{what}: {e}")
  d = frame.nocs_image_downscale
  if not math.isfinite(d) or d < 1:
    out.append(f"nocs_image_downscale {d!r} must be finite and >= 1")
  k = np.asarray(frame.intrinsics, np.float64)
  if not _finite(k):
    out.append(f"intrinsics {k.tolist()} contain NaN or Inf")
  elif k[0] <= 0 or k[1] <= 0:
    out.append(f"intrinsics fx, fy = {k[0]}, {k[1]} must be > 0")
  if frame.image_size is not None and min(frame.image_size) <= 0:
    out.append(f"image_size {frame.image_size} must be positive")
  seen = set()
  for obj in frame.objects:
    tag = f"object {obj.object_id}"
    if obj.object_id in seen:
      out.append(f"{tag}: duplicate object_id")
    seen.add(obj.object_id)
    if not 0 < obj.object_id < release.UNKNOWN_ID:
      out.append(f"{tag}: object_id must be in 1..{release.UNKNOWN_ID - 1} "
                 f"(0 = background, {release.UNKNOWN_ID} = unknown)")
    if not categories.normalize_name(obj.category):
      out.append(f"{tag}: empty category name {obj.category!r}")
    err = geometry.rotation_error(obj.rotation)
    if err is not None:
      out.append(f"{tag}: {err}")
    if not _finite(obj.translation):
      out.append(f"{tag}: translation {np.asarray(obj.translation).tolist()} contains NaN or Inf")
    size = np.asarray(obj.size, np.float64)
    if not _finite(size):
      out.append(f"{tag}: size {size.tolist()} contains NaN or Inf")
    elif np.any(size <= 0):
      out.append(f"{tag}: size {size.tolist()} must be > 0")
    if obj.score is not None and not math.isfinite(obj.score):
      out.append(f"{tag}: score {obj.score} is not finite")
    if obj.box2d is not None and not _finite(obj.box2d):
      out.append(f"{tag}: box2d {np.asarray(obj.box2d).tolist()} contains NaN or Inf")
  return out


def expected_map_size_problem(frame: release.Frame, map_hw: tuple[int, int],
                              image_hw: tuple[int, int] | None = None) -> str | None:
  """Why a map of size `map_hw` does not fit the frame (the rule in the module doc).

  `image_hw`, the decoded image's `(H, W)`, takes the place of the metadata
  `image_size` when given.
  """
  h, w = map_hw
  d = frame.nocs_image_downscale
  if not math.isfinite(d) or d < 1:
    return None  # Reported by check_frame_metadata.
  known_hw, what = ((image_hw, "the image") if image_hw is not None
                    else (frame.image_size, "image_size"))
  if known_hw is not None:
    big_h, big_w = known_hw
    ok_h = {math.floor(big_h / d + 1e-6), math.ceil(big_h / d - 1e-6)}
    ok_w = {math.floor(big_w / d + 1e-6), math.ceil(big_w / d - 1e-6)}
    if h not in ok_h or w not in ok_w:
      return (f"map size {h}x{w} does not match {what} {big_h}x{big_w} / downscale {d:g} "
              f"(expected {sorted(ok_h)}x{sorted(ok_w)})")
    return None
  _, _, cx, cy = np.asarray(frame.intrinsics, np.float64)
  if not (math.isfinite(cx) and math.isfinite(cy)):
    return None
  for size, centre, axis in ((h, cy, "height"), (w, cx, "width")):
    if abs(size * d - 2 * centre) > 0.25 * size * d + d:
      return (f"map {axis} {size} x downscale {d:g} = {size * d:g} px is inconsistent with the "
              f"intrinsics (2 * c = {2 * centre:g} px); wrong nocs_image_downscale or intrinsics?")
  return None


def image_problems(frame: release.Frame, image_hw: tuple[int, int],
                   map_hw: tuple[int, int] | None) -> list[str]:
  """Why a decoded `(H, W)` image does not fit its frame.

  With a metadata `image_size`, the image must have that size (`check_frame_maps`
  already holds the maps to it). Without one, the maps (`map_hw`, None if
  unreadable) must fit the decoded size at the downscale: the exact rule, where
  the maps alone could only be checked against the principal point.
  """
  if frame.image_size is not None:
    if tuple(frame.image_size) == tuple(image_hw):
      return []
    return [f"image is {image_hw[0]}x{image_hw[1]} but the metadata image_size is "
            f"{frame.image_size[0]}x{frame.image_size[1]}"]
  err = None if map_hw is None else expected_map_size_problem(frame, map_hw, image_hw)
  return [] if err is None else [err]


def check_frame_image(images_root: Any, frame: release.Frame,
                      map_hw: tuple[int, int] | None) -> list[str]:
  """Problems of the frame's source image (`data.images`): its path, decoding, size."""
  try:
    path = images.image_path(images_root, frame)
    _, image_hw = images.read_image(path, frame.omninocs_name)
  except release.ReleaseError as e:
    return [_strip_frame(str(e), frame)]
  return image_problems(frame, image_hw, map_hw)


def object_convention_vote(nocs: np.ndarray, size: np.ndarray) -> str | None:
  """`"diagonal"` / `"per_axis"` for one object's valid NOCS `(N, 3)`, None if too few."""
  if len(nocs) < MIN_CONVENTION_POINTS:
    return None
  size = np.asarray(size, np.float64)
  if not _finite(size) or np.any(size <= 0):
    return None
  half = size / (2 * np.linalg.norm(size))
  outside = np.any(np.abs(nocs - 0.5) > half + CONVENTION_TOLERANCE, axis=-1)
  return "per_axis" if outside.mean() > _OUTSIDE_FRACTION else "diagonal"


class MapCheck(NamedTuple):
  """What `check_frame_maps` found in one frame's maps."""
  problems: list[str]
  convention_votes: list[str]
  ids_without_pixels: list[int]
  # (h, w) of the instance map (else of the NOCS map); None if neither decodes.
  map_hw: tuple[int, int] | None
  # Map-alignment evidence of the objects that voted on the convention (None: none did).
  alignment: AlignmentOffset | None = None
  # `object_mask_fill` of each object, in `frame.objects` order (empty: maps not compared).
  mask_fills: tuple[MaskFill, ...] = ()


def check_frame_maps(root: Any, frame: release.Frame) -> MapCheck:
  """Problems, NOCS convention votes, objects without a pixel and mask fills of one
  frame's maps.

  An object without pixels, or with point-like ones, is allowed (a box label, e.g.
  fully occluded, or a LiDAR projection: the TFDS build keeps it with
  `has_mask = False`), so it is counted, not a problem.
  """
  try:
    raw = release.read_nocs_raw(root, frame)
  except release.ReleaseError as e:
    raw, problems = None, [_strip_frame(str(e), frame)]
  else:
    problems = []
  try:
    inst = release.read_instances(root, frame)
  except release.ReleaseError as e:
    inst = None
    problems.append(_strip_frame(str(e), frame))
  for image, what in ((raw, "NOCS"), (inst, "instances")):
    if image is not None:
      err = expected_map_size_problem(frame, image.shape[:2])
      if err is not None:
        problems.append(f"{what} {err}")
  votes, empty = [], []
  map_hw = inst.shape[:2] if inst is not None else raw.shape[:2] if raw is not None else None
  if raw is not None and inst is not None:
    if raw.shape[:2] != inst.shape:
      problems.append(f"NOCS map is {raw.shape[0]}x{raw.shape[1]} but instances map is "
                      f"{inst.shape[0]}x{inst.shape[1]}")
      return MapCheck(problems, votes, empty, map_hw)
    known = {o.object_id for o in frame.objects}
    ids = set(np.unique(inst).tolist()) - {release.BACKGROUND_ID, release.UNKNOWN_ID}
    unknown = sorted(ids - known)
    if unknown:
      problems.append(f"instances map has object ids {unknown[:10]} not in the metadata")
    nocs, valid = release.nocs_from_raw(raw)
    offsets, fills = [], []
    for obj in frame.objects:
      pixels = inst == obj.object_id
      fills.append(object_mask_fill(pixels, obj, frame.intrinsics, frame.nocs_image_downscale))
      if fills[-1].absent:
        empty.append(obj.object_id)
      rows, cols = np.nonzero(valid & pixels)
      vote = object_convention_vote(nocs[rows, cols], obj.size)
      if vote is not None:
        votes.append(vote)
        offsets.append(object_alignment_offset(
            nocs[rows, cols], rows, cols, obj, frame.intrinsics, frame.nocs_image_downscale,
            vote))
    total = AlignmentOffset(*(sum(o[i] for o in offsets) for i in range(3)))
    return MapCheck(problems, votes, empty, map_hw, total if total.pixels else None,
                    tuple(fills))
  return MapCheck(problems, votes, empty, map_hw)


def _strip_frame(message: str, frame: release.Frame) -> str:
  prefix = f"frame {frame.omninocs_name!r}: "
  return message[len(prefix):] if message.startswith(prefix) else message


def check_frame(root: Any, frame: release.Frame,
                check_maps: bool = True) -> tuple[list[str], MapCheck | None]:
  """One frame's problems and, if its maps were read, what `check_frame_maps` found.

  The one frame check of the validator and the TFDS build: the metadata, then
  (with `check_maps`, and only when `omninocs_name` is a path that may be read)
  the maps.
  """
  problems = check_frame_metadata(frame)
  if not check_maps or any(p.startswith("omninocs_name:") for p in problems):
    return problems, None
  maps = check_frame_maps(root, frame)
  return problems + maps.problems, maps


def validate_frame(root: Any, frame: release.Frame, check_maps: bool = True) -> list[str]:
  """All problems of one frame (empty list = valid)."""
  return check_frame(root, frame, check_maps)[0]


def _iter_entries(path: pathlib.Path, subset: str, split: str,
                  report: ValidationReport) -> Iterable[release.Frame]:
  try:
    with open(path, "r", encoding="utf-8") as f:
      entries = json.load(f)
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    report.problems.append(Problem(path.name, f"cannot read metadata: {e}"))
    return
  if not isinstance(entries, list):
    report.problems.append(Problem(path.name, "metadata is not a JSON list of frames"))
    return
  for index, entry in enumerate(entries):
    try:
      yield release.frame_from_json(entry, subset, split)
    except release.ReleaseError as e:
      name = entry.get("omninocs_name") if isinstance(entry, dict) else None
      where = str(name) if isinstance(name, str) else f"{path.name} entry {index}"
      report.problems.append(Problem(where, _strip_prefix(str(e))))


def _strip_prefix(message: str) -> str:
  if message.startswith("frame ") and "': " in message:
    return message.split("': ", 1)[1]
  return message


def validate_release(root: Any, subset: str | None = None, split: str | None = None,
                     check_maps: bool = True, images_root: Any = None) -> ValidationReport:
  """Validates every frame of a release folder; never raises on bad entries.

  With `images_root` (the TFDS build's `<manual_dir>/images`), also decodes every
  frame's source image and checks its size against the metadata and the maps
  (`check_frame_image`): the checks the build would otherwise make hours in.
  """
  report = ValidationReport(root=str(root))
  try:
    files = release.metadata_files(root, subset, split)
  except release.ReleaseError as e:
    report.problems.append(Problem(str(root), str(e)))
    return report
  if not files:
    report.problems.append(Problem(str(root), f"no *{release.METADATA_SUFFIX} files found"))
  names = collections.Counter()
  for file_subset, file_split, path in files:
    report.metadata_files.append(path.name)
    if file_subset not in release.SUBSETS:
      report.problems.append(Problem(path.name, f"unknown subset {file_subset!r}; expected one "
                                     f"of {sorted(release.SUBSETS)} (or an alias)"))
    if file_split not in release.SPLITS:
      report.problems.append(Problem(path.name, f"unknown split {file_split!r}; expected one of "
                                     f"{release.SPLITS}"))
    count = 0
    for frame in _iter_entries(path, file_subset, file_split, report):
      count += 1
      names[frame.omninocs_name] += 1
      report.num_frames += 1
      report.num_objects += len(frame.objects)
      report.num_frames_without_objects += not frame.objects
      for obj in frame.objects:
        name = categories.category_name(obj.category)
        report.categories[name] += 1
        report.subset_categories[file_subset][name] += 1
      problems, maps = check_frame(root, frame, check_maps)
      map_hw = None
      if maps is not None:
        map_hw = maps.map_hw
        report.convention_votes.update(maps.convention_votes)
        if maps.convention_votes:
          report.subset_convention_votes[file_subset].update(maps.convention_votes)
        report.subset_alignment.setdefault(file_subset, AlignmentTally(file_subset)).add_frame(
            frame.omninocs_name, frame.nocs_image_downscale, maps.alignment)
        report.objects_without_pixels += [f"{frame.omninocs_name}#{i}"
                                          for i in maps.ids_without_pixels]
        masks = report.subset_masks.setdefault(file_subset, MaskTally(file_subset))
        for obj, fill in zip(frame.objects, maps.mask_fills):
          masks.add_object(f"{frame.omninocs_name}#{obj.object_id}", fill.kind, fill.fill)
      if images_root is not None and not any(p.startswith("image_name:") for p in problems):
        problems += check_frame_image(images_root, frame, map_hw)
        report.num_images_checked += 1
      report.problems.extend(Problem(frame.omninocs_name, p) for p in problems)
    report.frames_per_file[path.name] = count
  for name, count in sorted(names.items()):
    if count > 1:
      report.problems.append(Problem(name, f"omninocs_name used by {count} frames"))
  return report
