r"""Converts DINOv2 weights to the nocsformer_jax checkpoint directory read by `models.vit`.

  python -m nocsformer_jax.tools.convert_dinov2 --input=dinov2_vitb14_pretrain.pth \
      --output=/path/dinov2_vitb14 [--variant=vitb14]

Inputs (a file, or a Hugging Face `save_pretrained` folder holding `model.safetensors` or
`pytorch_model.bin`):
  * official `dinov2_vit{s,b,l,g}14_pretrain.pth` (facebookresearch/dinov2 key layout:
    `blocks.{i}.attn.qkv.weight`, `blocks.{i}.ls1.gamma`, `blocks.{i}.mlp.w12.weight`, ...; also
    the chunked `blocks.{chunk}.{i}.` layout). Read with `torch.load(weights_only=True)`; torch is
    needed only for .pth files.
  * `.safetensors` in the official layout or the Hugging Face `Dinov2Model` layout (hub files:
    `encoder.layer.{i}.attention.attention.query.weight`, `mlp.weights_in`; transformers 5
    `save_pretrained`: `attention.q_proj`, `mlp.gate_proj`/`up_proj`/`down_proj`), optionally
    prefixed by `dinov2.`. No torch needed.

Output: `DIR/config.json` (format, version, variant, architecture, source) and `DIR/params.npz`
(flax params, flat "blocks_0/attn/qkv/kernel" keys, float32) — see `models.vit.load_dinov2`.
The variant is inferred from the tensor shapes when `--variant` is omitted; models that match no
official variant are written as variant "custom" (heads = `--num_heads`, default embed_dim // 64,
which holds for all official variants).
"""

import pathlib
import re
import sys
import types
from typing import Optional

from absl import flags
import numpy as np

from nocsformer_jax import cli
from nocsformer_jax.models import vit

# Official keys that the feature extractor does not use.
_IGNORED_KEYS = ("mask_token",)


class ConversionError(ValueError):
  """A checkpoint that cannot be converted; the message names the file."""


# --------------------------------------------------------------------------------------------
# Reading.


# Weight files of a Hugging Face `save_pretrained` folder, in the order they are looked for.
_HF_WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")


def read_state_dict(path) -> dict:
  """{name: float NumPy array} from a .pth / .pt / .bin or .safetensors file, or from a Hugging
  Face `save_pretrained` folder (its `model.safetensors` or `pytorch_model.bin`)."""
  path = pathlib.Path(path)
  if path.is_dir():
    found = [path / name for name in _HF_WEIGHT_FILES if (path / name).is_file()]
    if not found:
      raise ConversionError(f"{path}: a folder without {' or '.join(_HF_WEIGHT_FILES)} "
                            "(sharded checkpoints are not supported: pass one file).")
    path = found[0]
  if not path.is_file():
    raise ConversionError(f"{path}: no such file.")
  suffix = path.suffix.lower()
  if suffix == ".safetensors":
    from safetensors.numpy import load_file  # pylint: disable=g-import-not-at-top
    try:
      tensors = load_file(str(path))
    except Exception as e:  # pylint: disable=broad-except  # SafetensorError is not exported.
      raise ConversionError(f"{path}: not a readable .safetensors file ({e}).") from None
  elif suffix in (".pth", ".pt", ".bin"):
    try:
      import torch  # pylint: disable=g-import-not-at-top
    except ImportError as e:
      raise ConversionError(f"{path}: reading .pth checkpoints needs PyTorch (pip install torch); "
                            "or convert a .safetensors file instead.") from e
    try:
      state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # pylint: disable=broad-except  # Truncated zip, pickle, OSError ...
      raise ConversionError(f"{path}: not a readable PyTorch checkpoint ({e}).") from None
    for wrapper in ("teacher", "model", "state_dict"):  # Training checkpoints wrap the weights.
      if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
        state = state[wrapper]
    if not isinstance(state, dict):
      raise ConversionError(f"{path}: expected a state dict, got {type(state).__name__}.")
    tensors = {}
    for k, v in state.items():
      if not isinstance(v, torch.Tensor):
        raise ConversionError(f"{path}: entry {k!r} is a {type(v).__name__}, not a tensor.")
      tensors[k] = v.detach().to(torch.float32).numpy()
  else:
    raise ConversionError(f"{path}: unknown checkpoint type {suffix!r} (expected .pth or .safetensors).")
  return {k: np.asarray(v, dtype=np.float32) for k, v in tensors.items()}


