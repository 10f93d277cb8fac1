"""nocsformer_jax.inference: restoring a checkpoint, the predictor, the pose solvers.

The checkpoint is a tiny random-weight NOCSformer created and saved exactly as a
training run does (`train_state.create_train_state` + `checkpointing.Checkpointer`,
`config.json` from `config.to_json_best_effort`); `predict_test` reuses it.
"""

import pathlib

import numpy as np
import pytest
import skimage.data

from configs import omninocs
from nocsformer_jax import geometry
from nocsformer_jax import inference
from nocsformer_jax import outputs
from nocsformer_jax import visualization

ROOT = pathlib.Path(__file__).resolve().parents[1]
STEP = 7


def tiny_config():
  """configs/omninocs.py:tiny (56 px input, 16-wide layers)."""
  return omninocs.get_config("tiny")


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  """A workdir as a training run leaves it: config.json + checkpoints/<STEP>."""
  from nocsformer_jax import checkpointing  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import optim  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import sharding  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import train_state  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.models import registry  # pylint: disable=g-import-not-at-top
  config = tiny_config()
  path = tmp_path_factory.mktemp("workdir")
  model = registry.build_model(config)
  tx, _ = optim.make_optimizer(config)
  state, _ = train_state.create_train_state(config, model, tx, sharding.make_mesh(config.mesh))
  (path / checkpointing.CONFIG_FILE).write_text(config.to_json_best_effort(indent=2))
  ckpt = checkpointing.Checkpointer(path, save_every=1)
  assert ckpt.save(STEP, state, {"examples_seen": 0}, force=True)
  ckpt.close()
  return path, state


@pytest.fixture(scope="module")
def predictor(workdir):
  return inference.NOCSformerPredictor.from_checkpoint(workdir[0] / "checkpoints" / str(STEP))


# -- API -----------------------------------------------------------------------------


def test_restored_params_equal_the_saved_ones(workdir, predictor):
  _, state = workdir
  import jax  # pylint: disable=g-import-not-at-top
  saved, restored = jax.tree.leaves(state.params), jax.tree.leaves(predictor.params)
  assert len(saved) == len(restored)
  for a, b in zip(saved, restored):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert predictor.step == STEP
  # The workdir itself resolves to its latest step.
  assert inference.resolve_checkpoint(workdir[0]) == (workdir[0], None)


def test_restore_checks_the_step_before_building_the_model(tmp_path, monkeypatch):
  from nocsformer_jax.models import registry  # pylint: disable=g-import-not-at-top

  def no_model(*args, **kwargs):
    raise AssertionError("the model was built for a workdir without checkpoints")

  monkeypatch.setattr(registry, "build_model", no_model)
  with pytest.raises(inference.PredictError, match="no checkpoint in"):
    inference.restore_params(tiny_config(), tmp_path)


def test_predict_outputs_are_consistent_and_compiled_once_per_bucket(predictor):
  image = skimage.data.chelsea()
  height, width = image.shape[:2]
  boxes = np.array([[100.0, 20.0, 300.0, 280.0], [250.5, 50.0, 440.0, 290.0]])
  k = np.array([400.0, 410.0, 220.0, 150.0])
  results = predictor.predict(image, boxes, k, box_scores=[0.5, 1.0])
  assert len(results) == 2
  s = 14
  for r, box, box_score in zip(results, boxes, (0.5, 1.0)):
    assert r.nocs.shape == (s, s, 3) and r.mask_prob.shape == (s, s)
    assert np.all((r.nocs >= 0) & (r.nocs <= 1))
    np.testing.assert_array_equal(r.mask, r.mask_prob > 0.5)
    assert r.image_nocs.shape == (height, width, 3) and r.image_mask.shape == (height, width)
    # The pasted mask lives inside the box (pixel centres inside it).
    rows, cols = np.nonzero(r.image_mask)
    assert np.all(cols + 0.5 >= box[0]) and np.all(cols + 0.5 < box[2])
    assert np.all(rows + 0.5 >= box[1]) and np.all(rows + 0.5 < box[3])
    np.testing.assert_allclose(r.corners, geometry.box_corners(r.rotation, r.translation, r.size))
    assert geometry.rotation_error(r.rotation) is None and np.all(r.size > 0)
    want_points = geometry.camera_from_nocs(r.nocs[r.mask], r.rotation, r.translation, r.size)
    np.testing.assert_allclose(r.points, want_points)
    np.testing.assert_array_equal(r.colors, visualization.nocs_to_rgb(r.nocs[r.mask]))
    assert r.mask_score == pytest.approx(r.mask_prob.mean())
    assert r.score == pytest.approx(box_score * r.mask_prob.mean())
    np.testing.assert_array_equal(r.box2d, box)
    np.testing.assert_array_equal(r.intrinsics, k)
    assert r.pose_source == "learned"
  counts = dict(predictor.trace_counts)
  assert counts["model"] >= 1
  # Same box bucket (3 <= max_instances = 4), another image size, default intrinsics:
  # the model is not traced again (only the new image size's resize is).
  other = skimage.data.astronaut()[:300, :200]
  again = predictor.predict(other, boxes[:1].tolist() * 3)
  assert predictor.trace_counts["model"] == counts["model"]
  assert predictor.trace_counts["resize"] == counts["resize"] + 1
  # OpenCV convention, as `predict` takes them: the centre of a 200 x 300 image is (99.5, 149.5).
  np.testing.assert_allclose(again[0].intrinsics,
                             [*geometry.intrinsics_from_fov(200, 300, 60.0)[:2], 99.5, 149.5])
  # The same image again: nothing is traced; the outputs are deterministic.
  repeat = predictor.predict(image, boxes, k, box_scores=[0.5, 1.0])
  assert predictor.trace_counts["model"] == counts["model"]
  assert predictor.trace_counts["resize"] == counts["resize"] + 1
  np.testing.assert_allclose(repeat[0].nocs, results[0].nocs, atol=1e-6)
  # A box's prediction does not depend on the padding or on the other boxes.
  alone = predictor.predict(image, boxes[1:], k)
  np.testing.assert_allclose(alone[0].nocs, results[1].nocs, atol=1e-5)
  np.testing.assert_allclose(alone[0].size, results[1].size, rtol=1e-5)


