"""Per-category sums and counts: the mergeable state behind every metric.

Metrics are means of per-category means (SPEC §5). Keeping `sum` and `count`
per (metric, category) instead of running means makes the state exactly
mergeable across hosts and shards (`merge` adds), and the result independent
of the order in which frames arrive. The state is plain Python (nested dicts
of floats / ints), so it pickles and serialises to JSON for a host gather.
"""

import dataclasses
import math
from typing import Iterable


@dataclasses.dataclass
class CategorySums:
  """`sums[metric][category]` (float) and `counts[metric][category]` (int)."""
  sums: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)
  counts: dict[str, dict[str, int]] = dataclasses.field(default_factory=dict)

  def add(self, metric: str, category: str, value: float, count: int = 1) -> None:
    """Adds `value` (already summed over `count` items) to (metric, category)."""
    s = self.sums.setdefault(metric, {})
    c = self.counts.setdefault(metric, {})
    s[category] = s.get(category, 0.0) + float(value)
    c[category] = c.get(category, 0) + int(count)

  def count(self, metric: str, category: str | None = None) -> int:
    """Count of one category, or over all categories when `category` is None."""
    c = self.counts.get(metric, {})
    return sum(c.values()) if category is None else c.get(category, 0)

  def category_means(self, metric: str) -> dict[str, float]:
    """`{category: sum / count}` for categories with a non-zero count."""
    s, c = self.sums.get(metric, {}), self.counts.get(metric, {})
    return {k: s[k] / n for k, n in c.items() if n > 0}

  def mean_of_means(self, metric: str, categories: Iterable[str] | None = None) -> float | None:
    """Mean over categories of the per-category means; None if none has data."""
    means = self.category_means(metric)
    if categories is not None:
      wanted = set(categories)
      means = {k: v for k, v in means.items() if k in wanted}
    if not means:
      return None
    return math.fsum(means.values()) / len(means)

  def categories(self) -> set[str]:
    return {k for c in self.counts.values() for k, n in c.items() if n > 0}

  def merge(self, other: "CategorySums") -> "CategorySums":
    """A new state equal to the sum of both (neither input is changed)."""
    out = CategorySums()
    for state in (self, other):
      for metric, cats in state.counts.items():
        for category, n in cats.items():
          out.add(metric, category, state.sums.get(metric, {}).get(category, 0.0), n)
    return out

  def update(self, other: "CategorySums") -> None:
    """In-place `self += other`."""
    for metric, cats in other.counts.items():
      for category, n in cats.items():
        self.add(metric, category, other.sums.get(metric, {}).get(category, 0.0), n)

  def state_dict(self) -> dict:
    return {"sums": {m: dict(c) for m, c in self.sums.items()},
            "counts": {m: dict(c) for m, c in self.counts.items()}}

  @classmethod
  def from_state_dict(cls, state: dict) -> "CategorySums":
    return cls({m: {k: float(v) for k, v in c.items()} for m, c in state["sums"].items()},
               {m: {k: int(v) for k, v in c.items()} for m, c in state["counts"].items()})
