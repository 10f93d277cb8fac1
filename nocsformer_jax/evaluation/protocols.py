"""The paper's evaluation protocols (paper §5, appendix) and Omni3D's, as named configs.

A protocol says which release subsets and split are scored, which classes
are averaged over, and which metrics the paper reports for it. Use it with
the benchmark (`--protocol=NAME`) or the eval loop (`protocol.eval_config()`).
Subsets = None means every subset of the release folder.
"""

import dataclasses

from nocsformer_jax.evaluation import evaluator
from nocsformer_jax.evaluation import omni3d_categories

# The 75 classes "with accurate ground truth NOCS and masks" of paper §5.1,
# in the order of the appendix's per-class table (table:suppl-per-class-nocs).
OMNINOCS_75_CLASSES: tuple[str, ...] = (
    "car", "blinds", "van", "monitor", "curtain", "mirror", "toilet", "air conditioner",
    "closet", "stove", "cyclist", "board", "clothes", "pedestrian", "toaster", "dresser",
    "painting", "bookcase", "shelves",
    "door", "truck", "bottle", "printer", "sofa", "computer", "fireplace", "picture", "chair",
    "vase", "person", "coffee maker", "sink", "potted plant", "drawers", "television", "bed",
    "keyboard", "microwave",
    "machine", "plates", "lamp", "soundsystem", "cup", "cabinet", "refrigerator",
    "night stand", "bathtub", "fan", "rack", "tray", "towel", "tissues", "pen", "bowl",
    "oven", "desk", "phone",
    "bag", "toys", "table", "blanket", "bin", "cart", "fire extinguisher", "faucet",
    "kitchen pan", "pillow", "stationery", "box", "utensils", "counter", "books", "tram",
    "electronics", "projector",
)
# Classes of that table without GT masks in the test split (IoU "-").
CLASSES_WITHOUT_TEST_MASKS: tuple[str, ...] = ("cyclist", "tram")

# NOCS-Real275's six classes (held out of training in the paper).
NOCS_REAL275_CLASSES: tuple[str, ...] = ("bottle", "bowl", "camera", "can", "laptop", "mug")

# "averaged over 5 classes in the KITTI-val subset": the paper does not name
# them; these are the five KITTI classes of the vocabulary.
KITTI_ORIENTATION_CLASSES: tuple[str, ...] = ("car", "van", "truck", "pedestrian", "cyclist")

# Omni3D (whose splits OmniNOCS inherits) uses the KITTI val split of Chen et
# al. (3DOP), i.e. the paper's "KITTI-val", as its KITTI *test* split, and
# nuScenes' official val as its nuScenes test split.
_KITTI_VAL_SPLIT = "test"

NOCS_KEYS = ("nocs_mae", "nocs_psnr", "mask_iou")
AP_KEYS = ("ap3d@25", "ap3d@50", "ap3d_legacy@25", "ap3d_legacy@50")
# mATE / mAOE / mASE: nuScenes' own true-positive errors (nuscenes-devkit); the
# `*_all_pairs` keys: the per-pair means (box_metrics).
LOCALIZATION_KEYS = ("mATE", "mAOE", "mASE", "iou3d_mean", "mATE_all_pairs", "mAOE_all_pairs",
                     "mASE_all_pairs", "mATE_3d")
OMNI3D_KEYS = ("omni3d",)  # AP3D, AP3D@15/25/50, AP3D_in / _out, per_subset, ...
ORIENTATION_KEYS = ("gravity_acc@1", "gravity_acc@5", "gravity_acc@90",
                    "heading_acc@5", "heading_acc@10", "heading_acc@90")


@dataclasses.dataclass(frozen=True)
class Protocol:
  name: str
  description: str
  subsets: tuple[str, ...] | None  # Release subset names; None = all.
  split: str
  categories: tuple[str, ...] | None  # Averaged over; None = all with data.
  metrics: tuple[str, ...]  # The keys the paper reports for it.
  yaw_only: bool = False
  mask_iou_excluded: tuple[str, ...] = ()  # Classes without GT masks in the split.
  ate_ground_plane: bool = False  # mATE_all_pairs on the ground plane (mATE_3d stays 3D).
  nuscenes_tp: bool = False  # mATE / mASE / mAOE as nuscenes-devkit computes them.
  omni3d: bool = False  # Also Omni3D's AP3D (evaluation.omni3d).

  def eval_config(self, **overrides) -> evaluator.EvalConfig:
    kwargs = dict(categories=self.categories, yaw_only=self.yaw_only,
                  mask_iou_excluded=self.mask_iou_excluded,
                  ate_ground_plane=self.ate_ground_plane, nuscenes_tp=self.nuscenes_tp,
                  omni3d=self.omni3d)
    kwargs.update(overrides)
    return evaluator.EvalConfig(**kwargs)


PROTOCOLS: dict[str, Protocol] = {p.name: p for p in (
    Protocol(
        name="omninocs75",
        description="NOCS / mask quality on the 75 OmniNOCS classes with reliable GT "
                    "(paper Table 3 and the appendix per-class table), NOCS-Real275 excluded.",
        subsets=("kitti", "vkitti", "nuscenes", "waymo", "cityscapes", "hypersim",
                 "Objectron", "ARKitScenes", "sunrgbd"),
        split="test", categories=OMNINOCS_75_CLASSES, metrics=NOCS_KEYS,
        mask_iou_excluded=CLASSES_WITHOUT_TEST_MASKS),
    Protocol(
        name="nocs_real275",
        description="Zero-shot NOCS-Real275 (held out of training): NOCS quality (Table 3) and "
                    "3D-IoU mAP at 25/50 (Table 5; legacy IoU for published numbers).",
        subsets=("NOCSreal275",), split="test", categories=NOCS_REAL275_CLASSES,
        metrics=NOCS_KEYS + AP_KEYS),
    Protocol(
        name="kitti_val_orientation",
        description="Gravity / heading axis accuracy on KITTI-val, 5 classes (Table 6).",
        subsets=("kitti",), split=_KITTI_VAL_SPLIT, categories=KITTI_ORIENTATION_CLASSES,
        metrics=ORIENTATION_KEYS),
    Protocol(
        name="nuscenes_localization",
        description="nuScenes true-positive localization metrics (Table 4), as "
                    "nuscenes-devkit computes them: predictions matched within 2 m of "
                    "ground-plane centre distance, cumulative means over recall above 0.1, "
                    "per class then mean; mATE on the ground plane, mASE 1 - IoU of aligned "
                    "boxes, mAOE the yaw difference. IoU and orientation error use only the "
                    "predicted yaw; *_all_pairs are the means over every pair.",
        subsets=("nuscenes",), split="test", categories=None,
        metrics=LOCALIZATION_KEYS, yaw_only=True, ate_ground_plane=True, nuscenes_tp=True),
    Protocol(
        name="omni3d",
        description="Omni3D's AP3D as omni3d's evaluator computes it (3D IoU 0.05:0.05:0.50, "
                    "101 recall points, 100 detections, depth ranges, proximity evaluation "
                    "on SUN RGB-D and Objectron) on the Omni3D test subsets: the 50-category, "
                    "indoor and outdoor means and each subset's (the `omni3d` key); box "
                    "prompts are matched as detections.",
        subsets=omni3d_categories.OMNI3D_SUBSETS, split="test", categories=None,
        metrics=OMNI3D_KEYS, omni3d=True),
)}


def get_protocol(name: str) -> Protocol:
  try:
    return PROTOCOLS[name]
  except KeyError:
    raise ValueError(f"unknown protocol {name!r}; expected one of {sorted(PROTOCOLS)}") from None