def test_model_input_matches_the_eval_input_pipeline(predictor):
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import input_pipeline  # pylint: disable=g-import-not-at-top
  params = input_pipeline.Params.from_config(predictor.config)
  for height, width in ((300, 451), (512, 512), (37, 100), (101, 33)):
    aug = input_pipeline.augmentation_params(tf.constant(0, tf.int64), tf.constant(height),
                                             tf.constant(width), params, train=False)
    nh, nw, sx, sy = inference.model_input_scale(height, width, 56)
    assert (nh, nw) == tuple(aug["size"].numpy())
    np.testing.assert_allclose((sx, sy), aug["scale"].numpy())
  image = skimage.data.chelsea()
  nh, nw, _, _ = inference.model_input_scale(*image.shape[:2], 56)
  want = tf.image.resize(tf.cast(image, tf.float32) / 255.0, (nh, nw), method="bilinear",
                         antialias=True)
  want = tf.image.pad_to_bounding_box(tf.clip_by_value(want, 0.0, 1.0), 0, 0, 56, 56).numpy()
  resize = predictor._resize_fn(*image.shape[:2])  # pylint: disable=protected-access
  got = np.asarray(resize(image))[0]
  np.testing.assert_allclose(got, want, atol=1e-5)


def test_predict_rejects_bad_inputs(predictor):
  image = np.zeros((40, 60, 3), np.uint8)
  with pytest.raises(inference.PredictError, match="outside"):
    predictor.predict(image, [[70.0, 5.0, 90.0, 20.0]])
  with pytest.raises(inference.PredictError, match="degenerate"):
    predictor.predict(image, [[10.0, 5.0, 10.0, 20.0]])
  with pytest.raises(inference.PredictError, match="NaN"):
    predictor.predict(image, [[np.nan, 5.0, 10.0, 20.0]])
  with pytest.raises(inference.PredictError, match=r"\(N, 4\)"):
    predictor.predict(image, [[1.0, 2.0, 3.0]])
  with pytest.raises(inference.PredictError, match="uint8"):
    predictor.predict(image.astype(np.float32), [[1.0, 2.0, 30.0, 20.0]])
  with pytest.raises(inference.PredictError, match="fx, fy > 0"):
    predictor.predict(image, [[1.0, 2.0, 30.0, 20.0]], intrinsics=[0.0, 1.0, 2.0, 3.0])
  with pytest.raises(inference.PredictError, match="depth"):
    predictor.predict(image, [[1.0, 2.0, 30.0, 20.0]], pose_solver="umeyama")
  assert predictor.predict(image, np.zeros((0, 4))) == []
  # Boxes reaching past the border are clipped.
  clipped, was = inference.check_boxes([[-5.0, 2.0, 30.0, 50.0], [1, 2, 3, 4]], 40, 60)
  np.testing.assert_array_equal(clipped, [[0.0, 2.0, 30.0, 40.0], [1, 2, 3, 4]])
  np.testing.assert_array_equal(was, [True, False])


def _exact_object(rng):
  """A known pose and an RoI whose NOCS are exact: cells back-projected onto a curved surface."""
  rotation = geometry.axis_angle_to_matrix([0.3, -1.0, 0.2], 0.7)
  translation, size = np.array([0.2, -0.1, 3.0]), np.array([0.9, 0.6, 0.5])
  k = np.array([500.0, 480.0, 160.0, 120.0])
  # 10 px cells whose centres are pixel centres, so the depth map sampled at the
  # pixel containing a cell centre is exact there.
  box = np.array([100.5, 60.5, 240.5, 200.5])
  s = 14
  pixels = geometry.roi_grid_centers(box, s)
  depth_of = lambda uv: 3.0 + 0.2 * np.sin(uv[..., 0] / 20.0) + 0.1 * np.cos(uv[..., 1] / 15.0)
  points = geometry.unproject(pixels.reshape(-1, 2), depth_of(pixels.reshape(-1, 2)), k)
  nocs = geometry.nocs_from_camera(points, rotation, translation, size).reshape(s, s, 3)
  mask = rng.uniform(size=(s, s)) < 0.8
  depth = depth_of(geometry.pixel_centers(240, 320))
  return rotation, translation, size, k, box, nocs, mask, depth


