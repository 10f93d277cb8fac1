"""NOCS / size / PnP heads: shapes, bin decoding (hand-checked), ablation kinds, dtypes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax.models import heads


def test_bin_centers_and_decoding_hand_values():
  np.testing.assert_allclose(heads.bin_centers(4), [0.125, 0.375, 0.625, 0.875], atol=1e-7)
  np.testing.assert_allclose(heads.bin_centers(2, -1.0, 3.0), [0.0, 2.0], atol=1e-7)
  # Two bins on [0, 1] (centres 0.25, 0.75), logits (0, log 3): p = (1/4, 3/4)
  # -> 0.25 / 4 + 0.75 * 3 / 4 = 0.625.
  got = heads.decode_bins(jnp.asarray([0.0, np.log(3.0)]), heads.bin_centers(2))
  np.testing.assert_allclose(got, 0.625, atol=1e-6)
  # Equal logits -> the mean of the centres (0.5); a dominant bin -> its centre.
  np.testing.assert_allclose(heads.decode_bins(jnp.zeros(50), heads.bin_centers(50)), 0.5,
                             atol=1e-6)
  peaked = jnp.zeros(50).at[7].set(100.0)
  np.testing.assert_allclose(heads.decode_bins(peaked, heads.bin_centers(50)), 7.5 / 50,
                             atol=1e-6)


def _features(n=3, s=4, c=6, seed=0):
  return jnp.asarray(np.random.default_rng(seed).normal(size=(n, s, s, c)), jnp.float32)


def _init_apply(head, x):
  variables = head.init(jax.random.key(0), x, False)
  return variables, head.apply(variables, x, False)


@pytest.mark.parametrize("kind", ["transformer", "maskrcnn", "hourglass"])
def test_nocs_head_shapes_and_decoding(kind, run_fast):
  x = _features()
  head = heads.NOCSHead(kind=kind, width=8, num_blocks=1, num_heads=2, num_bins=5)
  variables, out = run_fast(lambda x: _init_apply(head, x), x)
  assert out["mask_logits"].shape == (3, 8, 8)
  assert out["nocs_logits"].shape == (3, 8, 8, 3, 5)
  assert out["nocs"].shape == (3, 8, 8, 3)
  # The decoded value is the softmax-weighted average of the bin centres.
  probs = np.asarray(jax.nn.softmax(out["nocs_logits"], axis=-1))
  want = probs @ (np.arange(5) + 0.5) / 5
  np.testing.assert_allclose(out["nocs"], want, atol=1e-6)
  assert all(v.dtype == jnp.float32 for v in out.values())
  if kind == "transformer":
    params = variables["params"]
    assert params["encoder"]["pos_embed"].shape == (4, 4, 8)
    assert "block_0" in params["encoder"] and "block_1" not in params["encoder"]
    # One final upsampling conv predicting 1 + 3 * bins channels.
    assert params["upsample"]["kernel"].shape == (2, 2, 8, 16)


def test_continuous_regression_ablation(run_fast):
  x = _features()
  head = heads.NOCSHead(kind="transformer", width=8, num_blocks=1, num_heads=2, num_bins=0)
  _, out = run_fast(lambda x: _init_apply(head, x), x)
  assert "nocs_logits" not in out and out["nocs"].shape == (3, 8, 8, 3)
  assert bool(jnp.all((out["nocs"] > 0) & (out["nocs"] < 1)))


def test_dropout_only_in_training(run_fast):
  x = _features()
  head = heads.NOCSHead(width=8, num_blocks=1, num_heads=2, num_bins=3, dropout=0.5)

  def run(x):
    variables = head.init(jax.random.key(0), x, False)
    return (head.apply(variables, x, False)["nocs"], head.apply(variables, x, False)["nocs"],
            head.apply(variables, x, True, rngs={"dropout": jax.random.key(1)})["nocs"])

  a, b, c = run_fast(run, x)
  np.testing.assert_array_equal(a, b)
  assert float(jnp.abs(a - c).max()) > 1e-4


def test_size_head_decodes_log_bins(run_fast):
  x = _features()
  head = heads.SizeHead(width=8, num_blocks=1, num_heads=2, num_bins=6,
                        log_size_range=(-3.0, 3.0))
  variables, out = run_fast(lambda x: _init_apply(head, x), x)
  assert out["size_logits"].shape == (3, 3, 6) and out["size"].shape == (3, 3)
  centers = -3.0 + (np.arange(6) + 0.5) * 1.0  # -2.5 ... 2.5
  probs = np.asarray(jax.nn.softmax(out["size_logits"], -1))
  np.testing.assert_allclose(out["size"], np.exp(probs @ centers), rtol=1e-5)
  assert "pooled_embed" in variables["params"]["encoder"]
  with pytest.raises(ValueError, match="log_size_range"):
    heads.SizeHead(width=8, num_blocks=1, num_heads=2, num_bins=2,
                   log_size_range=(1.0, 1.0)).init(jax.random.key(0), x, False)


def test_normalized_grid_coordinates_hand_values():
  boxes = jnp.asarray([[[0.0, 0.0, 4.0, 4.0]]])
  intrinsics = jnp.asarray([[2.0, 4.0, 1.0, 1.0]])
  got = heads.normalized_grid_coordinates(boxes, intrinsics, 2)  # centres u, v in {1, 3}
  assert got.shape == (1, 1, 2, 2, 2)
  np.testing.assert_allclose(got[0, 0, :, :, 0], [[0.0, 1.0], [0.0, 1.0]])
  np.testing.assert_allclose(got[0, 0, :, :, 1], [[0.0, 0.0], [0.5, 0.5]])


def test_pnp_head_shapes_and_bf16(run_fast):
  x = _features(n=2, s=8, c=6)
  head = heads.PnPHead(width=8, num_convs=3, mlp_dims=(16,), dtype=jnp.bfloat16)
  variables, out = run_fast(lambda x: _init_apply(head, x), x)
  assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(variables))
  assert variables["params"]["conv_2"]["kernel"].shape == (3, 3, 8, 8)
  assert out["rotation_6d_allo"].shape == (2, 6) and out["centroid_offset"].shape == (2, 2)
  assert out["rotation_6d_allo"].dtype == jnp.float32


def test_bad_kind_raises():
  with pytest.raises(ValueError, match="nocs_head.kind"):
    heads.NOCSHead(kind="unet").init(jax.random.key(0), _features(), False)


def test_sincos_position_embedding_hand_values():
  """Row code in the first half, column code in the second, MAE's frequencies."""
  code = np.asarray(heads.sincos_2d_embedding(3, 5, 8))
  assert code.shape == (3, 5, 8)
  omega = np.array([1.0, 1.0 / 100.0])  # 10000^(-k/2), k = 0, 1
  for r in range(3):
    for c in range(5):
      want = np.concatenate([np.sin(r * omega), np.cos(r * omega),
                             np.sin(c * omega), np.cos(c * omega)])
      np.testing.assert_allclose(code[r, c], want, atol=1e-6)
  # Every cell of a 14 x 14 grid gets its own code (what the heads need to start from).
  big = np.asarray(heads.sincos_2d_embedding(14, 14, 64)).reshape(196, 64)
  dist = np.linalg.norm(big[:, None] - big[None], axis=-1) + np.eye(196)
  assert dist.min() > 0.1
  with pytest.raises(ValueError, match="divisible by 4"):
    heads.sincos_2d_embedding(2, 2, 6)


