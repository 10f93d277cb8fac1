"""The frames every evaluator is fed (`evaluators/common.py`)."""

import numpy as np

from nocsformer_jax.data import categories
from nocsformer_jax.evaluators import common


def test_gt_frame_leaves_the_objects_without_a_mask_out_of_the_mask_iou():
  # has_mask per object (the build's measurement): the frame's masked objects are scored.
  instances = np.zeros((4, 6, 1), np.uint16)
  instances[1:3, 0:2] = 3
  instances[1, 4] = instances[3, 5] = 8  # Points.
  example = {"nocs": np.zeros((4, 6, 4), np.uint16), "instances": instances,
             "objects": {"object_id": np.array([3, 8, 9], np.int32),
                         "category": np.array([categories.CATEGORIES.index("car")] * 3),
                         "rotation": np.tile(np.eye(3, dtype=np.float32), (3, 1, 1)),
                         "translation": np.array([[0, 0, 5.0]] * 3, np.float32),
                         "size": np.ones((3, 3), np.float32),
                         "has_mask": np.array([True, False, False])}}
  objects, maps = common.gt_frame(example)
  assert [o.object_id for o in objects] == [3, 8, 9]
  assert maps.no_mask_ids == frozenset({8, 9}) and maps.has_masks
  np.testing.assert_array_equal(maps.instances, instances[..., 0])
