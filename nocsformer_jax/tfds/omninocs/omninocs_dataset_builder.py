r"""TFDS builder for OmniNOCS.

Built with the `tfds` command line, from the repository's TFDS folder (whose entry
subclasses `Builder`) or, from any directory, with the installed package:

  tfds build datasets/omninocs --config=synthetic
  tfds build omninocs --imports=nocsformer_jax.tfds.omninocs.omninocs_dataset_builder \
      --config=synthetic

`datasets/omninocs/README.md` documents the configs, features and records.

Configs (one `OmniNocsConfig` each):

  * one per release subset (`release.SUBSETS`: `kitti`, `vkitti`, ...): the frames
    of that subset from the manual release;
  * `all`: every subset found in the manual release;
  * `synthetic`, `synthetic_sparse`: generate the embedded synthetic scenes
    in-process (`nocsformer_jax.data.synthetic`), no manual data.

Every config reads the release through `nocsformer_jax.data.release` and
checks each frame with `nocsformer_jax.data.validation.validate_frame`. A bad
frame (malformed entry, failed validation, missing or undecodable image,
image size that does not fit the maps) is skipped, counted and named in the
build log; with `strict=True` the first one aborts the build with its error.

NOCS normalisation and map pixel alignment: the build measures both in every
frame (`nocsformer_jax.data.conventions`), per subset, and records the result
in the prepared dataset's metadata (`builder.info.metadata["nocs_normalization"]`,
`["map_alignment"]`), which runs with `config.data.nocs_normalization = "auto"`
and `config.data.map_alignment = "auto"` use. A subset whose frames disagree (or
whose maps fit no alignment rule) is named in the log and recorded `"mixed"`
(`"other"`); with `strict=True` it aborts the build. The Beam build records the
same (`data_records` over a side output of every frame's evidence). The build
also records the most objects of a frame per split (`max_objects_per_frame`, the
eval's box count) and the instance masks per subset (`masks`).

Instance masks: each object's instance-map pixels are measured
(`validation.object_mask_fill`); an object without pixels, or whose pixels are
point-like (isolated points or one-pixel scan lines: a LiDAR projection, not a
mask), gets `has_mask = False` (no mask loss; its NOCS are still targets) and the
projected 3D box as `box2d`. The `masks` record counts, per subset, the objects
with a mask, point-like and without pixels, and their median fill of the
projected box. Intrinsics in the metadata files are in the OpenCV convention
and are converted once, by `data.release` (SPEC §2).

Large subsets: with `use_beam=True` in the config (a custom config needs a
name of its own, e.g.
`--config='{"name": "waymo_beam", "subsets": ["waymo"], "use_beam": true}'`)
`_generate_examples` returns an Apache Beam transform and the build runs on
the `--beam_pipeline_options` runner.

Nothing in the library imports this package (SPEC §8): runs read prepared
datasets by name and `data_dir`, and build them with the `tfds` command line
(`input_pipeline.prepare`).
"""

import collections
import contextlib
import dataclasses
import json
import logging
import pathlib
from typing import Any, Iterable, Iterator, NamedTuple

from etils import epath
import numpy as np
import tensorflow_datasets as tfds

from nocsformer_jax import geometry
from nocsformer_jax.data import categories
from nocsformer_jax.data import conventions
from nocsformer_jax.data import images
from nocsformer_jax.data import release
from nocsformer_jax.data import synthetic
from nocsformer_jax.data import validation
from nocsformer_jax.data import worker_pool

_LOG = logging.getLogger("omninocs")

DATASET_VERSION = "1.5.0"

# The `synthetic` config: frames per split and (H, W); 2000 train frames because fewer
# overfit, 96 val frames for ~28 objects per category, square because the model input is.
SYNTHETIC_FRAMES = {"train": 2000, "val": 96, "test": 96}
SYNTHETIC_IMAGE_SIZE = (192, 192)
SYNTHETIC_SEED = 0
# Below this many frames a split is read in the build's process: a worker's start costs
# more than its frames take (OmniNocsConfig.parallel_min_frames).
PARALLEL_MIN_FRAMES = 64

