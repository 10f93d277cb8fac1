"""DINOv2 forward, ours (jitted `models.vit.DinoV2`) vs `transformers.Dinov2Model` (PyTorch).

  python bench/dinov2_forward.py --resolution=518|896 [--variant=vitb14] [--threads=N]
                                 [--repeats=5] [--json=FILE] [--quick]

Both models get random weights (same architecture: patch 14, qkv bias, LayerScale, exact GELU,
MLP ratio 4 / SwiGLU for g), batch 1, float32, on the same CPUs with the same thread count:
`--threads=N` pins the process to N CPUs before jax/torch are imported (XLA:CPU sizes its
thread pool from the affinity mask; see bench/benchlib.py) and calls torch.set_num_threads(N).
The reference runs in eval mode under torch.inference_mode() with `--torch_attention`
(sdpa = F.scaled_dot_product_attention, the transformers default, or eager). Ours computes all
blocks plus the 4 normed taps (the HF model returns the last hidden state; the taps' extra
LayerNorms are < 0.1% of the FLOPs). Runs alternate (ours, reference, ours, ...) after one
warm-up each, so load changes on a shared machine hit both; the table reports the median
seconds per image and `ratio = ours / reference` (target <= 1.0).

FLOPs are XLA's cost analysis of our compiled forward (the same architecture, so the same
count is used to express the reference's rate). `--attention=KIND[,KIND...]` times our forward
with each formulation of the attention core side by side (bench/benchlib.py `attention_patch`):
`default` the library's (`layers.dot_product_attention`: einsum in (B, heads, T, D) layout on
CPU), `xla` jax.nn.dot_product_attention's XLA formulation (the library's before), `chunkedN`
the einsum over blocks of N queries (lax.map). `--core_only` times just
the attention core of one block (softmax(q k^T / sqrt(d)) v at the resolution's token count)
for each kind against torch's F.scaled_dot_product_attention.
"""

import types

from absl import app
from absl import flags

import benchlib


def define_flags() -> types.SimpleNamespace:
  defined = types.SimpleNamespace(
      resolution=flags.DEFINE_integer("resolution", 518, "Square input size (multiple of 14)."),
      variant=flags.DEFINE_enum("variant", "vitb14", ["vits14", "vitb14", "vitl14", "vitg14"],
                                "DINOv2 variant."),
      depth=flags.DEFINE_integer("depth", None, "Override the number of blocks."),
      threads=flags.DEFINE_integer("threads", 0, "CPUs for both frameworks (0: all)."),
      repeats=flags.DEFINE_integer("repeats", 5, "Timed runs of each model."),
      torch_attention=flags.DEFINE_enum("torch_attention", "sdpa", ["sdpa", "eager"],
                                        "The reference's attention implementation."),
      attention=flags.DEFINE_string(
          "attention", "default",
          "Comma-separated formulations of our attention, timed side by side: default (the "
          "library's: einsum in BNTH layout on CPU), xla (jax.nn.dot_product_attention's XLA "
          "formulation), chunkedN (einsum over blocks of N queries); 'both' = default,xla."),
      core_only=flags.DEFINE_bool(
          "core_only", False, "Time only one block's attention core (B=1, all heads) for each "
          "--attention kind vs torch F.scaled_dot_product_attention."),
      host_malloc=benchlib.define_host_malloc_flag(),
      json=flags.DEFINE_string("json", None, "Write the results here."),
      quick=flags.DEFINE_bool("quick", False,
                              "Seconds-long smoke run: vits14, 2 blocks, 56 px, 2 repeats."))
  flags.declare_key_flag("host_malloc")
  return defined


