"""Tests of nocsformer_jax.optim: path rule, schedule, frozen params, update math."""

import functools
import pathlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import omninocs
from nocsformer_jax import optim
from nocsformer_jax import train_state
from nocsformer_jax.models import registry

_ROOT = pathlib.Path(__file__).resolve().parents[1]


def _get_config():
  return omninocs.get_config()


class _Backbone(nn.Module):

  @nn.compact
  def __call__(self, x):
    x = nn.Dense(8, name="patch_embed")(x)
    x = x + self.param("pos_embed", nn.initializers.normal(0.02), (1, 8))
    return nn.LayerNorm(name="norm")(x)


class _Tiny(nn.Module):
  """Conv / ConvTranspose / Dense / attention / norm / embedding + a 'backbone'."""

  @nn.compact
  def __call__(self, image, tokens):
    f = _Backbone(name="backbone")(image.reshape(image.shape[0], -1)[:, :4])
    y = nn.Conv(4, (3, 3), name="Conv_0")(image)
    y = nn.ConvTranspose(4, (2, 2), strides=(2, 2), name="ConvTranspose_0")(y)
    y = nn.Conv(4, (1, 1), name="projection")(y)  # A 1x1 conv with a neutral name.
    y = nn.BatchNorm(use_running_average=True, name="bn")(y)
    e = nn.Embed(10, 4, name="category_embed")(tokens)
    a = nn.MultiHeadDotProductAttention(num_heads=2, name="attn")(e)
    h = nn.Dense(6, name="Dense_0")(jnp.concatenate([y.mean((1, 2)), a.mean(1), f], -1))
    h = nn.DenseGeneral((2, 3), name="mlp")(h)
    return h


@functools.lru_cache(maxsize=None)
def _tiny_params():
  variables = jax.jit(_Tiny().init)(jax.random.PRNGKey(0), jnp.ones((2, 4, 4, 3)),
                           jnp.zeros((2, 5), jnp.int32))
  return variables["params"]


def test_weight_decay_path_rule_on_flax_tree():
  params = _tiny_params()
  labels = {optim.path_to_str(p): l for p, l in
            jax.tree_util.tree_flatten_with_path(optim.param_labels(params))[0]}
  expected = {
      "Conv_0/kernel": optim.CONV, "Conv_0/bias": optim.NO_DECAY,
      "ConvTranspose_0/kernel": optim.CONV, "ConvTranspose_0/bias": optim.NO_DECAY,
      "projection/kernel": optim.CONV,
      "Dense_0/kernel": optim.DENSE, "Dense_0/bias": optim.NO_DECAY,
      "mlp/kernel": optim.DENSE, "mlp/bias": optim.NO_DECAY,
      "attn/query/kernel": optim.DENSE, "attn/key/kernel": optim.DENSE,
      "attn/value/kernel": optim.DENSE, "attn/out/kernel": optim.DENSE,
      "attn/query/bias": optim.NO_DECAY,
      "bn/scale": optim.NO_DECAY, "bn/bias": optim.NO_DECAY,
      "category_embed/embedding": optim.NO_DECAY,
      "backbone/patch_embed/kernel": optim.FROZEN, "backbone/pos_embed": optim.FROZEN,
      "backbone/norm/scale": optim.FROZEN,
  }
  for path, label in expected.items():
    assert labels[path] == label, path
  # Convolutions are recognised by rank whatever their module is called (the NOCS
  # head's final ConvTranspose is 'nocs_head/upsample'; DPT 1x1 convs 'projection'),
  # rank-3 kernels are convs only under a "conv" module (1D conv) and dense otherwise
  # (attention DenseGeneral); the frozen regex can be disabled.
  assert optim.weight_decay_kind("nocs_head/upsample/kernel", 4) == optim.CONV
  assert optim.weight_decay_kind("dpt/fusion_0/projection/kernel", 4) == optim.CONV
  assert optim.weight_decay_kind("head/logits/kernel", 2) == optim.DENSE
  assert optim.weight_decay_kind("enc/conv1d/kernel", 3) == optim.CONV
  assert optim.weight_decay_kind("enc/attn/qkv/kernel", 3) == optim.DENSE
  assert optim.weight_decay_kind("head/logits/bias", 1) == optim.NO_DECAY
  assert optim.param_labels({"backbone": {"kernel": jnp.ones((2, 2))}}, None) == {
      "backbone": {"kernel": optim.DENSE}}


