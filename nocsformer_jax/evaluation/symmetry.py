"""The one table of symmetric categories used by evaluation.

Two kinds of symmetry matter for scoring (SPEC §5):

  * rotationally symmetric about the object +Z (up) axis ("z"): the heading
    (+X) is undefined, so `heading_acc@*` and `mAOE` leave these categories
    out; the 3D IoU of such a prediction is maximised over rotations of the
    predicted box about its own Z axis (NOCS-Real275 protocol);
  * unchanged by a 180 degree turn about +Z ("z180"): yaw errors have period
    pi (and heading errors are folded: `min(theta, pi - theta)`).

The marks come from `nocsformer_jax.data.categories` (the vocabulary is the
only place that says which class is symmetric); a `SymmetryTable` can
override them for an experiment (`SymmetryTable.from_vocabulary().replace(...)`
or `with_overrides`).
"""

import dataclasses
from typing import Iterable, Mapping

import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data import categories as categories_lib

_KINDS = categories_lib.SYMMETRIES  # ("none", "z", "z180")


@dataclasses.dataclass(frozen=True)
class SymmetryTable:
  """Category name -> symmetry kind ("none" | "z" | "z180").

  Names are canonical vocabulary spellings; categories missing from `kinds`
  are asymmetric ("none").
  """
  kinds: Mapping[str, str]

  def __post_init__(self):
    bad = {k: v for k, v in self.kinds.items() if v not in _KINDS}
    if bad:
      raise ValueError(f"unknown symmetry kinds {bad}; expected one of {_KINDS}")

  @classmethod
  def from_vocabulary(cls) -> "SymmetryTable":
    """The marks of `nocsformer_jax.data.categories` (the project default)."""
    return cls({c.name: c.symmetry for c in categories_lib.CATEGORY_TABLE})

  def with_overrides(self, overrides: Mapping[str, str] | None = None, *,
                     z_symmetric: Iterable[str] = (),
                     z180_symmetric: Iterable[str] = (),
                     asymmetric: Iterable[str] = ()) -> "SymmetryTable":
    """A copy with some categories re-marked (names canonicalised)."""
    kinds = dict(self.kinds)
    updates = dict(overrides or {})
    updates.update({n: "z" for n in z_symmetric})
    updates.update({n: "z180" for n in z180_symmetric})
    updates.update({n: "none" for n in asymmetric})
    for name, kind in updates.items():
      kinds[_canonical(name)] = kind
    return SymmetryTable(kinds)

  def kind(self, category: str) -> str:
    return self.kinds.get(category, "none")

  def is_z_symmetric(self, category: str) -> bool:
    return self.kind(category) == "z"

  def is_z180_symmetric(self, category: str) -> bool:
    return self.kind(category) == "z180"

  def turns(self, category: str, z_steps: int) -> np.ndarray:
    """`(K, 3, 3)` the turns about +Z that map `category` onto itself, the identity first.

    `"none"`: the identity; `"z180"`: it and the half turn; `"z"`: `z_steps`
    equal steps of a full turn (`geometry.z_turns`).
    """
    kind = self.kind(category)
    if kind == "z" and z_steps > 1:
      return geometry.z_turns(z_steps)
    if kind == "z180":
      return geometry.z_turns(2)
    return np.eye(3)[None]


def _canonical(name: str) -> str:
  return categories_lib.category_name(name)
