"""The model's benchmark metrics: the top level of `eval_<step>.json` (SPEC §5 keys)."""

from typing import Any, Mapping, Sequence

import numpy as np

from nocsformer_jax.evaluators import common


class MetricsEvaluator:
  """The model's predictions scored as `nocsformer_jax.benchmark` scores a release folder."""

  def __init__(self, scoring: common.Scoring):
    self._scorer = common.FrameScorer(scoring)

  def update(self, batch: Mapping[str, np.ndarray], outputs: Mapping[str, np.ndarray],
             frames: Sequence[common.EvalFrame]) -> None:
    self._scorer.add(outputs, batch, frames)

  def result(self) -> dict[str, Any]:
    return self._scorer.result()
