"""The baselines evaluator and the end-of-eval table (`evaluators/baselines.py`)."""

import concurrent.futures

import numpy as np

from nocsformer_jax import input_pipeline
from nocsformer_jax.data import categories
from nocsformer_jax.evaluation import evaluator
from nocsformer_jax.evaluators import baselines
from nocsformer_jax.evaluators import common
from nocsformer_jax.models import baselines as baselines_lib


def test_comparison_table_puts_the_model_beside_each_baseline():
  metrics = {"nocs_mae": 0.1055, "nocs_mae_sym": 0.08, "mask_iou": 0.7035, "iou3d_mean": 0.25,
             "ap3d@25": 0.5, "ap3d@50": 0.125, "mATE": 1.5, "mASE": 0.56, "mAOE": None,
             "num_frames": 4,
             "baselines": {"gt_category_mean": {"nocs_mae": 0.0954, "mask_iou": 0.7099,
                                                "mASE": 0.25},
                           "class_agnostic_mean": {"nocs_mae": 0.2}}}
  lines = baselines.comparison_table(metrics).splitlines()
  assert lines[0].split() == ["predictor", "GT", "category", "NOCS", "mAE", "mAE", "sym", "mask",
                              "IoU", "3D", "IoU", "AP@25", "AP@50", "mATE", "mASE", "mAOE"]
  assert lines[1].split() == ["model", "no", "0.1055", "0.0800", "0.7035", "0.2500", "0.5000",
                              "0.1250", "1.5000", "0.5600", "-"]
  assert lines[2].split() == ["gt_category_mean", "given", "0.0954", "-", "0.7099", "-", "-",
                              "-", "-", "0.2500", "-"]
  assert lines[3].split() == ["class_agnostic_mean", "no", "0.2000"] + ["-"] * 8
  assert lines[4] == "lower is better: NOCS mAE, mAE sym, mATE, mASE, mAOE"
  # Fixed width: every value ends under the end of its heading.
  assert len({len(line) for line in lines[:4]}) == 1
  assert lines[0].index("NOCS mAE") + len("NOCS mAE") == lines[1].index("0.1055") + 6
  # Without baselines: the model's row alone.
  alone = baselines.comparison_table({"nocs_mae": 0.1}).splitlines()
  assert len(alone) == 3 and alone[1].split()[:3] == ["model", "no", "0.1000"]


def test_the_evaluator_scores_every_baseline_once_its_sums_arrive(tiny_config):
  grid = 2 * tiny_config.model.roi_size
  train = input_pipeline.create_eval_iterator(tiny_config, split="train",
                                              max_instances=tiny_config.input.max_instances)
  sums = baselines_lib.BaselineStats.sums(iter([next(train)]), baselines.NUM_IDS, grid)
  scoring = common.Scoring(evaluator.EvalConfig(),
                           tiny_config.model.localization.mask_threshold,
                           tiny_config.data.map_alignment)
  pending = concurrent.futures.Future()
  evaluator_ = baselines.BaselinesEvaluator(scoring, pending, normalization="diagonal")
  pending.set_result(sums)  # Fitted meanwhile; read at the first batch.
  batch = next(input_pipeline.create_eval_iterator(tiny_config, split="val"))
  raw = input_pipeline.raw_eval_examples(tiny_config, "val")
  frames = [common.eval_frame(next(raw), int(i)) for i in np.nonzero(batch["image_valid"])[0]]
  assert [f.frame_id for f in frames] == [b.decode() for b in batch["frame_id"][:len(frames)]]
  evaluator_.update(batch, {}, frames)
  result = evaluator_.result()["baselines"]
  assert list(result) == list(baselines_lib.BASELINES)
  # Each row is its baseline's outputs, from per-category or pooled statistics, scored alike.
  for name, spec in baselines_lib.BASELINES.items():
    stats = baselines_lib.BaselineStats.from_sums(sums, pool_categories=not spec.given_gt_category)
    scorer = common.FrameScorer(scoring)
    scorer.add(baselines_lib.baseline_outputs(stats, batch, name, "diagonal",
                                              scoring.mask_threshold), batch, frames)
    assert result[name] == scorer.result(), name
    assert result[name]["num_frames"] == len(frames) and result[name]["num_gt"] > 0
  assert result["class_agnostic_mean"]["nocs_mae"] != result["gt_category_mean"]["nocs_mae"]