def _strip_prefixes(state: dict) -> dict:
  for prefix in ("module.", "backbone.", "dinov2.", "model."):
    if state and all(k.startswith(prefix) for k in state):
      state = {k[len(prefix):]: v for k, v in state.items()}
  return state


def hf_to_official(state: dict, source: str = "<state>") -> dict:
  """Renames a Hugging Face Dinov2Model state dict (legacy or transformers-5 names) to official keys."""
  out = {}
  pending = {}  # layer -> {q,k,v,gate,up: {weight,bias}}
  simple = {
      "embeddings.cls_token": "cls_token",
      "embeddings.mask_token": "mask_token",
      "embeddings.position_embeddings": "pos_embed",
      "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
      "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
      "layernorm.weight": "norm.weight",
      "layernorm.bias": "norm.bias",
  }
  layer_rules = [
      (r"norm1\.(weight|bias)", "norm1.{}"),
      (r"norm2\.(weight|bias)", "norm2.{}"),
      (r"layer_scale1\.lambda1", "ls1.gamma"),
      (r"layer_scale2\.lambda1", "ls2.gamma"),
      (r"attention\.output\.dense\.(weight|bias)", "attn.proj.{}"),
      (r"attention\.o_proj\.(weight|bias)", "attn.proj.{}"),
      (r"mlp\.fc1\.(weight|bias)", "mlp.fc1.{}"),
      (r"mlp\.fc2\.(weight|bias)", "mlp.fc2.{}"),
      (r"mlp\.weights_in\.(weight|bias)", "mlp.w12.{}"),
      (r"mlp\.weights_out\.(weight|bias)", "mlp.w3.{}"),
      (r"mlp\.down_proj\.(weight|bias)", "mlp.w3.{}"),
  ]
  split_rules = [
      (r"attention\.attention\.(query|key|value)\.(weight|bias)", "qkv"),
      (r"attention\.(q|k|v)_proj\.(weight|bias)", "qkv"),
      (r"mlp\.(gate|up)_proj\.(weight|bias)", "w12"),
  ]
  part_index = {"query": 0, "key": 1, "value": 2, "q": 0, "k": 1, "v": 2, "gate": 0, "up": 1}
  for key, value in state.items():
    if key in simple:
      out[simple[key]] = value
      continue
    m = re.fullmatch(r"encoder\.layer\.(\d+)\.(.+)", key)
    if not m:
      raise ConversionError(f"{source}: unexpected Hugging Face key {key!r}.")
    layer, rest = int(m.group(1)), m.group(2)
    for pattern, target in layer_rules:
      mm = re.fullmatch(pattern, rest)
      if mm:
        out[f"blocks.{layer}." + target.format(*mm.groups())] = value
        break
    else:
      for pattern, target in split_rules:
        mm = re.fullmatch(pattern, rest)
        if mm:
          pending.setdefault((layer, target, mm.group(2)), {})[part_index[mm.group(1)]] = value
          break
      else:
        raise ConversionError(f"{source}: unexpected Hugging Face key {key!r}.")
  for (layer, target, kind), parts in pending.items():
    n = 3 if target == "qkv" else 2
    if sorted(parts) != list(range(n)):
      raise ConversionError(f"{source}: layer {layer} has an incomplete {target} {kind} split.")
    prefix = "attn.qkv" if target == "qkv" else "mlp.w12"
    # Official fused order: [q; k; v] rows, and w12 = [gate (silu branch); up].
    out[f"blocks.{layer}.{prefix}.{kind}"] = np.concatenate([parts[i] for i in range(n)], axis=0)
  return out