# What `tfds build` prints as the dataset's description (the long text is
# datasets/omninocs/README.md in the repository).
DESCRIPTION = """\
OmniNOCS (Krishnan et al., ECCV 2024): RGB images with per-object NOCS maps, instance
masks, canonical 3D boxes (rotation, translation, size) and intrinsics, read from the
official annotation release (manual download; one config per subset, and `all`) or
generated in-process (`synthetic`, `synthetic_sparse`; no download). Configs, features,
recorded conventions: datasets/omninocs/README.md of nocsformer_jax.
"""

_MANUAL = """\
Download the OmniNOCS annotation release and the images of each source dataset,
then lay them out under `manual_dir` (default `<data_dir>/downloads/manual/`):

  <manual_dir>/omninocs/                       the annotation release as downloaded:
      <subset>_<split>_metadata.json           (kitti_train_metadata.json, ...)
      <omninocs_name>_nocs.png, <omninocs_name>_instances.png
  <manual_dir>/images/<subset>/<image_name>    each source dataset's RGB images, at the
                                               path given by `image_name` in the metadata

`<subset>` is the canonical subset name (kitti, vkitti, nuscenes, waymo, cityscapes,
hypersim, Objectron, ARKitScenes, NOCSreal275, sunrgbd). E.g. for KITTI, link the
KITTI object-detection root so that `images/kitti/<image_name>` resolves. The
`synthetic` config needs no manual data.
"""


@dataclasses.dataclass(eq=False)
class OmniNocsConfig(tfds.core.BuilderConfig):
  """One OmniNOCS configuration.

  Attributes:
    subsets: canonical subset names to read from the manual release; empty =
      every subset found there.
    exclude_subsets: canonical subset names left out (`all_but_nocsreal275`: the
      paper's training data, NOCS-Real275 held out for zero-shot evaluation).
    synthetic: generate the synthetic scenes in-process instead of reading a
      manual release.
    synthetic_frames: frames per split for `synthetic`.
    synthetic_image_size: `(H, W)` of the synthetic images.
    synthetic_seed: seed of the synthetic generator.
    synthetic_normalization: NOCS convention of the synthetic maps,
      `"diagonal"` (paper eq. 1) or `"per_axis"`.
    synthetic_lidar_splits: splits whose synthetic NOCS are sparse, on the
      returns of a simulated LiDAR (`synthetic.LidarPattern`), with dense masks:
      the LiDAR subsets' ground truth. The scenes are those of the dense build.
    strict: a bad frame aborts the build (default: skipped and logged).
    use_beam: generate with Apache Beam (large subsets).
    parallel_min_frames: without Beam, a split of at least this many frames is read
      and checked on a process per core (at most 8); smaller ones in this process.
  """
  subsets: tuple[str, ...] = ()
  exclude_subsets: tuple[str, ...] = ()
  synthetic: bool = False
  synthetic_frames: dict[str, int] = dataclasses.field(
      default_factory=lambda: dict(SYNTHETIC_FRAMES))
  synthetic_image_size: tuple[int, int] = SYNTHETIC_IMAGE_SIZE
  synthetic_seed: int = SYNTHETIC_SEED
  synthetic_normalization: str = "diagonal"
  synthetic_lidar_splits: tuple[str, ...] = ()
  strict: bool = False
  use_beam: bool = False
  parallel_min_frames: int = PARALLEL_MIN_FRAMES

  def __post_init__(self):
    # JSON configs (`tfds build --config='{...}'`) give lists: normalise.
    self.subsets = tuple(release.canonical_subset(s) for s in self.subsets)
    self.exclude_subsets = tuple(release.canonical_subset(s) for s in self.exclude_subsets)
    self.synthetic_image_size = tuple(int(v) for v in self.synthetic_image_size)
    self.synthetic_frames = {str(k): int(v) for k, v in dict(self.synthetic_frames).items()}
    self.synthetic_lidar_splits = tuple(str(v) for v in self.synthetic_lidar_splits)
    unknown = sorted(set(self.synthetic_lidar_splits) - set(release.SPLITS))
    if unknown:
      raise ValueError(f"OmniNOCS config {self.name!r}: synthetic_lidar_splits has unknown "
                       f"splits {unknown}; expected some of {release.SPLITS}")
    if self.synthetic_normalization not in geometry.NORMALIZATIONS:
      raise ValueError(f"OmniNOCS config {self.name!r}: synthetic_normalization="
                       f"{self.synthetic_normalization!r}; expected one of "
                       f"{geometry.NORMALIZATIONS}")
    if self.version is None:
      self.version = DATASET_VERSION


