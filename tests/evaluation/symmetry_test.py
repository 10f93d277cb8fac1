"""The symmetric-category table comes from the vocabulary and can be overridden."""

import pytest

from nocsformer_jax.data import categories
from nocsformer_jax.evaluation.symmetry import SymmetryTable


def test_defaults_follow_vocabulary_and_overrides():
  table = SymmetryTable.from_vocabulary()
  for c in categories.CATEGORY_TABLE:
    assert table.is_z_symmetric(c.name) == categories.is_z_symmetric(c.name)
    assert table.is_z180_symmetric(c.name) == categories.is_z180_symmetric(c.name)
  assert table.is_z_symmetric("bottle") and not table.is_z_symmetric("car")
  changed = table.with_overrides(z_symmetric=["Mug"], asymmetric=["bottle"],
                                 z180_symmetric=["car"])
  assert changed.is_z_symmetric("mug") and not changed.is_z_symmetric("bottle")
  assert changed.is_z180_symmetric("car")
  assert table.is_z_symmetric("bottle")  # The original is unchanged.
  with pytest.raises(ValueError, match="unknown symmetry"):
    SymmetryTable({"car": "spherical"})
