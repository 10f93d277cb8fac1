"""The category table of the project: names, aliases, symmetry; and the ids of a batch.

A dataset's vocabulary is its data's: the TFDS build stores each object's
category as text (`category_name`: this table's spelling of a known name, the
normalised name of any other) and records the names it saw with their counts.
Nothing is dropped for its category. The table gives what a name means:

  * `CATEGORIES` is the ordered tuple of known names; a known name's position is
    its id in `batch["category"]`; every name outside the table has the one id
    `OTHER_ID` (= `NUM_CATEGORIES`), symmetry `"none"`. The ids only select
    symmetry (the losses, the attribution) and the baselines' per-class rows:
    the model is class-agnostic, and evaluation names categories by their text,
    so the metrics' `per_category` names every category of the data.
  * Extend the table only here, by appending rows to `_TABLE` (appending keeps the
    ids of existing classes stable).

Sources of the rows:
  * the 75 classes of the paper's per-class NOCS table (appendix,
    `table:suppl-per-class-nocs`), in the table's order;
  * classes named elsewhere in the paper: the NOCS-Real275 classes (bottle,
    bowl, camera, can, laptop, mug), window (canonical-orientation appendix),
    bicycle ("bikes", outdoor results), bench (park benches, COCO results),
    shoe (limitations);
  * the rest of Omni3D's 50 evaluation categories (facebookresearch/omni3d,
    `configs/Base_Omni3D.yaml`; all of Omni3D is in OmniNOCS): cereal box, floor
    mat, traffic cone, barrier, bus, trailer, motorcycle (Omni3D's "shoes" is the
    alias of shoe);
  * Cityscapes 3D's vehicle classes not above: train, caravan;
  * synthetic-only classes: none so far, the synthetic generator uses only
    names of the rows above (see `SYNTHETIC_CATEGORIES`).

Symmetry (used by evaluation to score symmetric objects fairly):
  * `"z"`: rotationally symmetric about the object +Z (up) axis: any yaw gives
    the same shape (bottle, can, bowl, cup, ...).
  * `"z180"`: unchanged by a 180 degree turn about +Z (table, box, books, ...).
  * `"none"`: a semantic front (+X) is defined.
"""

import dataclasses
import re

SYMMETRIES = ("none", "z", "z180")


@dataclasses.dataclass(frozen=True)
class Category:
  name: str
  index: int
  symmetry: str  # One of SYMMETRIES.


class UnknownCategoryError(ValueError):
  """A category name outside the vocabulary."""


# (name, symmetry). Order is the index order: append only.
_TABLE: tuple[tuple[str, str], ...] = (
    # Paper appendix, per-class NOCS table (75 classes, table order).
    ("car", "none"), ("blinds", "none"), ("van", "none"), ("monitor", "none"),
    ("curtain", "none"), ("mirror", "none"), ("toilet", "none"),
    ("air conditioner", "none"), ("closet", "none"), ("stove", "none"),
    ("cyclist", "none"), ("board", "none"), ("clothes", "none"),
    ("pedestrian", "none"), ("toaster", "none"), ("dresser", "none"),
    ("painting", "none"), ("bookcase", "none"), ("shelves", "none"),
    ("door", "none"), ("truck", "none"), ("bottle", "z"), ("printer", "none"),
    ("sofa", "none"), ("computer", "none"), ("fireplace", "none"),
    ("picture", "none"), ("chair", "none"), ("vase", "z"), ("person", "none"),
    ("coffee maker", "none"), ("sink", "none"), ("potted plant", "z"),
    ("drawers", "none"), ("television", "none"), ("bed", "none"),
    ("keyboard", "none"), ("microwave", "none"), ("machine", "none"),
    ("plates", "z"), ("lamp", "none"), ("soundsystem", "none"), ("cup", "z"),
    ("cabinet", "none"), ("refrigerator", "none"), ("night stand", "none"),
    ("bathtub", "none"), ("fan", "none"), ("rack", "none"), ("tray", "z180"),
    ("towel", "z180"), ("tissues", "none"), ("pen", "none"), ("bowl", "z"),
    ("oven", "none"), ("desk", "none"), ("phone", "none"), ("bag", "none"),
    ("toys", "none"), ("table", "z180"), ("blanket", "z180"), ("bin", "none"),
    ("cart", "none"), ("fire extinguisher", "none"), ("faucet", "none"),
    ("kitchen pan", "none"), ("pillow", "z180"), ("stationery", "none"),
    ("box", "z180"), ("utensils", "none"), ("counter", "none"),
    ("books", "z180"), ("tram", "none"), ("electronics", "none"),
    ("projector", "none"),
    # Named elsewhere in the paper.
    ("camera", "none"), ("can", "z"), ("laptop", "none"), ("mug", "none"),
    ("window", "none"), ("bicycle", "none"), ("bench", "none"), ("shoe", "none"),
    # The rest of Omni3D's 50 categories. A cone is a solid of revolution; nuScenes
    # scores a barrier's heading modulo 180 degrees (nuscenes-devkit), as a cereal box's
    # and a floor mat's 180-degree turns are the same shape.
    ("cereal box", "z180"), ("floor mat", "z180"), ("traffic cone", "z"),
    ("barrier", "z180"), ("bus", "none"), ("trailer", "none"), ("motorcycle", "none"),
    # Cityscapes 3D's vehicle classes not above.
    ("train", "none"), ("caravan", "none"),
)