def test_warmup_schedule_values():
  config = _get_config()  # Paper: 1e-4, warmup 1000, then constant.
  lr = optim.learning_rate_schedule(config)
  np.testing.assert_allclose(lr(0), 1e-7, rtol=1e-6)
  np.testing.assert_allclose(lr(499), 5e-5, rtol=1e-6)
  np.testing.assert_allclose(lr(999), 1e-4, rtol=1e-6)
  np.testing.assert_allclose(lr(1000), 1e-4, rtol=1e-6)
  np.testing.assert_allclose(lr(199_999), 1e-4, rtol=1e-6)
  config.optim.warmup_steps = 0
  np.testing.assert_allclose(optim.learning_rate_schedule(config)(0), 1e-4, rtol=1e-6)


@pytest.mark.parametrize("decay", ["cosine", "linear"])
def test_decay_after_warmup(decay):
  config = _get_config()
  config.total_steps, config.optim.warmup_steps = 110, 10
  config.optim.learning_rate = 1e-3
  config.optim.decay = decay
  lr = optim.learning_rate_schedule(config)
  np.testing.assert_allclose(lr(4), 5e-4, rtol=1e-6)  # Warmup untouched: 1e-3 * 5 / 10.
  np.testing.assert_allclose(lr(10), 1e-3, rtol=1e-6)  # t = 0.
  # t = 0.5 at step 60: cosine (1 + cos(pi / 2)) / 2 = 0.5; linear 1 - 0.5.
  np.testing.assert_allclose(lr(60), 5e-4, rtol=1e-5)
  # t = 0.25 at step 35: cosine (1 + cos(pi / 4)) / 2; linear 1 - 1 / 4.
  quarter = (1 + np.sqrt(0.5)) / 2 if decay == "cosine" else 0.75
  np.testing.assert_allclose(lr(35), 1e-3 * quarter, rtol=1e-5)
  assert lr(109) > 0  # The last step (t = 0.99) still moves.
  assert float(lr(500)) == pytest.approx(0.0, abs=1e-12)  # Past the end: 0.
  values = [float(lr(s)) for s in range(10, 110)]
  assert all(a >= b for a, b in zip(values, values[1:]))


def test_unknown_decay_is_an_error():
  config = _get_config()
  config.optim.decay = "exponential"
  with pytest.raises(ValueError, match="exponential"):
    optim.learning_rate_schedule(config)


def test_frozen_backbone_has_no_state_and_no_update():
  params = _tiny_params()
  tx, _ = optim.make_optimizer(_get_config())
  state = train_state.initial_state(params, tx, jax.random.PRNGKey(0))
  counts = registry.param_counts(params)
  n_backbone = counts["backbone"]
  n_trainable = counts["total"] - n_backbone
  assert n_backbone > 0
  # Adam mu + nu for trainable params, plus two scalar step counters.
  assert optim.opt_state_size(state.opt_state) == 2 * n_trainable + 2
  grads = jax.tree.map(jnp.ones_like, params)
  new = jax.jit(functools.partial(train_state.apply_gradients, tx=tx))(state, grads)
  for a, b in zip(jax.tree.leaves(params["backbone"]), jax.tree.leaves(new.params["backbone"])):
    np.testing.assert_array_equal(a, b)
  assert not np.allclose(params["Dense_0"]["kernel"], new.params["Dense_0"]["kernel"])
  assert int(new.step) == 1


def _reference_two_steps(params, g1, g2, lr, clip, wd_conv, wd_dense):
  """NumPy Adam + clipping over the trainable params + per-kind decoupled decay."""
  names = sorted(params)
  trainable = [n for n in names if not n.startswith("backbone")]
  p = {n: np.asarray(params[n], np.float64) for n in names}
  m = {n: np.zeros_like(p[n]) for n in trainable}
  v = {n: np.zeros_like(p[n]) for n in trainable}
  rate = {"Conv_0/kernel": wd_conv, "Dense_0/kernel": wd_dense, "Dense_0/bias": 0.0}
  for t, g in ((1, g1), (2, g2)):
    norm = np.sqrt(sum(np.sum(np.square(g[n])) for n in trainable))
    scale = min(1.0, clip / norm)
    for n in trainable:
      gn = np.asarray(g[n], np.float64) * scale
      m[n] = 0.9 * m[n] + 0.1 * gn
      v[n] = 0.999 * v[n] + 0.001 * gn ** 2
      mhat, vhat = m[n] / (1 - 0.9 ** t), v[n] / (1 - 0.999 ** t)
      p[n] = p[n] - lr(t - 1) * (mhat / (np.sqrt(vhat) + 1e-8) + rate[n] * p[n])
  return p


