"""convert_dinov2: official .pth / .safetensors and Hugging Face layouts -> one checkpoint format.

Every input layout of the same random weights must give identical flax params; the HF path is
also checked end to end against `transformers.Dinov2Model` at the native 518x518 grid (where no
position interpolation happens). Position-interpolated parity lives in tests/models/vit_test.py.
"""

import json
import math
import os
import subprocess
import sys

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax.models import vit
from nocsformer_jax.tools import convert_dinov2 as conv

# The weights of most tests come from a random transformers.Dinov2Model written with torch
# (the `test` extra); the tests marked so need them, the others neither.
try:
  import safetensors.torch as safetensors_torch
  import torch
  import transformers
except ImportError:
  safetensors_torch = torch = transformers = None
needs_torch = pytest.mark.skipif(
    torch is None, reason="writes its weights with torch and transformers (the test extra)")

HIDDEN, HEADS, LAYERS = 48, 2, 3


def _hf_model(swiglu, seed=0):
  config = transformers.Dinov2Config(hidden_size=HIDDEN, num_hidden_layers=LAYERS,
                                     num_attention_heads=HEADS, image_size=518, patch_size=14,
                                     use_swiglu_ffn=swiglu, attn_implementation="eager")
  torch.manual_seed(seed)
  model = transformers.Dinov2Model(config).eval()
  gen = torch.Generator().manual_seed(seed + 1)
  with torch.no_grad():
    for name, p in model.named_parameters():
      scale = 1.0 / math.sqrt(max(1, int(np.prod(p.shape[1:])))) if p.ndim >= 2 else 0.3
      p.copy_(torch.randn(p.shape, generator=gen) * scale + (1.0 if "norm" in name and
                                                             name.endswith("weight") else 0.0))
  return model


def _official(model):
  """HF (transformers-5 names) -> official facebookresearch/dinov2 state dict."""
  sd = dict(model.state_dict())
  out = {"cls_token": sd["embeddings.cls_token"], "mask_token": sd["embeddings.mask_token"],
         "pos_embed": sd["embeddings.position_embeddings"],
         "patch_embed.proj.weight": sd["embeddings.patch_embeddings.projection.weight"],
         "patch_embed.proj.bias": sd["embeddings.patch_embeddings.projection.bias"],
         "norm.weight": sd["layernorm.weight"], "norm.bias": sd["layernorm.bias"]}
  for i in range(LAYERS):
    h, b = f"encoder.layer.{i}.", f"blocks.{i}."
    for k in ("weight", "bias"):
      out[b + "attn.qkv." + k] = torch.cat([sd[h + f"attention.{p}_proj.{k}"] for p in "qkv"])
      out[b + "attn.proj." + k] = sd[h + "attention.o_proj." + k]
      for n in ("norm1", "norm2"):
        out[b + f"{n}.{k}"] = sd[h + f"{n}.{k}"]
      if model.config.use_swiglu_ffn:
        out[b + "mlp.w12." + k] = torch.cat([sd[h + "mlp.gate_proj." + k], sd[h + "mlp.up_proj." + k]])
        out[b + "mlp.w3." + k] = sd[h + "mlp.down_proj." + k]
      else:
        out[b + "mlp.fc1." + k] = sd[h + "mlp.fc1." + k]
        out[b + "mlp.fc2." + k] = sd[h + "mlp.fc2." + k]
    out[b + "ls1.gamma"] = sd[h + "layer_scale1.lambda1"]
    out[b + "ls2.gamma"] = sd[h + "layer_scale2.lambda1"]
  return {k: v.contiguous() for k, v in out.items()}


def _flat(path):
  return flax.traverse_util.flatten_dict(vit.load_dinov2_params(path), sep="/")


def _assert_same_params(a, b):
  fa, fb = _flat(a), _flat(b)
  assert sorted(fa) == sorted(fb)
  for k in fa:
    np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