def to_official(state: dict, source: str = "<state>") -> dict:
  """Official-layout state dict from an official, chunked-official or Hugging Face one."""
  state = _strip_prefixes(dict(state))
  if any(k.startswith(("embeddings.", "encoder.layer.")) for k in state):
    return hf_to_official(state, source)
  out = {}
  for key, value in state.items():
    m = re.fullmatch(r"blocks\.(\d+)\.(\d+)\.(.+)", key)  # block_chunks > 0: blocks.{c}.{i}.
    out[f"blocks.{m.group(2)}.{m.group(3)}" if m else key] = value
  return out


# --------------------------------------------------------------------------------------------
# Official layout -> flax params.


def infer_arch(state: dict, source: str = "<state>", num_heads: Optional[int] = None) -> tuple[str, dict]:
  """(variant, architecture dict) from official-layout tensor shapes."""
  if any(k.startswith("register_tokens") for k in state):
    raise ConversionError(f"{source}: DINOv2 with register tokens (reg4) is not supported.")
  for required in ("cls_token", "pos_embed", "patch_embed.proj.weight", "norm.weight"):
    if required not in state:
      raise ConversionError(f"{source}: missing {required!r}; not a DINOv2 ViT checkpoint "
                            f"(first keys: {sorted(state)[:5]}).")
  patch = state["patch_embed.proj.weight"].shape
  if tuple(patch[1:]) != (3, vit.PATCH_SIZE, vit.PATCH_SIZE):
    raise ConversionError(f"{source}: patch_embed.proj.weight has shape {patch}; expected "
                          f"(C, 3, {vit.PATCH_SIZE}, {vit.PATCH_SIZE}).")
  embed_dim = int(state["cls_token"].shape[-1])
  blocks = {int(m.group(1)) for k in state if (m := re.match(r"blocks\.(\d+)\.", k))}
  depth = len(blocks)
  if blocks != set(range(depth)) or depth == 0:
    raise ConversionError(f"{source}: block indices {sorted(blocks)} are not 0..{depth - 1}.")
  if "blocks.0.mlp.w12.weight" in state:
    ffn_layer, mlp_dim = "swiglu", int(state["blocks.0.mlp.w12.weight"].shape[0]) // 2
  elif "blocks.0.mlp.fc1.weight" in state:
    ffn_layer, mlp_dim = "mlp", int(state["blocks.0.mlp.fc1.weight"].shape[0])
  else:
    raise ConversionError(f"{source}: block 0 has neither mlp.fc1 nor mlp.w12 (unsupported FFN).")
  num_pos = int(state["pos_embed"].shape[1]) - 1
  native_grid = int(round(num_pos**0.5))
  if native_grid**2 != num_pos:
    raise ConversionError(f"{source}: pos_embed has {num_pos} patch positions, not a square grid.")
  found = dict(embed_dim=embed_dim, depth=depth, mlp_dim=mlp_dim, ffn_layer=ffn_layer)
  for name, arch in vit.VIT_VARIANTS.items():
    if all(arch[k] == v for k, v in found.items()) and num_heads in (None, arch["num_heads"]):
      return name, dict(arch, native_grid=native_grid)
  heads = num_heads or max(1, embed_dim // 64)
  return "custom", dict(found, num_heads=heads, native_grid=native_grid)


def official_to_flax(state: dict, arch: dict, source: str = "<state>") -> dict:
  """Flax params pytree of `vit.DinoV2` from an official-layout state dict (torch shapes)."""
  state = {k: v for k, v in state.items() if k not in _IGNORED_KEYS}
  used = set()

  def take(key, transpose=None):
    if key not in state:
      raise ConversionError(f"{source}: missing {key!r}.")
    used.add(key)
    value = np.asarray(state[key], np.float32)
    return np.ascontiguousarray(value.transpose(transpose) if transpose else value)

  def dense(prefix):
    return {"kernel": take(prefix + ".weight", (1, 0)), "bias": take(prefix + ".bias")}

  def norm(prefix):
    return {"scale": take(prefix + ".weight"), "bias": take(prefix + ".bias")}

  params = {
      # torch conv (C_out, C_in, kh, kw) -> flax (kh, kw, C_in, C_out).
      "patch_embed": {"kernel": take("patch_embed.proj.weight", (2, 3, 1, 0)),
                      "bias": take("patch_embed.proj.bias")},
      "cls_token": take("cls_token").reshape(1, 1, -1),
      "pos_embed": take("pos_embed"),
      "norm": norm("norm"),
  }
  for i in range(arch["depth"]):
    b = f"blocks.{i}"
    if arch["ffn_layer"] == "mlp":
      mlp = {"fc1": dense(b + ".mlp.fc1"), "fc2": dense(b + ".mlp.fc2")}
    else:
      mlp = {"w12": dense(b + ".mlp.w12"), "w3": dense(b + ".mlp.w3")}
    params[f"blocks_{i}"] = {
        "norm1": norm(b + ".norm1"),
        "attn": {"qkv": dense(b + ".attn.qkv"), "proj": dense(b + ".attn.proj")},
        "ls1": {"gamma": take(b + ".ls1.gamma")},
        "norm2": norm(b + ".norm2"),
        "mlp": mlp,
        "ls2": {"gamma": take(b + ".ls2.gamma")},
    }
  unused = sorted(set(state) - used)
  if unused:
    raise ConversionError(f"{source}: unexpected keys {unused[:8]}{' ...' if len(unused) > 8 else ''}.")
  return params


def convert_dinov2(input_path, output_dir, variant: Optional[str] = None,
                   num_heads: Optional[int] = None) -> dict:
  """Converts one checkpoint file; returns the written config dict."""
  source = str(input_path)
  state = to_official(read_state_dict(input_path), source)
  inferred, arch = infer_arch(state, source, num_heads)
  if variant is not None and variant != inferred:
    raise ConversionError(f"{source}: --variant={variant} but the tensor shapes are {inferred} "
                          f"({ {k: arch[k] for k in ('embed_dim', 'depth', 'mlp_dim', 'ffn_layer')} }).")
  params = official_to_flax(state, arch, source)
  config = dict(arch, variant=inferred, source=pathlib.Path(source).name)
  vit.save_dinov2_checkpoint(output_dir, params, config)
  # Round trip through the reader: shapes checked against the module built from config.json.
  vit.load_dinov2_params(output_dir)
  return vit.read_dinov2_config(output_dir)


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> types.SimpleNamespace:
  """The command line's flags."""
  defined = types.SimpleNamespace(
      input=flags.DEFINE_string("input", None, "Official .pth or official / Hugging Face "
                                ".safetensors file, or a save_pretrained folder.",
                                flag_values=flag_values),
      output=flags.DEFINE_string("output", None, "Output checkpoint directory.",
                                 flag_values=flag_values),
      variant=flags.DEFINE_enum("variant", None, sorted(vit.VIT_VARIANTS),
                                "Expected variant; inferred from the shapes when omitted.",
                                flag_values=flag_values),
      num_heads=flags.DEFINE_integer("num_heads", None, "Attention heads for non-official "
                                     "sizes (default embed_dim // 64).", lower_bound=1,
                                     flag_values=flag_values))
  flags.mark_flags_as_required(["input", "output"], flag_values=flag_values)
  return defined


def main(argv, defined: types.SimpleNamespace) -> int:
  cli.no_arguments(argv)
  args = cli.values(defined)
  try:
    config = convert_dinov2(args.input, args.output, args.variant, args.num_heads)
  except ConversionError as e:
    print(f"convert_dinov2: error: {e}", file=sys.stderr)
    return 1
  print(f"Wrote {args.output}: variant {config['variant']}, depth {config['depth']}, "
        f"embed_dim {config['embed_dim']}.")
  return 0


if __name__ == "__main__":
  cli.run(main, define_flags)