CATEGORY_TABLE: tuple[Category, ...] = tuple(
    Category(name, i, sym) for i, (name, sym) in enumerate(_TABLE))
CATEGORIES: tuple[str, ...] = tuple(c.name for c in CATEGORY_TABLE)
NUM_CATEGORIES = len(CATEGORIES)
# The id of every category name the table does not know (symmetry "none").
OTHER_ID = NUM_CATEGORIES

# Alternative spellings found in the source datasets -> vocabulary name.
ALIASES: dict[str, str] = {
    "bike": "bicycle", "couch": "sofa", "tv": "television", "bookshelf": "bookcase",
    "nightstand": "night stand", "fridge": "refrigerator", "book": "books",
    "plate": "plates", "trash can": "bin", "trash bin": "bin", "pedestrians": "pedestrian",
    "air conditioning": "air conditioner", "shelf": "shelves", "shoes": "shoe",
    "motorbike": "motorcycle", "cone": "traffic cone", "traffic barrier": "barrier",
}

# Categories the synthetic generator renders (all in the vocabulary above).
SYNTHETIC_CATEGORIES: tuple[str, ...] = (
    "chair", "car", "mug", "table", "sofa", "monitor", "books", "box", "bottle",
    "bowl", "can", "laptop")

_BY_NAME = {c.name: c for c in CATEGORY_TABLE}
assert len(_BY_NAME) == len(_TABLE), "duplicate category names"
assert all(c.symmetry in SYMMETRIES for c in CATEGORY_TABLE)
assert all(v in _BY_NAME for v in ALIASES.values())
assert all(n in _BY_NAME for n in SYNTHETIC_CATEGORIES)


def normalize_name(name: str) -> str:
  """Lower case, `_`/`-` as spaces, single spaces (`Night_Stand` -> `night stand`)."""
  return re.sub(r"\s+", " ", re.sub(r"[_\-]", " ", str(name))).strip().lower()


def _row(name: str) -> Category | None:
  """The table's row of `name` (normalised, aliases applied), None for a name it does not
  know."""
  key = normalize_name(name)
  return _BY_NAME.get(ALIASES.get(key, key))


def lookup(name: str) -> Category:
  """The vocabulary row of `name` (case-insensitive; aliases accepted).

  Raises:
    UnknownCategoryError: naming the unknown category.
  """
  row = _row(name)
  if row is None:
    raise UnknownCategoryError(
        f"unknown category {name!r}: not in the vocabulary of {NUM_CATEGORIES} classes "
        "(nocsformer_jax.data.categories; extend it there)")
  return row


def category_index(name: str) -> int:
  """Index of `name` in `CATEGORIES`; raises UnknownCategoryError."""
  return lookup(name).index


def category_name(name: str) -> str:
  """The name a dataset stores: the table's spelling of a known name (aliases applied),
  else `normalize_name(name)` (kept, never an error)."""
  row = _row(name)
  return normalize_name(name) if row is None else row.name


def stored_name(value) -> str:
  """A category as a prepared dataset stores it (TFDS text: `bytes` once read), as `str`."""
  return value.decode() if isinstance(value, bytes) else str(value)


def category_id(name: str) -> int:
  """The batch id of `name`: its index in `CATEGORIES`, or `OTHER_ID` for a name the
  table does not know."""
  row = _row(name)
  return OTHER_ID if row is None else row.index


def canonical_category(name: str) -> str:
  """The vocabulary spelling of `name`; raises UnknownCategoryError."""
  return lookup(name).name


def is_known(name: str) -> bool:
  """Whether `name` (or an alias) is in the vocabulary."""
  return _row(name) is not None


def symmetry(name: str) -> str:
  """`"none"`, `"z"` (any rotation about +Z) or `"z180"` (180 deg about +Z); `"none"`
  for a name the table does not know."""
  row = _row(name)
  return "none" if row is None else row.symmetry


def is_z_symmetric(name: str) -> bool:
  """Rotationally symmetric about the object's +Z axis (yaw is undefined)."""
  return symmetry(name) == "z"


def is_z180_symmetric(name: str) -> bool:
  """Unchanged by a 180 degree rotation about the object's +Z axis."""
  return symmetry(name) == "z180"


def symmetry_turn_mask(num_turns: int):
  """`(NUM_CATEGORIES + 1, K)` bool: which of `geometry.z_turns(K)` map each id onto itself.

  Row `i < NUM_CATEGORIES` is category `CATEGORIES[i]`, row `OTHER_ID` every name the
  table does not know (`"none"`): `"none"` only turn 0 (the identity), `"z180"`
  turns 0 and `K / 2` (the half turn), `"z"` all `K` (a discretised continuum). `K`
  must be even, so the half turn is one of them.
  """
  import numpy as np  # pylint: disable=g-import-not-at-top
  if num_turns < 2 or num_turns % 2:
    raise ValueError(f"symmetry turns must be even and >= 2, got {num_turns}")
  mask = np.zeros((NUM_CATEGORIES + 1, num_turns), bool)
  mask[:, 0] = True
  for c in CATEGORY_TABLE:
    if c.symmetry == "z180":
      mask[c.index, num_turns // 2] = True
    elif c.symmetry == "z":
      mask[c.index, :] = True
  return mask
