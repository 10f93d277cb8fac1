"""Paper-configuration train step on one accelerator: step time, FLOPs, MFU.

  python bench/gpu_step.py [--batch_per_device=8] [--dtype=bfloat16|float32] [--repeats=10]
                           [--image_size=896] [--peak_n=8192] [--set KEY=VALUE ...]
                           [--json=FILE] [--quick] [--compile_only]

  The paper's batch of 8 per device needs remat (or a flash attention) to fit in 80 GB: its
  backward keeps 96.9 GiB of residuals without, 14.4 GiB with (`--compile_only`, RESULTS.md).
  e.g. the flash-attention path on an NVIDIA GPU (cuDNN takes the 4097 tokens as they are):
  python bench/gpu_step.py --set model.attention_impl=cudnn --set model.remat=True

Runs on `jax.devices()[0]` (GPU or TPU; CPU works too) with a one-device mesh: the config is
`configs/omninocs.py` default (DINOv2 B/14 frozen at 896, DPT 512, 16 instances, NOCS head 10 x
512), `batch_size = --batch_per_device` (the paper: 128 over 16 devices = 8), compute dtype
`config.model.dtype = --dtype`. The step is `train.make_train_step` on a synthetic batch with
the input pipeline's shapes (`benchlib.synthetic_batch`). FLOPs: XLA cost analysis of the
compiled step. Peak: best of several jitted (n, n) @ (n, n) matmuls in the compute dtype on the
same device (`--peak_n`), and, when the device kind is in SPEC_PEAKS, the spec-sheet dense
peak; MFU is given against both.

Memory: XLA's `memory_analysis()` of the compiled step (arguments = the train state and the
batch, outputs, temps; the state is donated, so its output aliases its input) and, on GPU/TPU,
the device's peak bytes in use after the run. Also, backend-independent, the bytes of the
residuals the model's backward keeps (`jax.ad_checkpoint` saved residuals of the forward at
the step's shapes): the activation memory that `model.remat` and a flash attention remove.
`--compile_only` stops after compiling and printing these: run on a CPU, it tells which batch
fits before any accelerator time is spent. XLA:CPU's memory analysis ignores `model.remat` (its
scheduler is not memory-aware), the saved residuals do not.

`--quick`: the `tiny` config (56 px) at batch 2, float32, 512 peak matmul: seconds on a CPU
(how tests/bench_test.py keeps this script working on machines without an accelerator).
"""

import types

from absl import flags

import benchlib

# Dense (no sparsity) bf16 peak FLOP/s from the vendors' spec sheets, by device_kind substring
# (first match wins; more specific names first).
SPEC_PEAKS = (
    ("H100 PCIe", 756e12), ("H100 NVL", 835e12), ("H100", 989e12), ("H200", 989e12),
    ("GH200", 989e12), ("B200", 2250e12), ("A100", 312e12), ("L40S", 362e12), ("L4", 121e12),
    ("A10G", 70e12), ("TPU v6 lite", 918e12), ("TPU v6e", 918e12), ("TPU v5 lite", 197e12),
    ("TPU v5e", 197e12), ("TPU v5p", 459e12), ("TPU v5", 459e12), ("TPU v4", 275e12),
)


def spec_peak(kind: str):
  for name, peak in SPEC_PEAKS:
    if name.lower() in kind.lower():
      return peak
  return None


def compiled_memory(compiled) -> dict:
  """XLA's memory analysis of a compiled step, in bytes (empty where the backend has none).

  `total` = arguments + outputs + temps - aliased (the donated state's outputs reuse its
  inputs); `peak_memory` is XLA's own peak estimate where the backend reports one.
  """
  try:
    m = compiled.memory_analysis()
  except Exception:  # pylint: disable=broad-except
    return {}
  if m is None:
    return {}
  out = {name: int(getattr(m, f"{name}_size_in_bytes"))
         for name in ("argument", "output", "temp", "alias", "generated_code")
         if hasattr(m, f"{name}_size_in_bytes")}
  if getattr(m, "peak_memory_in_bytes", 0):
    out["peak_memory"] = int(m.peak_memory_in_bytes)
  if {"argument", "output", "temp", "alias"} <= out.keys():
    out["total"] = out["argument"] + out["output"] + out["temp"] - out["alias"]
  return out


def saved_residual_bytes(model, params, config) -> int | None:
  """Bytes the backward keeps for `model`'s forward at `config`'s batch (shapes only).

  `params`: the train state's params (arrays or shapes); the loss is the sum of the outputs.
  """
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.models import registry  # pylint: disable=g-import-not-at-top
  try:
    from jax._src.ad_checkpoint import saved_residuals  # pylint: disable=g-import-not-at-top
  except ImportError:  # Private API: report nothing rather than fail the benchmark.
    return None
  spec = registry.model_inputs_spec(config.batch_size, config.input.image_size,
                              config.input.max_instances)

  def loss(p):
    inputs = {k: jnp.zeros(v.shape, v.dtype) for k, v in spec.items()}
    return benchlib.sum_of_floats(model.apply({"params": p}, **inputs))

  shapes = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
  return sum(int(a.size) * a.dtype.itemsize for a, _ in saved_residuals(loss, shapes))


def _gib(analysis: dict) -> str:
  return ", ".join(f"{k} {v / 2**30:.2f}" for k, v in analysis.items())


