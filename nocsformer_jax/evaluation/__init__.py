"""Evaluation: NOCS, 3D box and orientation metrics (SPEC §5) and protocols.

Imports only `nocsformer_jax.geometry` and `nocsformer_jax.data` (SPEC §8):
scoring predictions never builds or loads a model.

  nocs_metrics         NOCS mAE / PSNR, mask IoU
  box_metrics          pairing, AP (exact and legacy NOCS IoU), mATE/mASE/mAOE (per pair,
                       and nuScenes' true-positive errors as nuscenes-devkit computes them)
  orientation_metrics  gravity / heading axis accuracies
  symmetry             the symmetric-category table
  omni3d               Omni3D's AP3D, as omni3d's evaluator computes it
  omni3d_categories    Omni3D's category sets and their vocabulary names
  evaluator            EvalConfig, FrameMaps, MetricsAccumulator, evaluate_frame, merge
  protocols            the paper's evaluation protocols
"""