def _configs() -> list[OmniNocsConfig]:
  out = [OmniNocsConfig(name=name, subsets=(name,),
                        description=f"The {name} subset of the OmniNOCS release (manual data).")
         for name in release.SUBSETS if name != "synthetic"]
  out.append(OmniNocsConfig(name="all", description="Every subset of the manual release."))
  out.append(OmniNocsConfig(
      name="all_but_nocsreal275", exclude_subsets=("NOCSreal275",),
      description=("Every subset of the manual release but NOCS-Real275: the paper's "
                   "training data (NOCS-Real275 is its zero-shot benchmark).")))
  out.append(OmniNocsConfig(
      name="synthetic", synthetic=True,
      description="Procedural ray-cast scenes generated in-process (no download)."))
  out.append(OmniNocsConfig(
      name="synthetic_sparse", synthetic=True, synthetic_lidar_splits=("train",),
      description=("The synthetic scenes with LiDAR-sparse NOCS in train (a few % of each "
                   "object's pixels, masks dense, as in KITTI / nuScenes / Waymo); val and "
                   "test dense, for scoring.")))
  return out


class BadFrame(ValueError):
  """A frame that cannot become an example; the message names it."""


def _features() -> tfds.features.FeaturesDict:
  return tfds.features.FeaturesDict({
      "frame_id": tfds.features.Text(doc="omninocs_name of the frame."),
      "subset": tfds.features.Text(doc="Canonical subset name."),
      "image_name": tfds.features.Text(doc="Image path inside the source dataset."),
      "image": tfds.features.Image(shape=(None, None, 3), dtype=np.uint8,
                                   encoding_format="png"),
      "intrinsics": tfds.features.Tensor(shape=(4,), dtype=np.float32,
                                         doc="[fx, fy, cx, cy] of the full-res image."),
      "nocs_image_downscale": tfds.features.Scalar(dtype=np.float32),
      "nocs": tfds.features.Image(shape=(None, None, 4), dtype=np.uint16,
                                  encoding_format="png",
                                  doc="As released: X, Y, Z, valid; value / 65535 = NOCS."),
      "instances": tfds.features.Image(shape=(None, None, 1), dtype=np.uint16,
                                       encoding_format="png",
                                       doc="object_id, 0 background, 65535 unknown."),
      "objects": tfds.features.Sequence({
          "category": tfds.features.Text(
              doc="The category table's spelling of a known name (data.categories), "
                  "else the normalised name as the release gives it."),
          "object_id": tfds.features.Scalar(dtype=np.int32),
          "rotation": tfds.features.Tensor(shape=(3, 3), dtype=np.float32),
          "translation": tfds.features.Tensor(shape=(3,), dtype=np.float32),
          "size": tfds.features.Tensor(shape=(3,), dtype=np.float32),
          "box2d": tfds.features.Tensor(shape=(4,), dtype=np.float32,
                                        doc="x1, y1, x2, y2 in full-res image pixels."),
          "has_mask": tfds.features.Scalar(dtype=np.bool_),
      }),
  })


# -- Per-frame processing (module level so Beam can pickle it) ---------------


def mask_box(instances: np.ndarray, object_id: int, downscale: float,
             image_hw: tuple[int, int]) -> np.ndarray | None:
  """Box covering the object's instance-map pixels (image pixels), or None if absent.

  Map pixel `(i, j)` covers image `[d j, d (j + 1)) x [d i, d (i + 1))`.
  """
  rows = np.flatnonzero(np.any(instances == object_id, axis=1))
  if rows.size == 0:
    return None
  cols = np.flatnonzero(np.any(instances == object_id, axis=0))
  h, w = image_hw
  d = downscale
  return np.asarray([min(d * cols[0], w), min(d * rows[0], h),
                     min(d * (cols[-1] + 1), w), min(d * (rows[-1] + 1), h)], np.float32)