def define_flags() -> types.SimpleNamespace:
  return types.SimpleNamespace(
      config=flags.DEFINE_string("config", "configs/omninocs.py", "Config file[:ARG]."),
      batch_per_device=flags.DEFINE_integer("batch_per_device", 8, "Batch of the one device."),
      dtype=flags.DEFINE_string("dtype", None, "Compute dtype (default: bfloat16 on GPU/TPU, "
                                "float32 on CPU)."),
      image_size=flags.DEFINE_integer("image_size", None, "Override config.input.image_size."),
      repeats=flags.DEFINE_integer("repeats", 10, "Timed steps."),
      peak_n=flags.DEFINE_integer("peak_n", 8192, "Side of the peak-FLOP/s matmul."),
      set=flags.DEFINE_multi_string(
          "set", [], "KEY=VALUE config override, e.g. --set model.attention_impl=cudnn "
          "(repeatable)."),
      json=flags.DEFINE_string("json", None, "Write the results here."),
      quick=flags.DEFINE_bool("quick", False, "The tiny config at batch 2, float32, a 512 peak "
                              "matmul: seconds on a CPU (tests)."),
      compile_only=flags.DEFINE_bool("compile_only", False, "Compile, print FLOPs and XLA's "
                                     "memory analysis, do not run."))


def main(args):
  if args.quick:
    args.config, args.batch_per_device, args.repeats, args.peak_n = (
        "configs/omninocs.py:tiny", 2, 2, 512)
    args.dtype = args.dtype or "float32"
  benchlib.add_repo_to_path()
  import jax  # pylint: disable=g-import-not-at-top

  device = jax.devices()[0]
  dtype = args.dtype or ("float32" if device.platform == "cpu" else "bfloat16")
  config = benchlib.apply_overrides(benchlib.load_config(args.config), args.set)
  config.batch_size = args.batch_per_device
  config.model.dtype = dtype
  config.mesh = [("data", 1)]
  if args.image_size:
    config.input.image_size = args.image_size
  batch = benchlib.synthetic_batch(config)
  step, state, global_batch, model, _ = benchlib.build_train_step(config, batch,
                                                                  devices=[device])
  compiled = step.lower(state, global_batch).compile()
  c = benchlib.cost(compiled)
  analysis = compiled_memory(compiled)
  residuals = saved_residual_bytes(model, state.params, config)
  if residuals is not None:
    analysis["saved_residuals"] = residuals
  head = (f"{device.device_kind} ({device.platform}): {args.config}, batch "
          f"{args.batch_per_device}, {config.input.image_size}px, {dtype}")
  if args.compile_only:
    result = {"device_kind": device.device_kind, "platform": device.platform,
              "config": args.config, "overrides": args.set,
              "batch_per_device": args.batch_per_device, "dtype": dtype,
              "image_size": config.input.image_size, "flops": c["flops"],
              "memory_analysis": analysis, "machine": benchlib.machine_info(("flax", "optax"))}
    print(head)
    print(f"TFLOP/step {c['flops'] / 1e12:.3f}; memory analysis (GiB): {_gib(analysis)}")
    benchlib.write_json(args.json, result)
    return result
  holder = {"state": state}

  def run():
    holder["state"], metrics = compiled(holder["state"], global_batch)
    jax.block_until_ready((holder["state"], metrics))

  t = benchlib.time_fn(run, args.repeats, warmup=2)
  peak = benchlib.matmul_peak(args.peak_n, dtype, repeats=10, device=device)
  sheet = spec_peak(device.device_kind)
  achieved = c["flops"] / t["median_s"]
  memory = {}
  try:
    stats = device.memory_stats() or {}
    memory = {k: stats[k] for k in ("peak_bytes_in_use", "bytes_limit") if k in stats}
  except Exception:  # pylint: disable=broad-except
    pass
  result = {"device": str(device), "device_kind": device.device_kind, "platform": device.platform,
            "config": args.config, "overrides": args.set,
            "batch_per_device": args.batch_per_device, "dtype": dtype,
            "image_size": config.input.image_size, "step_s": t["median_s"], "step_min_s": t["min_s"],
            "examples_per_s": args.batch_per_device / t["median_s"], "flops": c["flops"],
            "flops_source": "XLA cost_analysis of the compiled train step",
            "achieved_flops": achieved, "peak_flops": peak["peak_flops"], "peak": peak,
            "mfu": achieved / peak["peak_flops"], "spec_peak_flops": sheet,
            "mfu_vs_spec": achieved / sheet if sheet else None, "memory": memory,
            "memory_analysis": analysis,
            "repeats": args.repeats, "machine": benchlib.machine_info(("flax", "optax"))}
  print(head)
  benchlib.print_table([{
      "step_s": t["median_s"], "examples/s": result["examples_per_s"],
      "TFLOP/step": c["flops"] / 1e12, "TFLOP/s": achieved / 1e12,
      f"matmul peak TFLOP/s ({dtype} {args.peak_n}^3)": peak["peak_flops"] / 1e12,
      "MFU": result["mfu"], "spec peak TFLOP/s": (sheet / 1e12) if sheet else "?",
      "MFU vs spec": result["mfu_vs_spec"] if sheet else "?"}])
  print(f"memory analysis (GiB): {_gib(analysis)}")
  if memory:
    print(f"device memory: {memory}")
  benchlib.write_json(args.json, result)
  return result


if __name__ == "__main__":
  benchlib.run(main, define_flags)