def test_solve_pose_pnp_and_umeyama_recover_an_exact_pose():
  rotation, translation, size, k, box, nocs, mask, depth = _exact_object(
      np.random.default_rng(0))
  learned = {"rotation": np.eye(3), "translation": np.array([0.0, 0.0, 1.0]),
             "size": size, "pose_valid": True}
  pose = inference.solve_pose("learned", nocs, mask, box, learned, k)
  np.testing.assert_array_equal(pose["rotation"], np.eye(3))
  pnp = inference.solve_pose("pnp", nocs, mask, box, learned, k)
  assert pnp["pose_valid"] and pnp["pose_source"] == "pnp"
  np.testing.assert_allclose(pnp["rotation"], rotation, atol=1e-6)
  np.testing.assert_allclose(pnp["translation"], translation, atol=1e-6)
  # Umeyama also corrects a wrong size (the similarity's scale).
  wrong = {**learned, "size": 1.5 * size}
  ume = inference.solve_pose("umeyama", nocs, mask, box, wrong, k, depth=depth)
  assert ume["pose_valid"] and ume["pose_source"] == "umeyama"
  np.testing.assert_allclose(ume["rotation"], rotation, atol=1e-6)
  np.testing.assert_allclose(ume["translation"], translation, atol=1e-6)
  np.testing.assert_allclose(ume["size"], size, atol=1e-6)
  # Too few cells: the solver fails and the learned pose is kept, flagged invalid.
  few = np.zeros_like(mask)
  few[0, :3] = True
  failed = inference.solve_pose("pnp", nocs, few, box, learned, k)
  assert not failed["pose_valid"] and failed["pose_source"] == "learned (pnp failed)"
  np.testing.assert_array_equal(failed["rotation"], np.eye(3))
  failed = inference.solve_pose("umeyama", nocs, mask, box, learned, k, depth=np.zeros_like(depth))
  assert not failed["pose_valid"] and failed["pose_source"] == "learned (umeyama failed)"


def test_check_pose_solver_names_what_is_wrong():
  assert inference.check_pose_solver("learned", None) is None
  depth = inference.check_pose_solver("umeyama", np.ones((2, 3), np.float32), (2, 3))
  assert depth.dtype == np.float64 and depth.shape == (2, 3)
  with pytest.raises(inference.PredictError, match="unknown pose solver 'ransac'"):
    inference.check_pose_solver("ransac", None)
  with pytest.raises(inference.PredictError, match="'umeyama' needs a depth map"):
    inference.check_pose_solver("umeyama", None)
  with pytest.raises(inference.PredictError, match=r"depth map is \(3, 2\), the image is \(2, 3\)"):
    inference.check_pose_solver("pnp", np.ones((3, 2)), (2, 3))


def test_compose_maps_gives_each_pixel_to_the_most_probable_box():
  s = 4
  def box_prediction(box, prob, value):
    return inference.BoxPrediction(
        box2d=np.asarray(box, np.float64), nocs=np.full((s, s, 3), value),
        mask_prob=np.full((s, s), prob), mask=np.full((s, s), prob > 0.5), image_nocs=None,
        image_mask=None, size=np.ones(3), rotation=np.eye(3), translation=np.array([0, 0, 3.0]),
        corners=np.zeros((8, 3)), points=np.zeros((0, 3)), colors=np.zeros((0, 3), np.uint8),
        pose_valid=True, pose_source="learned", score=prob, mask_score=prob, box_score=1.0,
        centroid_2d=np.zeros(2), intrinsics=np.ones(4))
  preds = [box_prediction([0, 0, 6, 6], 0.7, 0.25), box_prediction([4, 4, 10, 8], 0.9, 0.75),
           box_prediction([0, 6, 3, 10], 0.4, 0.5)]  # Below the threshold: no pixels.
  nocs, instances = outputs.compose_maps(preds, 10, 12, mask_threshold=0.5)
  assert instances.dtype == np.uint16 and instances.shape == (10, 12)
  assert set(np.unique(instances)) == {0, 1, 2}
  assert np.all(instances[:4, :6] == 1) and np.all(instances[4:8, 4:10] == 2)  # 2 wins overlap.
  assert np.all(instances[6:, :3] == 0)
  np.testing.assert_allclose(nocs[instances == 1], 0.25)
  np.testing.assert_allclose(nocs[instances == 2], 0.75)


def test_config_file_name_matches_the_training_loop():
  # inference keeps its own copy of the name so `predict --help` loads no JAX.
  from nocsformer_jax import checkpointing  # pylint: disable=g-import-not-at-top
  assert inference.CONFIG_FILE == checkpointing.CONFIG_FILE
