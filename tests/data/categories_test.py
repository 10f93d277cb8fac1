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


def test_symmetry_flags():
  for name in ("bottle", "can", "bowl", "cup"):
    assert categories.is_z_symmetric(name) and not categories.is_z180_symmetric(name)
  assert categories.is_z180_symmetric("table")
  for name in ("car", "chair", "mug", "sofa", "monitor"):
    assert categories.symmetry(name) == "none"


def test_synthetic_categories_in_vocabulary():
  assert len(categories.SYNTHETIC_CATEGORIES) >= 8
  assert all(categories.is_known(c) for c in categories.SYNTHETIC_CATEGORIES)