def main(args):
  if args.quick:
    args.variant, args.depth, args.resolution, args.repeats = "vits14", 2, 56, 2
  if args.resolution % 14:
    raise app.UsageError("--resolution must be a multiple of 14")
  threads = benchlib.limit_threads(args.threads)
  args.host_malloc_status = benchlib.apply_host_malloc(args.host_malloc)
  benchlib.add_repo_to_path()
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  import torch  # pylint: disable=g-import-not-at-top
  import transformers  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.models import vit  # pylint: disable=g-import-not-at-top

  torch.set_num_threads(threads)
  arch = vit.resolve_arch(args.variant, depth=args.depth)
  res = args.resolution
  tokens = 1 + (res // 14) ** 2

  # -- Ours ------------------------------------------------------------------
  model = vit.DinoV2(variant=args.variant, depth=args.depth,
                     tap_blocks=tuple(sorted({max(1, arch["depth"] * k // 4) for k in range(1, 5)})))
  params = jax.jit(model.init)(jax.random.PRNGKey(0), jnp.zeros((1, 14, 14, 3), jnp.float32))
  images = jax.random.normal(jax.random.PRNGKey(1), (1, res, res, 3), jnp.float32)

  def compile_ours(attention):
    with benchlib.attention_patch(attention):
      return jax.jit(model.apply).lower(params, images).compile()

  variants = ["default", "xla"] if args.attention == "both" else args.attention.split(",")
  if args.core_only:
    return core_only(args, arch, tokens, threads, variants)
  compiled = {a: compile_ours(a) for a in variants}
  flops = benchlib.cost(compiled[variants[0]])["flops"]

  # -- Reference -------------------------------------------------------------
  hf_config = transformers.Dinov2Config(
      hidden_size=arch["embed_dim"], num_hidden_layers=arch["depth"],
      num_attention_heads=arch["num_heads"], mlp_ratio=4, image_size=518, patch_size=14,
      layerscale_value=1.0, use_swiglu_ffn=arch["ffn_layer"] == "swiglu", qkv_bias=True,
      layer_norm_eps=1e-6, hidden_act="gelu", attn_implementation=args.torch_attention)
  torch.manual_seed(0)
  reference = transformers.Dinov2Model(hf_config).eval()
  pixels = torch.from_numpy(np.asarray(images).transpose(0, 3, 1, 2).copy())
  ref_params = sum(p.numel() for p in reference.parameters())
  our_params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params))

  def run_reference():
    with torch.inference_mode():
      reference(pixel_values=pixels).last_hidden_state.sum().item()

  fns = {f"ours[{a}]": (lambda c=c: jax.block_until_ready(c(params, images)))
         for a, c in compiled.items()}
  fns["reference"] = run_reference
  stats = benchlib.interleaved(fns, args.repeats, warmup=1)

  ref_s = stats["reference"]["median_s"]
  rows = []
  for name, s in stats.items():
    rows.append({"model": name, "median_s": s["median_s"], "min_s": s["min_s"],
                 "cpu_s": s["cpu_s"], "GFLOP/s": flops / s["median_s"] / 1e9,
                 "ratio_vs_ref": s["median_s"] / ref_s})
  print(f"DINOv2 {args.variant} (depth {arch['depth']}) forward at {res}x{res} ({tokens} tokens), "
        f"batch 1, float32, {threads} thread(s); {flops / 1e9:.1f} GFLOP per image (XLA cost "
        f"analysis); params ours {our_params:,} / reference {ref_params:,}; "
        f"torch attention {args.torch_attention}")
  benchlib.print_table(rows)
  ours_key = f"ours[{variants[0]}]"
  result = {
      "ours_s": stats[ours_key]["median_s"], "reference_s": ref_s,
      "ratio": stats[ours_key]["median_s"] / ref_s, "flops": flops,
      "ours_gflops_per_s": flops / stats[ours_key]["median_s"] / 1e9,
      "reference_gflops_per_s": flops / ref_s / 1e9,
      "resolution": res, "tokens": tokens, "variant": args.variant, "depth": arch["depth"],
      "threads": threads, "repeats": args.repeats, "torch_attention": args.torch_attention,
      "attention": args.attention, "stats": stats, "host_malloc": args.host_malloc_status,
      "machine": benchlib.machine_info(("torch", "transformers", "flax")),
  }
  base = compiled[variants[0]](params, images)
  for kind in variants[1:]:
    other = compiled[kind](params, images)
    diff = float(max(jnp.abs(x - y).max() for x, y in zip(jax.tree_util.tree_leaves(base),
                                                         jax.tree_util.tree_leaves(other))))
    result[f"ours_{kind}_s"] = stats[f"ours[{kind}]"]["median_s"]
    result[f"ratio_{kind}"] = stats[f"ours[{kind}]"]["median_s"] / ref_s
    result[f"max_abs_diff_{kind}_vs_{variants[0]}"] = diff
    print(f"{kind} attention: ratio {result[f'ratio_{kind}']:.3f}, max |output diff| vs "
          f"{variants[0]} {diff:.2e}")
  print(f"\nratio (ours / reference) = {result['ratio']:.3f}  (target <= 1.0)")
  benchlib.write_json(args.json, result)
  return result


def core_only(args, arch, tokens, threads, variants):
  """One block's attention core, ours (each kind) vs torch SDPA, same q/k/v."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  import torch  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.models import layers  # pylint: disable=g-import-not-at-top
  heads, dim = arch["num_heads"], arch["embed_dim"] // arch["num_heads"]
  rng = np.random.default_rng(0)
  q, k, v = (rng.normal(size=(1, tokens, heads, dim)).astype(np.float32) for _ in range(3))
  jq, jk, jv = (jnp.asarray(a) for a in (q, k, v))
  fns, outs = {}, {}
  for kind in variants:
    with benchlib.attention_patch(kind):
      f = jax.jit(lambda a, b, c: layers.dot_product_attention(a, b, c)).lower(jq, jk, jv).compile()
    outs[kind] = np.asarray(f(jq, jk, jv))
    fns[f"ours[{kind}]"] = lambda f=f: jax.block_until_ready(f(jq, jk, jv))
  tq, tk, tv = (torch.from_numpy(a.transpose(0, 2, 1, 3).copy()) for a in (q, k, v))

  def ref():
    with torch.inference_mode():
      return torch.nn.functional.scaled_dot_product_attention(tq, tk, tv)
  ref_out = ref().numpy().transpose(0, 2, 1, 3)
  fns["torch sdpa"] = ref
  stats = benchlib.interleaved(fns, args.repeats, warmup=1)
  flops = 4.0 * tokens * tokens * dim * heads
  ref_s = stats["torch sdpa"]["median_s"]
  rows = [{"impl": name, "ms": 1e3 * s["median_s"], "GFLOP/s": flops / s["median_s"] / 1e9,
           "ratio_vs_torch": s["median_s"] / ref_s,
           "max|diff| vs torch": float(np.abs(outs[name[5:-1]] - ref_out).max())
           if name.startswith("ours") else 0.0} for name, s in stats.items()]
  print(f"Attention core of one block: T={tokens}, {heads} heads x {dim}, {threads} thread(s), "
        f"{flops / 1e9:.1f} GFLOP (4 T^2 d heads)")
  benchlib.print_table(rows)
  first = stats[f"ours[{variants[0]}]"]["median_s"]
  result = {"ours_s": first, "reference_s": ref_s, "ratio": first / ref_s, "flops": flops,
            "ours_gflops_per_s": flops / first / 1e9, "tokens": tokens, "core_only": True,
            "rows": rows, "threads": threads, "host_malloc": args.host_malloc_status,
            "machine": benchlib.machine_info(("torch",))}
  benchlib.write_json(args.json, result)
  return result


if __name__ == "__main__":
  benchlib.run(main, define_flags)
