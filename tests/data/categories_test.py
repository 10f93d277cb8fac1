"""The category vocabulary."""

import pytest

from nocsformer_jax.data import categories


def test_paper_table_classes_in_order():
  assert categories.CATEGORIES[:4] == ("car", "blinds", "van", "monitor")
  assert categories.CATEGORIES[74] == "projector"  # Last of the 75 classes of the paper's table.
  for name in ("night stand", "fire extinguisher", "kitchen pan", "potted plant", "coffee maker"):
    assert name in categories.CATEGORIES
  for name in ("mug", "laptop", "camera", "can", "window"):  # Named elsewhere in the paper.
    assert name in categories.CATEGORIES
  assert len(set(categories.CATEGORIES)) == len(categories.CATEGORIES)


def test_lookup_normalises_and_accepts_aliases():
  assert categories.category_index("car") == 0
  assert categories.category_index("Night_Stand") == categories.CATEGORIES.index("night stand")
  assert categories.canonical_category("Couch") == "sofa"
  assert categories.canonical_category("TV") == "television"


def test_unknown_category_error():
  with pytest.raises(categories.UnknownCategoryError, match="unknown category 'spaceship'"):
    categories.category_index("spaceship")
  assert not categories.is_known("spaceship")


def test_any_name_is_kept_with_one_other_id():
  assert categories.category_name("Space_Ship") == "space ship"
  assert categories.category_id("Space_Ship") == categories.OTHER_ID == categories.NUM_CATEGORIES
  assert categories.symmetry("space ship") == "none"
  assert categories.category_name("Shoes") == "shoe"  # Omni3D's spelling.
  assert categories.category_id("Traffic_Cone") == categories.CATEGORIES.index("traffic cone")
  assert categories.stored_name(b"traffic cone") == "traffic cone"


def test_table_covers_omni3d():
  from nocsformer_jax.evaluation import omni3d_categories  # pylint: disable=g-import-not-at-top
  assert all(categories.is_known(c) for c in omni3d_categories.OMNI3D_CATEGORIES)
  # nuscenes-devkit scores a barrier's heading modulo 180 degrees; a cone has none.
  assert categories.symmetry("barrier") == "z180" and categories.symmetry("traffic cone") == "z"


def test_symmetry_flags():
  for name in ("bottle", "can", "bowl", "cup"):
    assert categories.is_z_symmetric(name) and not categories.is_z180_symmetric(name)
  assert categories.is_z180_symmetric("table")
  for name in ("car", "chair", "mug", "sofa", "monitor"):
    assert categories.symmetry(name) == "none"


def test_synthetic_categories_in_vocabulary():
  assert len(categories.SYNTHETIC_CATEGORIES) >= 8
  assert all(categories.is_known(c) for c in categories.SYNTHETIC_CATEGORIES)


def test_symmetry_turn_mask():
  mask = categories.symmetry_turn_mask(12)
  assert mask.shape == (categories.NUM_CATEGORIES + 1, 12)
  assert mask[categories.OTHER_ID].tolist() == [True] + [False] * 11  # Unknown: "none".
  assert mask[categories.category_index("bottle")].all()  # "z": every turn.
  table = mask[categories.category_index("table")]  # "z180": the label and the half turn.
  assert table[0] and table[6] and table.sum() == 2
  chair = mask[categories.category_index("chair")]  # Asymmetric: the label only.
  assert chair[0] and chair.sum() == 1
  kinds = [categories.symmetry(n) for n in categories.CATEGORIES]
  assert mask[:categories.OTHER_ID].sum(axis=1).tolist() == [{"none": 1, "z180": 2, "z": 12}[k] for k in kinds]
  for bad in (0, 3, 1):
    with pytest.raises(ValueError, match="even"):
      categories.symmetry_turn_mask(bad)