def test_token_encoder_starts_from_the_sincos_code():
  enc = heads.RoiTokenEncoder(width=16, num_blocks=1, num_heads=2)
  params = enc.init(jax.random.key(0), jnp.zeros((1, 4, 4, 8)), False)["params"]
  np.testing.assert_allclose(params["pos_embed"], heads.sincos_2d_embedding(4, 4, 16))


@pytest.mark.parametrize("head_cls", [heads.NOCSHead, heads.SizeHead])
def test_remat_changes_neither_outputs_nor_gradients(head_cls):
  x = _features(n=2, s=4, c=8)
  kw = dict(width=8, num_blocks=2, num_heads=2, num_bins=5)
  plain, remat = head_cls(**kw), head_cls(**kw, remat=True)
  variables = plain.init(jax.random.key(0), x, False)
  # Same parameter tree: nn.remat must not rename the blocks (checkpoints stay compatible).
  assert (jax.tree.map(jnp.shape, remat.init(jax.random.key(0), x, False))
          == jax.tree.map(jnp.shape, variables))

  def loss(module, v):
    out = module.apply(v, x, False)
    return sum(jnp.sum(jnp.sin(o)) for o in jax.tree.leaves(out))

  with jax.default_matmul_precision("highest"):
    want, want_grad = jax.value_and_grad(lambda v: loss(plain, v))(variables)
    got, got_grad = jax.value_and_grad(lambda v: loss(remat, v))(variables)
  np.testing.assert_allclose(got, want, rtol=1e-6)
  for g, w in zip(jax.tree.leaves(got_grad), jax.tree.leaves(want_grad)):
    np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)