def process_frame(entry: dict, subset: str, split: str, release_root: str,
                  images_root: str) -> tuple[str, dict, validation.MapCheck | None]:
  """One metadata entry -> (key, TFDS example, what `check_frame_maps` measured).

  The check's `convention_votes` and `alignment` are the frame's evidence of the
  NOCS normalisation and map alignment the build records.

  Raises:
    BadFrame: naming the frame and what is wrong.
  """
  try:
    frame = release.frame_from_json(entry, subset, split)
  except release.ReleaseError as e:
    raise BadFrame(str(e)) from None
  name = frame.omninocs_name
  problems, maps = validation.check_frame(release_root, frame)
  if problems:
    raise BadFrame(f"frame {name!r}: " + "; ".join(problems))
  try:
    image_path = images.image_path(images_root, frame)
    rgb, image_hw = images.read_image(image_path, name)
  except release.ReleaseError as e:
    raise BadFrame(str(e)) from None
  instances = release.read_instances(release_root, frame)
  problems = validation.image_problems(frame, image_hw, instances.shape)
  if problems:
    raise BadFrame(f"frame {name!r} ({str(image_path)!r}): " + "; ".join(problems))
  d = frame.nocs_image_downscale
  objects = []
  for obj, fill in zip(frame.objects, maps.mask_fills, strict=True):
    # Point-like pixels (LiDAR points) or none: no mask, and the projected 3D box, as the
    # points' extent falls short of the object's by up to a scan line.
    has_mask = fill.has_mask
    box = mask_box(instances, obj.object_id, d, image_hw) if has_mask else None
    if box is None:
      box = validation.projected_box(obj.rotation, obj.translation, obj.size, frame.intrinsics,
                                     image_hw)
    objects.append({
        "category": categories.category_name(obj.category),
        "object_id": int(obj.object_id),
        "rotation": obj.rotation.astype(np.float32),
        "translation": obj.translation.astype(np.float32),
        "size": obj.size.astype(np.float32),
        "box2d": box,
        "has_mask": has_mask,
    })
  example = {
      "frame_id": name,
      "subset": subset,
      "image_name": frame.image_name,
      "image": image_path if rgb is None else rgb,  # 8-bit RGB PNGs byte for byte.
      "intrinsics": frame.intrinsics.astype(np.float32),
      "nocs_image_downscale": np.float32(d),
      "nocs": release.nocs_path(release_root, frame),  # Bytes as released.
      "instances": release.instances_path(release_root, frame),
      "objects": objects,
  }
  return f"{subset}/{name}", example, maps


def _process_frame_or_error(job: tuple) -> tuple[str, dict, validation.MapCheck] | Exception:
  """`process_frame(*job)`, or the `BadFrame` / `ReleaseError` it raised (a pool task:
  the caller decides, in frame order, whether a bad frame stops the build)."""
  try:
    return process_frame(*job)
  except (BadFrame, release.ReleaseError) as e:
    return e


def read_entries(subset: str, split: str, path: pathlib.Path) -> list[tuple[str, str, Any]]:
  """`(subset, split, raw JSON entry)` of one metadata file (parsed per entry later)."""
  try:
    with open(path, "r", encoding="utf-8") as f:
      entries = json.load(f)
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise release.ReleaseError(f"{path}: cannot read metadata: {e}") from None
  if not isinstance(entries, list):
    raise release.ReleaseError(f"{path}: metadata is not a JSON list of frames")
  return [(subset, split, e) for e in entries]


def _entry_name(entry: Any, fallback: str) -> str:
  name = entry.get("omninocs_name") if isinstance(entry, dict) else None
  return name if isinstance(name, str) else fallback


_EVIDENCE = "evidence"  # Tag of the Beam side output that the dataset records are made of.
_RECORD_KEYS = (conventions.METADATA_KEY, conventions.ALIGNMENT_METADATA_KEY,
                conventions.MAX_OBJECTS_METADATA_KEY, conventions.CATEGORIES_METADATA_KEY,
                conventions.MASKS_METADATA_KEY)


class FrameEvidence(NamedTuple):
  """What one written frame tells about the dataset (the records of `data_records`)."""
  split: str
  index: int  # Position in the split's entries: records list example frames in file order.
  subset: str
  frame_id: str
  downscale: float
  convention_votes: list[str]
  alignment: tuple[float, float, int] | None  # validation.AlignmentOffset as a tuple.
  num_objects: int
  categories: tuple[str, ...] = ()  # The stored category name of each object.
  # (object_id, validation.MaskFill.kind, fill) per object: the mask record.
  masks: tuple[tuple[int, str, float | None], ...] = ()


