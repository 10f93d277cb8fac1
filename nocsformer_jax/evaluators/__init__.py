"""Evaluators: what the eval loop measures and writes, one class each (big_vision style).

The eval loop (`eval_loop.evaluate`) runs the model once per batch and hands the batch,
the model's NumPy outputs and the batch's frames (`common.EvalFrame`: the raw example and
its ground truth) to every evaluator; at the end it asks each for its part of the result.
One interface (`common.Evaluator`):

    update(batch, outputs, frames)   per batch
    result() -> dict                 at the end; merges every process's state, so every
                                     process calls it, in the same order

  metrics         MetricsEvaluator: the model's benchmark metrics (SPEC §5 keys)
  baselines       BaselinesEvaluator: the non-learned baselines (`models/baselines.py`),
                  scored by the same code path; `comparison_table`, the end-of-eval table
  attribution     AttributionEvaluator: the oracle attribution (each composed quantity
                  from the ground truth in turn)
  visualizations  VisualizationEvaluator: input | prediction | ground truth figures
  predictions     PredictionWriter: the model's predictions as a release-format folder

Configured by `config.eval.*` (`eval_loop.make_evaluators`: `baselines`, `attribution`,
`num_visualizations`, `write_predictions`). Evaluators import `evaluation`, `outputs`,
`visualization`, `geometry`, `data` and the model's non-learned parts (`models.baselines`,
`models.localization`); never a Flax model, the optimizer or the input pipeline.
"""
