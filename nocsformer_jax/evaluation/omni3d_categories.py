"""Omni3D's category sets and their names in the vocabulary (one table).

Facts recorded from facebookresearch/omni3d (commit 778bd021): the 50 evaluation
categories (`configs/Base_Omni3D.yaml`, `DATASETS.CATEGORY_NAMES`), the indoor (38) and
outdoor (11) lists and each source dataset's categories (`cubercnn/data/builtin.py`,
`get_omni3d_categories`). Omni3D's "bicycle" is in both lists; "camera" and "cereal box"
(Objectron only) in neither.

`OMNI3D_TO_VOCABULARY` names each Omni3D category in the table of
`nocsformer_jax.data.categories` (every one is there; Omni3D's "shoes" is its "shoe"). A
category that is not an Omni3D category is not scored by the Omni3D protocol.
"""

from nocsformer_jax.data import categories as categories_lib

# Omni3D name -> the category table's name. Order: Base_Omni3D.yaml.
OMNI3D_TO_VOCABULARY: dict[str, str] = {
    "chair": "chair", "table": "table", "cabinet": "cabinet", "car": "car", "lamp": "lamp",
    "books": "books", "sofa": "sofa", "pedestrian": "pedestrian", "picture": "picture",
    "window": "window", "pillow": "pillow", "truck": "truck", "door": "door",
    "blinds": "blinds", "sink": "sink", "shelves": "shelves", "television": "television",
    "shoes": "shoe", "cup": "cup", "bottle": "bottle", "bookcase": "bookcase",
    "laptop": "laptop", "desk": "desk", "cereal box": "cereal box", "floor mat": "floor mat",
    "traffic cone": "traffic cone", "mirror": "mirror", "barrier": "barrier", "counter": "counter",
    "camera": "camera", "bicycle": "bicycle", "toilet": "toilet", "bus": "bus", "bed": "bed",
    "refrigerator": "refrigerator", "trailer": "trailer", "box": "box", "oven": "oven",
    "clothes": "clothes", "van": "van", "towel": "towel", "motorcycle": "motorcycle",
    "night stand": "night stand", "stove": "stove", "machine": "machine",
    "stationery": "stationery", "bathtub": "bathtub", "cyclist": "cyclist",
    "curtain": "curtain", "bin": "bin",
}
OMNI3D_CATEGORIES: tuple[str, ...] = tuple(OMNI3D_TO_VOCABULARY)

OMNI3D_INDOOR: frozenset[str] = frozenset({
    "stationery", "sink", "table", "floor mat", "bottle", "bookcase", "bin", "blinds",
    "pillow", "bicycle", "refrigerator", "night stand", "chair", "sofa", "books", "oven",
    "towel", "cabinet", "window", "curtain", "bathtub", "laptop", "desk", "television",
    "clothes", "stove", "cup", "shelves", "box", "shoes", "mirror", "door", "picture", "lamp",
    "machine", "counter", "bed", "toilet"})
OMNI3D_OUTDOOR: frozenset[str] = frozenset({
    "cyclist", "pedestrian", "trailer", "bus", "motorcycle", "car", "barrier", "truck", "van",
    "traffic cone", "bicycle"})

_SUNRGBD = frozenset({
    "bicycle", "books", "bottle", "chair", "cup", "laptop", "shoes", "towel", "blinds",
    "window", "lamp", "shelves", "mirror", "sink", "cabinet", "bathtub", "door", "toilet",
    "desk", "box", "bookcase", "picture", "table", "counter", "bed", "night stand", "pillow",
    "sofa", "television", "floor mat", "curtain", "clothes", "stationery", "refrigerator",
    "bin", "stove", "oven", "machine"})
_HYPERSIM = frozenset({
    "books", "chair", "towel", "blinds", "window", "lamp", "shelves", "mirror", "sink",
    "cabinet", "bathtub", "door", "toilet", "desk", "box", "bookcase", "picture", "table",
    "counter", "bed", "night stand", "pillow", "sofa", "television", "floor mat", "curtain",
    "clothes", "stationery", "refrigerator"})
# Release subset name -> that source dataset's Omni3D categories (train / val / test).
OMNI3D_SUBSET_CATEGORIES: dict[str, frozenset[str]] = {
    "sunrgbd": _SUNRGBD,
    "hypersim": _HYPERSIM,
    "ARKitScenes": frozenset({
        "table", "bed", "sofa", "television", "refrigerator", "chair", "oven", "machine",
        "stove", "shelves", "sink", "cabinet", "bathtub", "toilet"}),
    "Objectron": frozenset({
        "bicycle", "books", "bottle", "camera", "cereal box", "chair", "cup", "laptop",
        "shoes"}),
    "kitti": frozenset({"pedestrian", "car", "cyclist", "van", "truck"}),
    "nuscenes": frozenset({
        "pedestrian", "car", "truck", "traffic cone", "barrier", "motorcycle", "bicycle",
        "bus", "trailer"}),
}
# Hypersim's test annotations hold no toilet (omni3d's `Hypersim_test` list).
_HYPERSIM_TEST = _HYPERSIM - {"toilet"}
# The Omni3D test split's release subsets, in the order of omni3d's test datasets
# (`Base_Omni3D.yaml`, `DATASETS.TEST`).
OMNI3D_SUBSETS: tuple[str, ...] = ("sunrgbd", "hypersim", "ARKitScenes", "Objectron", "kitti",
                                   "nuscenes")

_FROM_VOCABULARY = {v: k for k, v in OMNI3D_TO_VOCABULARY.items()}
assert len(OMNI3D_CATEGORIES) == 50 and len(OMNI3D_INDOOR) == 38 and len(OMNI3D_OUTDOOR) == 11
assert OMNI3D_INDOOR | OMNI3D_OUTDOOR <= set(OMNI3D_CATEGORIES)
assert all(s <= set(OMNI3D_CATEGORIES) for s in OMNI3D_SUBSET_CATEGORIES.values())
assert all(categories_lib.is_known(v) for v in OMNI3D_TO_VOCABULARY.values())
assert len(_FROM_VOCABULARY) == len(OMNI3D_TO_VOCABULARY)


def omni3d_name(category: str) -> str | None:
  """The Omni3D category of a vocabulary class (any spelling), or None."""
  if not categories_lib.is_known(category):
    return None
  return _FROM_VOCABULARY.get(categories_lib.canonical_category(category))


def subset_categories(subset: str, split: str = "test") -> frozenset[str] | None:
  """The Omni3D categories of a release subset's source dataset; None for a subset that
  is not an Omni3D source dataset (its categories are then those its ground truth holds)."""
  if subset == "hypersim" and split == "test":
    return _HYPERSIM_TEST
  return OMNI3D_SUBSET_CATEGORIES.get(subset)