def _evidence(split: str, index: int, subset: str, example: dict,
              maps: validation.MapCheck) -> FrameEvidence:
  return FrameEvidence(split, index, subset, example["frame_id"],
                       float(example["nocs_image_downscale"]), list(maps.convention_votes),
                       None if maps.alignment is None else tuple(maps.alignment),
                       len(example["objects"]),
                       tuple(o["category"] for o in example["objects"]),
                       tuple((int(o["object_id"]), f.kind, f.fill)
                             for o, f in zip(example["objects"], maps.mask_fills)))


def data_records(evidence: Iterable[FrameEvidence], name: str, strict: bool) -> dict[str, Any]:
  """The dataset facts the build records in `info.metadata`, from its frames' evidence.

  `conventions.METADATA_KEY` (NOCS normalisation), `ALIGNMENT_METADATA_KEY` (map
  pixel alignment), `CATEGORIES_METADATA_KEY` (the category names and their object
  counts), `MASKS_METADATA_KEY` (instance masks: objects with a mask, point-like,
  without pixels, median fill), per subset, and `MAX_OBJECTS_METADATA_KEY` per split.
  The same function serves the local build and the Beam build (there over the
  gathered side output), so both record the same.

  Raises:
    BadFrame: with `strict`, a subset that mixes conventions or fits no alignment.
  """
  tallies, alignments, most, masks = {}, {}, {}, {}
  names: dict[str, collections.Counter] = {}
  for e in sorted(evidence, key=lambda e: (e.split, e.index)):
    names.setdefault(e.subset, collections.Counter()).update(e.categories)
    mask_tally = masks.setdefault(e.subset, validation.MaskTally(e.subset))
    for object_id, kind, fill in e.masks:
      mask_tally.add_object(f"{e.frame_id}#{object_id}", kind, fill)
    tallies.setdefault(e.subset, conventions.ConventionTally(e.subset)).add_frame(
        e.frame_id, e.convention_votes)
    alignments.setdefault(e.subset, conventions.AlignmentTally(e.subset)).add_frame(
        e.frame_id, e.downscale,
        None if e.alignment is None else validation.AlignmentOffset(*e.alignment))
    most[e.split] = max(most.get(e.split, 0), e.num_objects)
  records = {}
  for key, by_subset in ((conventions.METADATA_KEY, tallies),
                         (conventions.ALIGNMENT_METADATA_KEY, alignments)):
    records[key] = conventions.dataset_record(by_subset)
    for tally in by_subset.values():
      problem = tally.disagreement()
      if problem is None:
        continue
      if strict:
        raise BadFrame(f"{name} (strict): {problem}")
      _LOG.warning("%s: %s; recorded as %r (runs need an explicit config.data.%s)", name,
                   problem, tally.convention, key)
  records[conventions.MAX_OBJECTS_METADATA_KEY] = dict(sorted(most.items()))
  records[conventions.CATEGORIES_METADATA_KEY] = conventions.categories_record(names)
  for category, count in records[conventions.CATEGORIES_METADATA_KEY]["unknown"].items():
    _LOG.warning("%s: category %r (%d object(s)) is not in the category table "
                 "(nocsformer_jax.data.categories): kept, symmetry 'none'", name, category,
                 count)
  records[conventions.MASKS_METADATA_KEY] = validation.masks_record(masks)
  summary = ", ".join(f"{subset}: {t.convention} {dict(t.object_votes)}"
                      for subset, t in sorted(tallies.items()))
  _LOG.info("%s: NOCS normalisation measured per subset: %s", name,
            summary or "no objects with NOCS")
  summary = ", ".join(
      f"{subset}: {t.convention} (" + ", ".join(
          f"d={d:g} offset ({t.mean_offset(d)[0]:+.4f}, {t.mean_offset(d)[1]:+.4f}) px"
          for d in sorted(t.frame_votes)) + ")"
      for subset, t in sorted(alignments.items()))
  _LOG.info("%s: map pixel alignment measured per subset: %s", name,
            summary or "no objects with NOCS")
  _LOG.info("%s: instance masks measured per subset (point-like and without pixels: "
            "has_mask=False): %s", name,
            ", ".join(f"{subset}: {t.summary()}" for subset, t in sorted(masks.items()))
            or "no frames")
  return records