@needs_torch
@pytest.mark.parametrize("swiglu", [False, True])
def test_all_layouts_give_identical_params(tmp_path, swiglu):
  model = _hf_model(swiglu)
  official = _official(model)
  torch.save(official, tmp_path / "official.pth")
  safetensors_torch.save_file(official, tmp_path / "official.safetensors")
  # Training checkpoints with block_chunks: blocks.{chunk}.{i}.; wrapped like a teacher state.
  chunked = {(k.replace("blocks.", f"blocks.{int(k.split('.')[1]) // 2}.", 1)
              if k.startswith("blocks.") else k): v for k, v in official.items()}
  torch.save({"teacher": {"backbone." + k: v for k, v in chunked.items()}}, tmp_path / "chunked.pth")
  # transformers-5 in-memory names (q_proj, o_proj, gate_proj...), "dinov2." prefixed.
  safetensors_torch.save_file({"dinov2." + k: v.contiguous() for k, v in model.state_dict().items()},
                              tmp_path / "hf_v5.safetensors")
  # save_pretrained writes the legacy hub names (attention.attention.query, mlp.weights_in).
  model.save_pretrained(tmp_path / "hf_hub")
  hub_keys = set(safetensors_torch.load_file(tmp_path / "hf_hub" / "model.safetensors"))
  assert "encoder.layer.0.attention.attention.query.weight" in hub_keys

  ref = tmp_path / "out_official_pth"
  config = conv.convert_dinov2(tmp_path / "official.pth", ref, num_heads=HEADS)
  assert config["variant"] == "custom"
  assert config["ffn_layer"] == ("swiglu" if swiglu else "mlp")
  assert config["mlp_dim"] == (vit.swiglu_hidden_dim(HIDDEN) if swiglu else 4 * HIDDEN)
  for name in ("official.safetensors", "chunked.pth", "hf_v5.safetensors", "hf_hub/model.safetensors"):
    out = tmp_path / ("out_" + name.replace("/", "_"))
    got = conv.convert_dinov2(tmp_path / name, out, num_heads=HEADS)
    assert got == dict(config, source=name.split("/")[-1])
    _assert_same_params(ref, out)
  flat = _flat(ref)
  np.testing.assert_array_equal(  # torch (C_out, C_in, kh, kw) -> flax (kh, kw, C_in, C_out).
      flat["patch_embed/kernel"], official["patch_embed.proj.weight"].numpy().transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(flat["blocks_1/attn/qkv/kernel"],
                                official["blocks.1.attn.qkv.weight"].numpy().T)


@needs_torch
def test_hf_safetensors_end_to_end(tmp_path):
  model = _hf_model(swiglu=False, seed=5)
  model.save_pretrained(tmp_path / "hf")
  # The save_pretrained folder itself (its model.safetensors).
  conv.convert_dinov2(tmp_path / "hf", tmp_path / "out", num_heads=HEADS)
  module, variables = vit.load_dinov2(tmp_path / "out", tap_blocks=(1, 2, 3))
  images = np.random.default_rng(0).normal(size=(1, 518, 518, 3)).astype(np.float32)
  with torch.no_grad():
    ref = model(pixel_values=torch.from_numpy(images.transpose(0, 3, 1, 2)),
                output_hidden_states=True)
  with jax.default_matmul_precision("highest"):
    out = jax.jit(module.apply)(variables, jnp.asarray(images))
  np.testing.assert_allclose(np.asarray(out["cls_token"]), ref.last_hidden_state[:, 0].numpy(),
                             atol=1e-4, rtol=1e-4)
  # The taps are the blocks' raw outputs (hidden_states[k]: after block k, before the norm).
  np.testing.assert_allclose(np.asarray(out["taps"][2]).reshape(1, -1, HIDDEN),
                             ref.hidden_states[3][:, 1:].numpy(), atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("variant", sorted(vit.VIT_VARIANTS))
def test_infers_official_variants_from_shapes(variant):
  arch = vit.VIT_VARIANTS[variant]
  d, hidden = arch["embed_dim"], arch["mlp_dim"]
  shapes = {"cls_token": (1, 1, d), "pos_embed": (1, 1370, d), "mask_token": (1, d),
            "patch_embed.proj.weight": (d, 3, 14, 14), "norm.weight": (d,)}
  for i in range(arch["depth"]):
    if arch["ffn_layer"] == "swiglu":
      shapes[f"blocks.{i}.mlp.w12.weight"] = (2 * hidden, d)
    else:
      shapes[f"blocks.{i}.mlp.fc1.weight"] = (hidden, d)
  state = {k: np.broadcast_to(np.float32(0), s) for k, s in shapes.items()}  # No memory.
  name, got = conv.infer_arch(state)
  assert name == variant and got == dict(arch, native_grid=37)


@needs_torch
@pytest.mark.slow
def test_cli(tmp_path):
  model = _hf_model(swiglu=False, seed=2)
  torch.save(_official(model), tmp_path / "w.pth")
  result = subprocess.run(
      [sys.executable, "-m", "nocsformer_jax.tools.convert_dinov2", f"--input={tmp_path / 'w.pth'}",
       f"--output={tmp_path / 'out'}", f"--num_heads={HEADS}"],
      capture_output=True, text=True, timeout=120, env=dict(os.environ, JAX_PLATFORMS="cpu"))
  assert result.returncode == 0, result.stderr[-2000:]
  config = json.loads((tmp_path / "out" / "config.json").read_text())
  assert config["format"] == vit.CHECKPOINT_FORMAT and config["depth"] == LAYERS
  bad = subprocess.run(
      [sys.executable, "-m", "nocsformer_jax.tools.convert_dinov2", f"--input={tmp_path / 'w.pth'}",
       f"--output={tmp_path / 'out2'}", "--variant=vitb14"],
      capture_output=True, text=True, timeout=120, env=dict(os.environ, JAX_PLATFORMS="cpu"))
  assert bad.returncode == 1 and "convert_dinov2: error:" in bad.stderr, bad.stderr[-2000:]
  assert "--variant=vitb14" in bad.stderr and "Traceback" not in bad.stderr


@needs_torch
def test_errors(tmp_path):
  official = _official(_hf_model(swiglu=False, seed=1))
  torch.save(official, tmp_path / "w.pth")
  with pytest.raises(conv.ConversionError, match="w.pth.*--variant=vits14"):
    conv.convert_dinov2(tmp_path / "w.pth", tmp_path / "o", variant="vits14")
  torch.save(dict(official, **{"head.weight": torch.zeros(3)}), tmp_path / "extra.pth")
  with pytest.raises(conv.ConversionError, match="extra.pth: unexpected keys.*head.weight"):
    conv.convert_dinov2(tmp_path / "extra.pth", tmp_path / "o")
  torch.save(dict(official, register_tokens=torch.zeros(1, 4, HIDDEN)), tmp_path / "reg.pth")
  with pytest.raises(conv.ConversionError, match="register tokens"):
    conv.convert_dinov2(tmp_path / "reg.pth", tmp_path / "o")
  missing = {k: v for k, v in official.items() if k != "blocks.1.ls2.gamma"}
  torch.save(missing, tmp_path / "missing.pth")
  with pytest.raises(conv.ConversionError, match="missing 'blocks.1.ls2.gamma'"):
    conv.convert_dinov2(tmp_path / "missing.pth", tmp_path / "o")
  data = (tmp_path / "w.pth").read_bytes()
  (tmp_path / "cut.pth").write_bytes(data[:len(data) // 2])  # A download cut short.
  with pytest.raises(conv.ConversionError, match="cut.pth: not a readable PyTorch checkpoint"):
    conv.convert_dinov2(tmp_path / "cut.pth", tmp_path / "o")
  conv.convert_dinov2(tmp_path / "w.pth", tmp_path / "good", num_heads=HEADS)
  with pytest.raises(ValueError, match="architecture fields"):
    vit.load_dinov2(tmp_path / "good", depth=12)
  config = json.loads((tmp_path / "good" / "config.json").read_text())
  (tmp_path / "good" / "config.json").write_text(json.dumps(dict(config, depth=4)))
  with pytest.raises(ValueError, match="params.npz: params do not match"):
    vit.load_dinov2_params(tmp_path / "good")


def test_errors_that_need_no_torch(tmp_path, monkeypatch):
  (tmp_path / "w.ckpt").write_bytes(b"")
  with pytest.raises(conv.ConversionError, match="unknown checkpoint type"):
    conv.convert_dinov2(tmp_path / "w.ckpt", tmp_path / "o")
  with pytest.raises(conv.ConversionError, match="no such file"):
    conv.convert_dinov2(tmp_path / "absent.pth", tmp_path / "o")
  (tmp_path / "empty_dir").mkdir()
  with pytest.raises(conv.ConversionError, match="empty_dir: a folder without model.safetensors"):
    conv.convert_dinov2(tmp_path / "empty_dir", tmp_path / "o")
  (tmp_path / "w.pth").write_bytes(b"PK")
  monkeypatch.setitem(sys.modules, "torch", None)  # import torch -> ImportError.
  with pytest.raises(conv.ConversionError, match="w.pth: reading .pth checkpoints needs PyTorch"):
    conv.read_state_dict(tmp_path / "w.pth")
  monkeypatch.undo()
  with pytest.raises(FileNotFoundError, match="config.json: not found"):
    vit.load_dinov2(tmp_path / "nowhere")
  pytest.importorskip("safetensors.numpy")
  (tmp_path / "cut.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{")
  with pytest.raises(conv.ConversionError, match="cut.safetensors: not a readable .safetensors"):
    conv.convert_dinov2(tmp_path / "cut.safetensors", tmp_path / "o")


def _official_numpy(rng):
  """Random weights of the tiny model in the official key layout, as NumPy arrays."""
  d, hidden = HIDDEN, 4 * HIDDEN
  shapes = {"cls_token": (1, 1, d), "mask_token": (1, d), "pos_embed": (1, 1 + 37 * 37, d),
            "patch_embed.proj.weight": (d, 3, 14, 14), "patch_embed.proj.bias": (d,),
            "norm.weight": (d,), "norm.bias": (d,)}
  for i in range(LAYERS):
    b = f"blocks.{i}."
    shapes.update({b + "norm1.weight": (d,), b + "norm1.bias": (d,),
                   b + "attn.qkv.weight": (3 * d, d), b + "attn.qkv.bias": (3 * d,),
                   b + "attn.proj.weight": (d, d), b + "attn.proj.bias": (d,),
                   b + "ls1.gamma": (d,), b + "norm2.weight": (d,), b + "norm2.bias": (d,),
                   b + "mlp.fc1.weight": (hidden, d), b + "mlp.fc1.bias": (hidden,),
                   b + "mlp.fc2.weight": (d, hidden), b + "mlp.fc2.bias": (d,),
                   b + "ls2.gamma": (d,)})
  return {k: rng.normal(size=s).astype(np.float32) for k, s in shapes.items()}


def test_official_safetensors_converts_without_torch(tmp_path, monkeypatch):
  safetensors_numpy = pytest.importorskip("safetensors.numpy")
  official = _official_numpy(np.random.default_rng(0))
  safetensors_numpy.save_file(official, str(tmp_path / "official.safetensors"))
  monkeypatch.setitem(sys.modules, "torch", None)  # The .safetensors path never imports torch.
  config = conv.convert_dinov2(tmp_path / "official.safetensors", tmp_path / "out",
                               num_heads=HEADS)
  assert (config["variant"], config["depth"], config["num_heads"]) == ("custom", LAYERS, HEADS)
  flat = _flat(tmp_path / "out")
  # torch (C_out, C_in, kh, kw) -> flax (kh, kw, C_in, C_out); Linear (out, in) -> (in, out).
  np.testing.assert_array_equal(flat["patch_embed/kernel"],
                                official["patch_embed.proj.weight"].transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(flat["blocks_2/mlp/fc2/kernel"],
                                official["blocks.2.mlp.fc2.weight"].T)
  np.testing.assert_array_equal(flat["blocks_1/ls2/gamma"], official["blocks.1.ls2.gamma"])
  assert "mask_token" not in flat  # Unused by the feature extractor.