def test_update_matches_reference_adamw_with_clipping():
  config = _get_config()
  config.optim.learning_rate = 0.1
  config.optim.warmup_steps = 2  # lr(0) = .05, lr(1) = .1.
  config.optim.conv_weight_decay = 0.3
  config.optim.dense_weight_decay = 0.7
  config.optim.grad_clip_norm = 1.0
  rng = np.random.default_rng(0)
  names = {"Conv_0/kernel": (3, 3, 2, 2), "Dense_0/kernel": (4, 3), "Dense_0/bias": (3,),
           "backbone/kernel": (5, 5)}
  flat = {n: rng.normal(size=s).astype(np.float32) for n, s in names.items()}
  g1 = {n: 10 * rng.normal(size=s).astype(np.float32) for n, s in names.items()}  # Clipped.
  g2 = {n: 0.01 * rng.normal(size=s).astype(np.float32) for n, s in names.items()}
  g1["backbone/kernel"] *= 1e6  # Frozen grads must not enter the clipping norm.

  def tree(d):
    out = {}
    for n, x in d.items():
      node = out
      *parents, leaf = n.split("/")
      for k in parents:
        node = node.setdefault(k, {})
      node[leaf] = jnp.asarray(x)
    return out

  tx, lr = optim.make_optimizer(config)
  state = train_state.initial_state(tree(flat), tx, jax.random.PRNGKey(0))
  state = train_state.apply_gradients(state, tree(g1), tx)
  state = train_state.apply_gradients(state, tree(g2), tx)
  want = _reference_two_steps(flat, g1, g2, lambda s: float(lr(s)), 1.0, 0.3, 0.7)
  got = {optim.path_to_str(p): x for p, x in
         jax.tree_util.tree_flatten_with_path(state.params)[0]}
  for n in names:
    np.testing.assert_allclose(got[n], want[n], rtol=2e-5, atol=1e-6, err_msg=n)
  np.testing.assert_array_equal(got["backbone/kernel"], flat["backbone/kernel"])


def test_update_requires_params():
  tx, _ = optim.make_optimizer(_get_config())
  params = {"Dense_0": {"kernel": jnp.ones((2, 2))}}
  with pytest.raises(ValueError, match="needs params"):
    tx.update(params, tx.init(params))


def test_weight_decay_is_decoupled_from_adam():
  # One step from zero loss gradient on a dense kernel p (rate 0.5, lr 0.1, no warmup):
  # p - lr * rate * p. (An L2 term through Adam would move every entry by lr: p - lr sign(p).)
  config = _get_config()
  config.optim.learning_rate, config.optim.warmup_steps = 0.1, 0
  config.optim.dense_weight_decay = 0.5
  p = jnp.asarray([[2.0, -0.5], [0.25, -4.0]])
  params = {"Dense_0": {"kernel": p}}
  zero = {"Dense_0": {"kernel": jnp.zeros_like(p)}}
  tx, _ = optim.make_optimizer(config)
  updates, _ = tx.update(zero, tx.init(params), params)
  np.testing.assert_allclose(np.asarray(p + updates["Dense_0"]["kernel"]), p - 0.1 * 0.5 * p,
                             rtol=1e-6)


def test_a_trainable_backbone_is_updated():
  config = _get_config()
  config.model.backbone.frozen = False
  params = _tiny_params()
  tx, _ = optim.make_optimizer(config)
  state = train_state.initial_state(params, tx, jax.random.PRNGKey(0))
  assert optim.opt_state_size(state.opt_state) == 2 * registry.param_counts(params)["total"] + 2
  grads = jax.tree.map(jnp.ones_like, params)
  new = train_state.apply_gradients(state, grads, tx)
  assert not np.allclose(params["backbone"]["patch_embed"]["kernel"],
                         new.params["backbone"]["patch_embed"]["kernel"])