def _beam_process(item, release_root: str, images_root: str, strict: bool):
  """Beam FlatMap body: yields (key, example) and its `FrameEvidence` (tagged), or
  nothing for a bad frame."""
  beam = tfds.core.lazy_imports.apache_beam
  index, (subset, split, entry) = item
  try:
    key, example, maps = process_frame(entry, subset, split, release_root, images_root)
    unmasked = sum(not o["has_mask"] for o in example["objects"])
    if unmasked:
      beam.metrics.Metrics.counter("omninocs", f"objects_without_mask_{split}").inc(unmasked)
    yield key, example
    yield beam.pvalue.TaggedOutput(_EVIDENCE, _evidence(split, index, subset, example, maps))
  except (BadFrame, release.ReleaseError) as e:
    if strict:
      raise
    beam.metrics.Metrics.counter("omninocs", f"bad_frames_{split}").inc()
    _LOG.warning("skipping bad frame: %s", e)


class Builder(tfds.core.GeneratorBasedBuilder):
  """OmniNOCS: images, NOCS maps, instance masks and 3D boxes."""

  VERSION = tfds.core.Version(DATASET_VERSION)
  RELEASE_NOTES = {
      "1.0.0": "Initial release.",
      "1.1.0": "synthetic: 2000 train frames (was 320); the first 320 and val / test are unchanged.",
      "1.2.0": ("synthetic: new scenes, 192x192 (was 192x256), "
                "closer cameras and FOV 35-65 deg (median box 1.5x larger), every category 1/12 "
                "of the objects, category-typical main colours, fronts mostly towards the camera; "
                "96 val / 96 test frames."),
      "1.3.0": ("metadata intrinsics read in the OpenCV convention (pixel (i, j) centred at "
                "(j, i); stored examples: the principal point +0.5 px, the library's "
                "convention); the build records the measured map pixel alignment "
                "(metadata 'map_alignment') next to the NOCS normalisation. Synthetic "
                "examples are unchanged."),
      "1.4.0": ("synthetic: symmetric objects labelled like real annotations: the label "
                "frame of a bottle, bowl or can is turned about +Z by a uniform angle, that "
                "of a table, box or books by 0 or 180 degrees, so the label's heading is "
                "arbitrary; images, depth and every other label are those of 1.3.0."),
      "1.5.0": ("objects' `category` is text (the category table's spelling, or any other "
                "name as given: no frame is dropped for its category) and the build records "
                "the names per subset with their counts (metadata 'categories'); objects whose "
                "instance pixels are point-like (isolated points or one-pixel scan lines, e.g. "
                "projected LiDAR) get has_mask=False and the projected 3D box as box2d, and the "
                "build records per-subset mask statistics (metadata 'masks'). Synthetic "
                "images, maps and labels are those of 1.4.0."),
  }
  BUILDER_CONFIGS = _configs()
  builder_config_cls = OmniNocsConfig
  MANUAL_DOWNLOAD_INSTRUCTIONS = _MANUAL

  # TFDS 4.9.x resolves `code_path` through `importlib_resources` (a package it
  # only requires on Python < 3.9), so on a fresh 3.11 install the default
  # crashes for any builder that lives in a package. This file is the code path.
  @tfds.core.utils.classproperty
  @classmethod
  def code_path(cls) -> epath.Path:  # pylint: disable=invalid-overridden-method
    return epath.Path(__file__)

  # Where TFDS reads CITATIONS.bib: this package, also for the subclass that is the
  # entry of the repository's TFDS folder (whose README.md would become the description).
  pkg_dir_path = epath.Path(__file__).parent

  def _info(self) -> tfds.core.DatasetInfo:
    return self.dataset_info_from_configs(
        description=DESCRIPTION,
        features=_features(),
        supervised_keys=None,
        homepage="https://omninocs.github.io",
        disable_shuffling=False,
        # _RECORD_KEYS (conventions.METADATA_KEY, ...), set by the build.
        metadata=(tfds.core.BeamMetadataDict() if self.builder_config.use_beam
                  else tfds.core.MetadataDict()),
    )

  # -- Sources ----------------------------------------------------------------

  def _synthetic_source(self, dl_manager) -> tuple[pathlib.Path, pathlib.Path]:
    """Generates (once) the synthetic release; returns (release root, images root)."""
    config = self.builder_config
    h, w = config.synthetic_image_size
    frames = "_".join(f"{k}{v}" for k, v in sorted(config.synthetic_frames.items()))
    convention = ("" if config.synthetic_normalization == "diagonal"
                  else f"_{config.synthetic_normalization}")
    if config.synthetic_lidar_splits:
      convention += "_lidar-" + "-".join(sorted(config.synthetic_lidar_splits))
    out = pathlib.Path(dl_manager.download_dir) / (
        f"omninocs_synthetic_v{DATASET_VERSION}_s{config.synthetic_seed}_{h}x{w}_{frames}"
        f"{convention}")
    done = out / "DONE"
    if not done.exists():
      _LOG.info("generating synthetic scenes into %s", out)
      synthetic.generate_release(out, config.synthetic_frames, (h, w), config.synthetic_seed,
                                 num_workers=worker_pool.default_num_workers(),
                                 normalization=config.synthetic_normalization,
                                 lidar_splits=config.synthetic_lidar_splits)
      done.write_text("ok\n")
    return synthetic_layout(out)

  def _manual_source(self, dl_manager) -> tuple[pathlib.Path, pathlib.Path]:
    manual = pathlib.Path(dl_manager.manual_dir)
    root, images = manual / "omninocs", manual / "images"
    if not root.is_dir():
      raise release.ReleaseError(
          f"OmniNOCS config {self.builder_config.name!r}: {str(root)!r} does not exist.\n"
          + _MANUAL)
    return root, images

  def _split_generators(self, dl_manager):
    config = self.builder_config
    if config.synthetic:
      root, images = self._synthetic_source(dl_manager)
      subsets = ("synthetic",)
    else:
      root, images = self._manual_source(dl_manager)
      subsets = config.subsets or None
    files = [f for f in release.metadata_files(root)
             if (subsets is None or f[0] in subsets) and f[0] not in config.exclude_subsets]
    by_split: dict[str, list] = {}
    for subset, split, path in files:
      if split not in release.SPLITS:
        _LOG.warning("ignoring %s: unknown split %r", path, split)
        continue
      by_split.setdefault(split, []).extend(read_entries(subset, split, path))
    # Filled by _generate_local while the splits are written; recorded after each.
    self._evidence, self._beam_evidence = [], []  # FrameEvidence; Beam: one PCollection/split.
    self._num_splits = len(by_split)
    if not by_split:
      raise release.ReleaseError(
          f"OmniNOCS config {config.name!r}: no metadata files for subsets "
          f"{list(subsets) if subsets else 'any'} under {str(root)!r}")
    return {split: self._generate_examples(entries, str(root), str(images), split)
            for split, entries in sorted(by_split.items())}

  def _generate_examples(self, entries, release_root: str, images_root: str, split: str):
    config = self.builder_config
    if config.use_beam:
      try:
        beam = tfds.core.lazy_imports.apache_beam
        beam.Create  # pylint: disable=pointless-statement  (forces the lazy import)
      except ImportError as e:
        raise ImportError(f"OmniNOCS config {config.name!r} has use_beam=True but apache_beam "
                          f"is not installed (pip install apache-beam): {e}") from None
      return self._beam_split(entries, release_root, images_root)
    return self._generate_local(entries, release_root, images_root, split)

  def _beam_split(self, entries, release_root: str, images_root: str):
    """The Beam transform of one split: its examples; the records once every split is in.

    TFDS applies the splits' transforms to one pipeline in turn, so the last one
    flattens every split's evidence (a side output) into the records, which
    `BeamMetadataDict` writes when the pipeline has run.
    """
    beam = tfds.core.lazy_imports.apache_beam
    config, builder = self.builder_config, self

    @beam.ptransform_fn
    def generate(root):
      out = (root
             | "entries" >> beam.Create(list(enumerate(entries)))
             | "process" >> beam.FlatMap(_beam_process, release_root=release_root,
                                         images_root=images_root, strict=config.strict
                                         ).with_outputs(_EVIDENCE, main="examples"))
      builder._beam_evidence.append(out[_EVIDENCE])  # pylint: disable=protected-access
      if len(builder._beam_evidence) == builder._num_splits:  # pylint: disable=protected-access
        records = (tuple(builder._beam_evidence)  # pylint: disable=protected-access
                   | "all_evidence" >> beam.Flatten()
                   | "gather" >> beam.combiners.ToList()
                   | "records" >> beam.Map(data_records, name=config.name, strict=config.strict))
        for key in _RECORD_KEYS:
          builder.info.metadata[key] = records | f"record_{key}" >> beam.Map(
              lambda r, k=key: r[k])
      return out.examples

    return generate()  # pylint: disable=no-value-for-parameter

  def _processed_frames(self, entries, release_root: str, images_root: str, split: str):
    """`process_frame` of every entry, in order: `(key, example, maps)`, or the
    `BadFrame` / `ReleaseError` it raised.

    On several processes when the split is large enough to repay their start:
    reading, decoding and checking the maps is most of a local build's time, and the
    TFDS writer in this process needs only the results.
    """
    jobs = ((entry, subset, split, release_root, images_root) for subset, _, entry in entries)
    num_workers = worker_pool.default_num_workers()
    if num_workers < 2 or len(entries) < self.builder_config.parallel_min_frames:
      yield from map(_process_frame_or_error, jobs)
      return
    # The folder this module was imported from (TFDS's CLI imports it from its own).
    module_root = pathlib.Path(__file__).resolve().parents[__name__.count(".")]
    _LOG.info("%s/%s: reading %d frames on %d processes", self.builder_config.name, split,
              len(entries), num_workers)
    with worker_pool.process_pool(num_workers, sys_path=[str(module_root)]) as pool:
      yield from worker_pool.ordered_map(pool, _process_frame_or_error, jobs,
                                         chunk_size=16, chunks_in_flight=4 * num_workers)

  def _generate_local(self, entries, release_root: str, images_root: str,
                      split: str) -> Iterator[tuple[str, dict]]:
    config = self.builder_config
    bad, seen = [], set()
    objects, unmasked = 0, []  # Unmasked: (frame, object_id, MaskFill.kind), has_mask False.
    # Closed on the way out, also when a strict build stops: its pool shuts down then.
    with contextlib.closing(self._processed_frames(entries, release_root, images_root,
                                                   split)) as processed:
      for index, result in enumerate(processed):
        subset, _, entry = entries[index]
        try:
          if isinstance(result, Exception):
            raise result
          key, example, maps = result
          if key in seen:  # Its maps would be those of the first frame of that name.
            raise BadFrame(
                f"frame {example['frame_id']!r}: omninocs_name used by several frames")
          seen.add(key)
          self._evidence.append(_evidence(split, index, subset, example, maps))
          objects += len(example["objects"])
          unmasked += [(example["frame_id"], o["object_id"], f.kind)
                       for o, f in zip(example["objects"], maps.mask_fills) if not o["has_mask"]]
          yield key, example
        except (BadFrame, release.ReleaseError) as e:
          if config.strict:
            raise BadFrame(f"{config.name}/{split} (strict): {e}") from None
          bad.append((_entry_name(entry, f"{subset} entry {index}"), str(e)))
          _LOG.warning("skipping bad frame: %s", e)
    if bad:
      _LOG.warning("%s/%s: skipped %d bad frame(s) of %d: %s", config.name, split, len(bad),
                   len(entries), ", ".join(name for name, _ in bad))
    else:
      _LOG.info("%s/%s: %d frames, none bad", config.name, split, len(entries))
    # Over every split written so far (the last split's records are the dataset's).
    self.info.metadata.update(data_records(self._evidence, config.name, config.strict))
    if unmasked:  # Kept, box2d the projected 3D box: no mask loss (NOCS loss on the points).
      absent = sum(kind == "absent" for _, _, kind in unmasked)
      shown = ", ".join(f"{f}#{i} ({kind})" for f, i, kind in unmasked[:10])
      _LOG.warning("%s/%s: %d of %d object(s) have no mask (has_mask=False; box2d is the "
                   "projected 3D box): %d with no pixels in their instance map, %d point-like: "
                   "%s%s", config.name, split, len(unmasked), objects, absent,
                   len(unmasked) - absent, shown, ", ..." if len(unmasked) > 10 else "")


def synthetic_layout(out: pathlib.Path) -> tuple[pathlib.Path, pathlib.Path]:
  """(release root, images root) of a folder written by `synthetic.generate_release`."""
  return out / "omninocs", out / "images"
