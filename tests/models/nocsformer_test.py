"""NOCSformer end to end at a tiny size; paper-config parameter counts via eval_shape."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.models import localization
from nocsformer_jax.models import nocsformer
from nocsformer_jax.models import registry
from nocsformer_jax.models import trunk
from nocsformer_jax.models import vit


def _l1_norms(grads):
  """{top-level param part: sum of |gradient|}."""
  return {k: float(sum(np.abs(np.asarray(g)).sum() for g in jax.tree.leaves(v)))
          for k, v in grads.items()}


def _loss(out):
  return (jnp.sum(out["mask_logits"] ** 2) + jnp.sum(out["nocs"]) + jnp.sum(out["size"])
          + jnp.sum(out["rotation_allo"]) + jnp.sum(out["centroid_offset"]))


@pytest.fixture(name="tiny", scope="module")
def tiny_fixture(tiny_model_config, tiny_inputs, run_fast):
  """One compiled forward + backward (train=True) serves every test below (CPU time)."""
  model = registry.build_model(tiny_model_config())
  variables = run_fast(lambda rng: registry.init_variables(model, rng, 1, 28, 1),
                       jax.random.key(0))
  inputs = tiny_inputs

  def loss(params, x):
    out = model.apply({"params": params}, **x, train=True, rngs={"dropout": jax.random.key(1)})
    return _loss(out), out

  (_, out), grads = run_fast(jax.value_and_grad(loss, has_aux=True), variables["params"], inputs)
  return model, variables, inputs, out, grads


def test_forward_shapes_and_finiteness(tiny):
  model, _, _, out, _ = tiny
  assert isinstance(model, nocsformer.NOCSformer)
  b, r, s = 2, 3, 8
  want = {
      "mask_logits": (b, r, s, s), "nocs_logits": (b, r, s, s, 3, 5), "nocs": (b, r, s, s, 3),
      "size_logits": (b, r, 3, 7), "log_size": (b, r, 3), "size": (b, r, 3),
      "rotation_6d_allo": (b, r, 6), "rotation_allo": (b, r, 3, 3), "rotation": (b, r, 3, 3),
      "centroid_offset": (b, r, 2), "centroid_2d": (b, r, 2), "depth": (b, r),
      "translation": (b, r, 3), "pose_valid": (b, r),
  }
  assert {k: tuple(v.shape) for k, v in out.items()} == want
  for k, v in out.items():
    if k != "pose_valid":
      assert v.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(v))), k
  # Invalid boxes (incl. NaN coordinates) are never pose-valid.
  assert not bool(out["pose_valid"][1, 1]) and not bool(out["pose_valid"][1, 2])
  assert bool(jnp.all((out["nocs"] >= 0) & (out["nocs"] <= 1)))


def test_pose_decoding_is_consistent(tiny, tiny_model_config):
  _, _, inputs, out, _ = tiny
  boxes, k = np.asarray(inputs["boxes"][0]), np.asarray(inputs["intrinsics"][0])
  center, extent = (boxes[:, :2] + boxes[:, 2:]) / 2, boxes[:, 2:] - boxes[:, :2]
  np.testing.assert_allclose(out["centroid_2d"][0], center + out["centroid_offset"][0] * extent,
                             rtol=1e-5, atol=1e-4)
  ray = np.concatenate([(out["centroid_2d"][0] - k[2:]) / k[:2], np.ones((3, 1))], -1)
  np.testing.assert_allclose(out["rotation"][0],
                             geometry.allocentric_to_egocentric(np.asarray(out["rotation_allo"][0]),
                                                                ray), atol=1e-5)
  np.testing.assert_allclose(out["rotation_allo"][0],
                             geometry.rotation_6d_to_matrix(np.asarray(out["rotation_6d_allo"][0])),
                             atol=1e-5)
  # The translation lies on the centroid ray at the returned depth.
  np.testing.assert_allclose(out["translation"][0], out["depth"][0][:, None] * ray, rtol=1e-5)
  # And it is the closed-form solution for the head's NOCS / mask / size.
  cfg = tiny_model_config().model
  weights = (jax.nn.sigmoid(out["mask_logits"][0]) > cfg.localization.mask_threshold)
  loc = localization.solve_depth(
      out["nocs"][0].reshape(3, -1, 3), weights.reshape(3, -1).astype(jnp.float32),
      geometry.roi_grid_centers(inputs["boxes"][0], 8).reshape(3, -1, 2), out["size"][0],
      out["rotation"][0], out["centroid_2d"][0], jnp.broadcast_to(inputs["intrinsics"][0], (3, 4)),
      inputs["boxes"][0], min_points=cfg.localization.min_points)
  np.testing.assert_allclose(out["depth"][0], loc["depth"], rtol=1e-4)


def test_backbone_gets_zero_gradient_and_heads_do_not(tiny):
  *_, grads = tiny
  norms = _l1_norms(grads)
  assert set(norms) == {"backbone", "dpt", "roi_norm", "image_skip", "image_skip_norm",
                        "nocs_head", "size_head", "pnp_head"}
  assert norms["backbone"] == 0.0
  assert all(norms[k] > 0 for k in ("dpt", "roi_norm", "image_skip", "image_skip_norm", "nocs_head",
                                    "size_head", "pnp_head")), norms
  assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))


def test_heads_do_not_see_the_scale_of_the_neck(tiny, run_fast):
  """The RoI features are layer-normalised: scaling the DPT output layer by 1000
  (what Adam did to the unnormalised neck within a few hundred synthetic steps)
  leaves every head output unchanged, so the scale direction carries no loss."""
  model, variables, inputs, out, _ = tiny
  params = jax.tree.map(lambda x: x, variables["params"])
  last = params["dpt"]["fusion_3"]["projection"]
  params["dpt"]["fusion_3"]["projection"] = jax.tree.map(lambda x: 1000.0 * x, last)
  scaled = run_fast(lambda p, x: model.apply({"params": p}, **x, train=False), params, inputs)
  # `out` is the fixture's forward of the unscaled params (dropout 0: train == eval).
  for key in ("mask_logits", "nocs", "size", "rotation_allo", "centroid_offset"):
    np.testing.assert_allclose(scaled[key], out[key], rtol=1e-3, atol=1e-4, err_msg=key)


def test_paper_config_parameter_counts(get_config):
  """eval_shape of the paper model (B/14 at 896, DPT 512, 10 NOCS blocks): counts per part."""
  config = get_config()
  config.data.nocs_normalization = "diagonal"  # "auto" needs a dataset; the counts do not.
  model = registry.build_model(config)
  spec = registry.model_inputs_spec(1, config.input.image_size, 1)
  shapes = jax.eval_shape(lambda x: model.init(jax.random.key(0), **x, train=False), spec)
  counts = registry.param_counts(shapes["params"])
  print("\nNOCSformer paper-config parameters:")
  for part, n in counts.items():
    print(f"  {part:10s} {n:>12,d}  ({n / 1e6:.2f} M)")
  # Official dinov2_vitb14 has 86,580,480 parameters including the 768-entry
  # `mask_token` (used only for iBOT pretraining, not by this model):
  # 86,579,712 = patch 452,352 + cls 768 + pos 1,052,160 + 12 x 7,089,408 + norm 1,536.
  assert counts["backbone"] == 86_579_712
  assert abs(counts["backbone"] - 86.58e6) / 86.58e6 < 1e-3
  out = jax.eval_shape(lambda v, x: model.apply(v, **x), shapes, spec)
  assert out["nocs_logits"].shape == (1, 1, 56, 56, 3, 50)
  assert out["size_logits"].shape == (1, 1, 3, 96)


def test_bf16_compute_keeps_fp32_params_and_outputs(tiny_model_config):
  cfg = tiny_model_config()
  cfg.model.dtype = "bfloat16"
  model = registry.build_model(cfg)
  spec = registry.model_inputs_spec(2, 28, 3)
  variables = jax.eval_shape(lambda x: model.init(jax.random.key(0), **x), spec)
  assert {p.dtype for p in jax.tree.leaves(variables)} == {jnp.dtype(jnp.float32)}
  out = jax.eval_shape(lambda v, x: model.apply(v, **x), variables, spec)
  assert {k: v.dtype for k, v in out.items() if k != "pose_valid"} == {
      k: jnp.dtype(jnp.float32) for k in out if k != "pose_valid"}
  # The compute itself runs in bf16 (e.g. the DPT convolutions).
  jaxpr = jax.make_jaxpr(lambda v, x: model.apply(v, **x))(variables, spec)
  assert "bf16" in str(jaxpr)


def test_backbone_reads_its_config_keys(tiny_model_config, tiny_inputs):
  """remat runs through the backbone, every LayerScale starts at DINOv2's gamma, and an
  unknown attention_impl is rejected."""
  config = tiny_model_config()
  config.model.remat = True
  model = registry.build_model(config)
  params = model.init(jax.random.key(0), **tiny_inputs, train=False)["params"]
  gammas = [params["backbone"][f"blocks_{i}"][ls]["gamma"] for i in range(2) for ls in ("ls1", "ls2")]
  assert all(np.all(np.asarray(g) == np.float32(vit.LAYER_SCALE_INIT)) for g in gammas)
  config.model.attention_impl = "flash"  # Not an implementation.
  with pytest.raises(ValueError, match="attention implementation"):
    registry.build_model(config).init(jax.random.key(0), **tiny_inputs, train=False)


def test_box_geometry_channels_by_hand():
  """Box (10, 20, 50, 40) with fx = 100, fy = 200, principal point 0, on a 2 x 2 grid:
  cell centres u = 20, 40 and v = 25, 35, so rays u / fx = 0.2, 0.4 and v / fy = 0.125,
  0.175; then log(w / h) = log 2, log(w / fx) = log 0.4, log(h / fy) = log 0.1."""
  boxes = jnp.asarray([[[10.0, 20.0, 50.0, 40.0]]])
  k = jnp.asarray([[100.0, 200.0, 0.0, 0.0]])
  out = np.asarray(trunk.box_geometry_channels(boxes, k, 2))
  assert out.shape == (1, 1, 2, 2, trunk.BOX_GEOMETRY_CHANNELS)
  np.testing.assert_allclose(out[0, 0, :, :, 0], [[0.2, 0.4], [0.2, 0.4]], rtol=1e-6)
  np.testing.assert_allclose(out[0, 0, :, :, 1], [[0.125, 0.125], [0.175, 0.175]], rtol=1e-6)
  for channel, want in zip((2, 3, 4), (np.log(2.0), np.log(0.4), np.log(0.1))):
    np.testing.assert_allclose(out[0, 0, :, :, channel], want, rtol=1e-6)
  # A zero-extent box stays finite (sanitize_boxes only replaces invalid ones).
  flat = trunk.box_geometry_channels(jnp.asarray([[[5.0, 5.0, 5.0, 9.0]]]), k, 2)
  assert bool(jnp.all(jnp.isfinite(flat)))


def test_model_appends_box_geometry_only_when_enabled(tiny_model_config, tiny_inputs, run_fast):
  """Off: the heads read dpt + image-branch channels, and the NOCS / mask outputs do not
  depend on the intrinsics (same pixels, same RoI features). On: 5 more input channels,
  and a different focal length changes those outputs through the geometry channels."""
  config = tiny_model_config()
  width = config.model.dpt.width + 4 * config.model.image_skip.width
  other_focal = dict(tiny_inputs, intrinsics=tiny_inputs["intrinsics"] * jnp.asarray([2.0, 2.0, 1, 1]))
  for enabled, channels in ((False, width), (True, width + trunk.BOX_GEOMETRY_CHANNELS)):
    config.model.box_geometry = enabled
    model = registry.build_model(config)
    params = model.init(jax.random.key(0), **tiny_inputs, train=False)["params"]
    assert params["nocs_head"]["encoder"]["input_proj"]["kernel"].shape[0] == channels
    apply = lambda p, x: model.apply({"params": p}, **x, train=False)  # pylint: disable=cell-var-from-loop
    out, out_other = run_fast(lambda p, a, b: (apply(p, a), apply(p, b)), params, tiny_inputs,
                              other_focal)
    valid = np.asarray(tiny_inputs["box_valid"])
    change = max(float(jnp.max(jnp.abs(out[k][valid] - out_other[k][valid])))
                 for k in ("nocs", "mask_logits"))
    assert bool(jnp.all(jnp.isfinite(out_other["nocs"])))
    if enabled:
      assert change > 1e-4
    else:
      assert change < 1e-6


def test_pose_gradient_switch_stops_only_the_pnp_head(tiny_model_config, tiny_inputs,
                                                      run_fast):
  """`localization.pose_gradient = False`: the same depth, but a loss on it trains none of
  the PnP head, and the size head as before."""
  norms, depths = {}, {}
  variables = None
  for enabled in (True, False):
    cfg = tiny_model_config()
    cfg.model.localization.pose_gradient = enabled
    model = registry.build_model(cfg)
    if variables is None:  # The switch leaves the params alone: both models share them.
      variables = run_fast(lambda rng, m=model: registry.init_variables(m, rng, 1, 28, 1),
                           jax.random.key(0))

    def depth_loss(params, x, m=model):
      out = m.apply({"params": params}, **x, train=False)
      return jnp.sum(jnp.log(out["depth"]) * x["box_valid"]), out["depth"]

    (_, depths[enabled]), grads = run_fast(
        jax.value_and_grad(depth_loss, has_aux=True), variables["params"], tiny_inputs)
    norms[enabled] = _l1_norms(grads)
  np.testing.assert_allclose(depths[True], depths[False], rtol=1e-6)  # (fusion: last bits)
  assert norms[True]["pnp_head"] > 0 and norms[False]["pnp_head"] == 0.0
  # The NOCS head keeps its direct path (the NOCS in the solve); its path through the
  # PnP input is cut, so only its presence is checked.
  assert norms[False]["nocs_head"] > 0
  np.testing.assert_allclose(norms[False]["size_head"], norms[True]["size_head"], rtol=1e-5)
