"""The paper's protocols."""

from nocsformer_jax.data import categories
from nocsformer_jax.data import release
from nocsformer_jax.evaluation import protocols


def test_75_class_list_is_the_paper_table():
  classes = protocols.OMNINOCS_75_CLASSES
  assert len(classes) == 75 and len(set(classes)) == 75
  assert all(c == categories.canonical_category(c) for c in classes)
  # Paper: car has the best MAE (0.037), projector the worst (0.185).
  assert classes[0] == "car" and classes[-1] == "projector"
  assert set(protocols.CLASSES_WITHOUT_TEST_MASKS) <= set(classes)


def test_protocols_are_consistent():
  assert set(protocols.PROTOCOLS) == {"omninocs75", "nocs_real275", "kitti_val_orientation",
                                      "nuscenes_localization", "omni3d"}
  for p in protocols.PROTOCOLS.values():
    assert p.split in release.SPLITS
    for s in p.subsets or ():
      assert release.canonical_subset(s) == s
    for c in p.categories or ():
      assert categories.is_known(c)
    config = p.eval_config()
    assert config.categories == p.categories
  # NOCS-Real275 is held out of the 75-class protocol.
  assert "NOCSreal275" not in protocols.get_protocol("omninocs75").subsets
  assert protocols.get_protocol("nuscenes_localization").eval_config().yaw_only
  assert protocols.get_protocol("nuscenes_localization").eval_config().nuscenes_tp
  assert not protocols.get_protocol("omninocs75").eval_config().nuscenes_tp
  assert protocols.get_protocol("omni3d").eval_config().omni3d
  assert not protocols.get_protocol("omninocs75").eval_config().omni3d
  assert (protocols.get_protocol("omninocs75").eval_config().mask_iou_excluded ==
          protocols.CLASSES_WITHOUT_TEST_MASKS)
  assert len(protocols.KITTI_ORIENTATION_CLASSES) == 5
