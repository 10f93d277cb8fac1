"""Model outputs -> release-format objects and maps (`nocsformer_jax.outputs`)."""

import types

import numpy as np

from nocsformer_jax import outputs
from nocsformer_jax.data import categories

S = 4  # RoI grid.


def _one_box_frame(logit: float):
  """A 16 x 16 frame seen by the model at half resolution, one box, one object."""
  example = {"intrinsics": np.asarray([100.0, 100.0, 8.0, 8.0]),
             "image": np.zeros((16, 16, 3), np.uint8), "nocs_image_downscale": 1.0,
             "nocs": np.zeros((16, 16, 4), np.uint16),
             "objects": {"object_id": np.asarray([7]), "category": np.asarray([b"mug"])}}
  batch = {"intrinsics": np.asarray([[50.0, 50.0, 4.0, 4.0]], np.float32),
           "boxes": np.asarray([[[2.0, 2.0, 6.0, 6.0], [0.0, 0.0, 1.0, 1.0]]], np.float32),
           "box_valid": np.asarray([[True, False]]), "object_id": np.asarray([[7, 0]]),
           "category": np.asarray([[categories.CATEGORIES.index("mug"), 0]])}
  rotation = np.eye(3)[None, None].repeat(2, 1)
  out = {"mask_logits": np.full((1, 2, S, S), logit, np.float32),
         "nocs": np.full((1, 2, S, S, 3), 0.25, np.float32), "rotation": rotation,
         "translation": np.asarray([[[0.0, 0.0, 2.0], [0.0, 0.0, 1.0]]]),
         "size": np.asarray([[[0.1, 0.1, 0.12], [1.0, 1.0, 1.0]]])}
  return out, batch, example


def test_mask_probability_is_the_sigmoid():
  np.testing.assert_allclose(outputs.mask_probability(np.asarray([0.0, np.log(3.0)])),
                             [0.5, 0.75], rtol=1e-12)


def test_frame_predictions_map_the_box_back_to_the_image_and_paste_its_cells():
  out, batch, example = _one_box_frame(logit=4.0)
  objects, nocs, instances = outputs.frame_predictions(out, batch, example, 0,
                                                       mask_threshold=0.5)
  assert len(objects) == 1  # The padded slot is not an object.
  obj = objects[0]
  assert (obj.object_id, obj.category) == (7, "mug")
  np.testing.assert_allclose(obj.box2d, [4.0, 4.0, 12.0, 12.0])  # Model px / 0.5.
  np.testing.assert_allclose(obj.score, 1.0 / (1.0 + np.exp(-4.0)), rtol=1e-6)
  np.testing.assert_allclose(obj.translation, [0.0, 0.0, 2.0])
  # Pixel (i, j) centre (j + .5, i + .5) inside [4, 12): the box's 8 x 8 pixels.
  expected = np.zeros((16, 16), bool)
  expected[4:12, 4:12] = True
  np.testing.assert_array_equal(instances == 7, expected)
  np.testing.assert_array_equal(instances[~expected], 0)
  np.testing.assert_allclose(nocs[expected], 0.25, atol=1e-6)


def test_frame_predictions_use_the_given_mask_threshold():
  out, batch, example = _one_box_frame(logit=1.0)  # Probability 0.731.
  _, _, below = outputs.frame_predictions(out, batch, example, 0, mask_threshold=0.7)
  _, _, above = outputs.frame_predictions(out, batch, example, 0, mask_threshold=0.75)
  assert (below == 7).sum() == 64 and (above == 7).sum() == 0


def test_compose_maps_ids_and_empty_image():
  pred = types.SimpleNamespace(mask_prob=np.full((S, S), 0.9), nocs=np.full((S, S, 3), 0.5),
                               box2d=np.asarray([0.0, 0.0, 4.0, 2.0]))
  nocs, instances = outputs.compose_maps([pred], 6, 8, mask_threshold=0.5, object_ids=[3])
  assert instances.shape == (6, 8) and set(np.unique(instances)) == {0, 3}
  assert (instances == 3).sum() == 8  # 4 x 2 pixels.
  nocs, instances = outputs.compose_maps([], 6, 8, mask_threshold=0.5)
  assert nocs.shape == (6, 8, 3) and not instances.any()
