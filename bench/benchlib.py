"""Helpers shared by the bench/ scripts (timing, threads, malloc settings, FLOPs, peak, tables,
JSON).

`limit_threads(n)` must run before jax / torch / tensorflow are imported: it
pins the process to the first `n` CPUs (`os.sched_setaffinity`). That is what
XLA:CPU honours in jax 0.10: its intra-op (Eigen) thread pool is sized from
`tsl::port::MaxParallelism()`, i.e. the CPUs in the affinity mask; jax 0.10
has no `intra_op_parallelism_threads` setting. With `n == 1` we also pass
`--xla_cpu_multi_thread_eigen=false` (accepted by jaxlib 0.10; unknown XLA
flags abort). Torch gets `torch.set_num_threads(n)` from the caller.
"""

import contextlib
import ctypes
import importlib.metadata
import importlib.util
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import time
from typing import Any, Callable, Sequence

REPO = pathlib.Path(__file__).resolve().parents[1]


def add_repo_to_path() -> None:
  for p in (str(REPO), str(REPO / "bench")):
    if p not in sys.path:
      sys.path.insert(0, p)


def limit_threads(n: int | None) -> int:
  """Pins this process to `n` CPUs (None/0: all). Returns the CPU count in use."""
  cpus = sorted(os.sched_getaffinity(0))
  if n and n < len(cpus):
    os.sched_setaffinity(0, cpus[:n])
    cpus = cpus[:n]
    if n == 1:
      flags = os.environ.get("XLA_FLAGS", "")
      if "xla_cpu_multi_thread_eigen" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false").strip()
  return len(cpus)


def run(main: Callable[[Any], Any], define_flags: Callable[[], Any]) -> None:
  """Runs a bench script: absl flags, as the library's command lines (`nocsformer_jax.cli`);
  `main` gets the flag values as a namespace it may amend (e.g. the `--quick` settings)."""
  add_repo_to_path()
  from nocsformer_jax import cli  # pylint: disable=g-import-not-at-top

  def main_on_values(argv, defined):
    cli.no_arguments(argv)
    main(cli.values(defined))  # Its result is the JSON, not an exit status.
    return 0

  cli.run(main_on_values, define_flags)


# -- glibc malloc settings for the CPU benches -----------------------------------------------
#
# XLA:CPU allocates every jitted call's outputs and temp arena anew; glibc serves blocks above
# its mmap threshold (32 MiB) with a fresh mmap and unmaps them on free, so each call faults
# its pages in again (one fault per 4 KiB). `--host_malloc=on` keeps freed memory on one heap
# for reuse instead (bench/RESULTS.md, "Host allocator"); `GLIBC_TUNABLES=glibc.malloc.
# arena_max=1:glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=2147483647` does the same
# from outside. It must be applied before JAX creates its CPU client.

HOST_MALLOC_MODES = ("auto", "on", "off")
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8  # mallopt parameters (<malloc.h>).
_ACCELERATOR_MODULES = ("libtpu", "jax_cuda12_plugin", "jax_cuda13_plugin", "jax_rocm60_plugin",
                        "jax_rocm7_plugin")
HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"
THP_ENABLED_FILE = pathlib.Path("/sys/kernel/mm/transparent_hugepage/enabled")


def accelerator_plugin_installed() -> bool:
  """Whether JAX may find a GPU/TPU backend (`JAX_PLATFORMS`, plugins); does not start JAX."""
  platforms = os.environ.get("JAX_PLATFORMS", "").strip().lower()
  if platforms:
    return platforms != "cpu"
  if any(importlib.util.find_spec(name) is not None for name in _ACCELERATOR_MODULES):
    return True
  return bool(list(importlib.metadata.entry_points(group="jax_plugins")))


def define_host_malloc_flag():
  """`--host_malloc=auto|on|off` (default auto: on unless an accelerator backend is installed).

  The script then lists it in its --help with `flags.declare_key_flag("host_malloc")`.
  """
  from absl import flags  # pylint: disable=g-import-not-at-top
  return flags.DEFINE_enum(
      "host_malloc", "auto", list(HOST_MALLOC_MODES),
      "glibc malloc settings that let XLA:CPU reuse its large buffers (bench/benchlib.py); "
      "auto = on without an accelerator.")


def apply_host_malloc(mode: str) -> str:
  """Applies `--host_malloc` (before JAX starts); returns the status for the JSON."""
  if mode not in HOST_MALLOC_MODES:
    raise ValueError(f"host malloc mode must be one of {HOST_MALLOC_MODES}, got {mode!r}")
  if mode == "off":
    return "off"
  if mode == "auto" and accelerator_plugin_installed():
    return "skipped: accelerator"  # Device buffers are not malloc'ed.
  if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
    return "not glibc"
  xla_bridge = sys.modules.get("jax._src.xla_bridge")
  if xla_bridge is not None and xla_bridge.backends_are_initialized():
    return "too late: JAX backends already initialised"  # Its threads keep their arenas.
  libc = ctypes.CDLL(None)
  ok = all(libc.mallopt(param, value) == 1
           for param, value in ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0),
                                (_M_TRIM_THRESHOLD, 2**31 - 1)))
  return "applied" if ok else "rejected by mallopt"


def transparent_huge_pages_mode(path: pathlib.Path = THP_ENABLED_FILE) -> str | None:
  """The kernel's THP mode (`always`, `madvise` or `never`: the bracketed word), or None."""
  try:
    text = path.read_text()
  except OSError:
    return None
  start, end = text.find("["), text.find("]")
  return text[start + 1:end] if 0 <= start < end else None


def huge_pages_unsupported(libc: tuple[str, str] | None = None,
                           thp_mode: str | None = "") -> str:
  """Why `GLIBC_TUNABLES=glibc.malloc.hugetlb=1` would not take effect here ('' if it would).

  It needs glibc 2.35+ and transparent huge pages in `madvise` or `always` mode. `libc` and
  `thp_mode` default to this host's.
  """
  if libc is None:
    libc = platform.libc_ver() if platform.system() == "Linux" else ("", "")
  if thp_mode == "":
    thp_mode = transparent_huge_pages_mode()
  if libc[0] != "glibc":
    return "not glibc"
  try:
    version = tuple(int(part) for part in libc[1].split(".")[:2])
  except ValueError:
    version = ()
  if version < (2, 35):
    return "glibc older than 2.35 (no hugetlb tunable)"
  if thp_mode not in ("always", "madvise"):
    return "transparent huge pages unavailable"
  return ""


def cpu_model() -> str:
  add_repo_to_path()
  from nocsformer_jax import machine  # pylint: disable=g-import-not-at-top
  return machine.cpu_model()


def machine_info(extra_modules: Sequence[str] = ()) -> dict:
  """`nocsformer_jax.machine.machine_info` (CPU model and ISA, versions, date) + the git commit."""
  add_repo_to_path()
  from nocsformer_jax import machine  # pylint: disable=g-import-not-at-top
  info = machine.machine_info(extra_modules)
  try:
    info["git_commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                                        capture_output=True, text=True, timeout=10).stdout.strip()
  except (OSError, subprocess.SubprocessError):
    pass
  return info


def time_fn(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> dict:
  """Runs `fn` (which must block until done) `warmup` + `repeats` times.

  Returns {"median_s", "min_s", "times_s", "cpu_s"} (cpu_s: median process CPU time per call
  over all threads — the steadier figure on a shared machine).
  """
  for _ in range(warmup):
    fn()
  times, cpus = [], []
  for _ in range(max(repeats, 1)):
    t, c = time.perf_counter(), time.process_time()
    fn()
    times.append(time.perf_counter() - t)
    cpus.append(time.process_time() - c)
  return {"median_s": statistics.median(times), "min_s": min(times), "times_s": times,
          "cpu_s": statistics.median(cpus)}


def interleaved(fns: dict[str, Callable[[], Any]], repeats: int, warmup: int = 1) -> dict:
  """Like `time_fn` for several functions, alternating them run by run so that a shared
  machine's load changes hit all of them alike. Returns {name: stats}."""
  for _ in range(warmup):
    for fn in fns.values():
      fn()
  times = {k: [] for k in fns}
  cpus = {k: [] for k in fns}
  for _ in range(max(repeats, 1)):
    for k, fn in fns.items():
      t, c = time.perf_counter(), time.process_time()
      fn()
      times[k].append(time.perf_counter() - t)
      cpus[k].append(time.process_time() - c)
  return {k: {"median_s": statistics.median(v), "min_s": min(v), "times_s": v,
              "cpu_s": statistics.median(cpus[k])} for k, v in times.items()}


def cost(compiled) -> dict:
  """XLA cost analysis of a compiled executable: {"flops", "transcendentals", "bytes"}."""
  analysis = compiled.cost_analysis()
  if isinstance(analysis, (list, tuple)):
    analysis = analysis[0] if analysis else {}
  analysis = analysis or {}
  return {"flops": float(analysis.get("flops", 0.0)),
          "transcendentals": float(analysis.get("transcendentals", 0.0)),
          "bytes": float(analysis.get("bytes accessed", 0.0))}


def matmul_peak(n: int = 2048, dtype: str = "float32", repeats: int = 5, device=None) -> dict:
  """Best-of-`repeats` FLOP/s of a jitted (n, n) @ (n, n) matmul (2 n^3 FLOPs)."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  device = device or jax.devices()[0]
  key = jax.random.PRNGKey(0)
  a = jax.device_put(jax.random.normal(key, (n, n), jnp.float32).astype(dtype), device)
  b = jax.device_put(jax.random.normal(jax.random.fold_in(key, 1), (n, n),
                                       jnp.float32).astype(dtype), device)
  f = jax.jit(lambda x, y: x @ y)
  stats = time_fn(lambda: f(a, b).block_until_ready(), repeats, warmup=2)
  flops = 2.0 * n**3
  return {"n": n, "dtype": dtype, "best_s": stats["min_s"], "median_s": stats["median_s"],
          "peak_flops": flops / stats["min_s"], "median_flops": flops / stats["median_s"]}


def fmt(v: Any) -> str:
  if isinstance(v, float):
    if v == 0:
      return "0"
    if abs(v) >= 1e5 or abs(v) < 1e-3:
      return f"{v:.3e}"
    return f"{v:.4g}"
  return str(v)


def print_table(rows: Sequence[dict], columns: Sequence[str] | None = None,
                title: str | None = None) -> None:
  if not rows:
    return
  columns = list(columns or rows[0].keys())
  cells = [[fmt(r.get(c, "")) for c in columns] for r in rows]
  widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
  if title:
    print(f"\n{title}")
  print("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
  print("  ".join("-" * w for w in widths))
  for row in cells:
    print("  ".join(v.ljust(w) for v, w in zip(row, widths)))
  sys.stdout.flush()


def write_json(path: str | None, result: dict) -> None:
  if not path:
    return
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_text(json.dumps(result, indent=2, sort_keys=True, default=float) + "\n")
  print(f"\nwrote {path}")


def apply_overrides(config, overrides):
  """`["a.b=VALUE", ...]` -> config with each leaf set (VALUE as a Python literal, else str)."""
  import ast  # pylint: disable=g-import-not-at-top
  for item in overrides:
    key, _, value = item.partition("=")
    node = config
    *parents, leaf = key.split(".")
    for name in parents:
      node = node[name]
    try:
      value = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      pass
    node[leaf] = value
  return config


def build_synthetic_dataset(data_dir: str, name: str, frames: dict[str, int],
                            image_size: tuple[int, int]) -> str:
  """Builds `omninocs/<name>` (synthetic scenes, `frames` per split at `image_size` (H, W))
  in `data_dir` with the project's own builder; returns the TFDS name."""
  from nocsformer_jax.tfds.omninocs import omninocs_dataset_builder as ob  # pylint: disable=g-import-not-at-top
  config = ob.OmniNocsConfig(name=name, synthetic=True, synthetic_frames=frames,
                             synthetic_image_size=tuple(image_size))
  ob.Builder(config=config, data_dir=data_dir).download_and_prepare(
      download_dir=f"{data_dir}/downloads")
  return f"omninocs/{name}"


def load_config(spec: str):
  """`configs/omninocs.py:ARG` (or a bare path) -> ConfigDict; relative paths from the repo."""
  import importlib.util  # pylint: disable=g-import-not-at-top
  path, _, arg = spec.partition(":")
  path = pathlib.Path(path)
  if not path.is_absolute() and not path.exists():
    path = REPO / path
  module_spec = importlib.util.spec_from_file_location("bench_config", path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  config = module.get_config(arg or None)
  if config.data.nocs_normalization == "auto":
    # The benches feed generated batches, with no prepared dataset to measure
    # the convention from; either one costs the same.
    config.data.nocs_normalization = "diagonal"
  if config.data.map_alignment == "auto":
    config.data.map_alignment = "block"  # Likewise.
  return config


def synthetic_batch(config, batch_size: int | None = None, seed: int = 0) -> dict:
  """A NumPy batch with exactly the keys, shapes and dtypes `input_pipeline` yields for
  `config` (image, image_valid, intrinsics, per-object targets at 2 * roi_size, frame_id),
  filled with plausible values (boxes inside the image, random rotations, all objects valid)."""
  import numpy as np  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(seed)
  b = int(batch_size or config.batch_size)
  size = int(config.input.image_size)
  r = int(config.input.max_instances)
  s = 2 * int(config.model.roi_size)
  lo = rng.uniform(0, 0.6 * size, (b, r, 2))
  wh = rng.uniform(0.15 * size, 0.4 * size, (b, r, 2))
  boxes = np.concatenate([lo, np.minimum(lo + wh, size)], -1).astype(np.float32)
  q = rng.normal(size=(b, r, 4))
  q /= np.linalg.norm(q, axis=-1, keepdims=True)
  w, x, y, z = np.moveaxis(q, -1, 0)
  rot = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                  2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                  2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
                 -1).reshape(b, r, 3, 3).astype(np.float32)
  f = float(size)
  center = 0.5 * (boxes[..., :2] + boxes[..., 2:])
  depth = rng.uniform(2.0, 8.0, (b, r, 1))
  translation = np.concatenate([(center - f / 2) * depth / f, depth], -1).astype(np.float32)
  return {
      "image": rng.uniform(0, 1, (b, size, size, 3)).astype(np.float32),
      "image_valid": np.ones((b,), bool),
      "intrinsics": np.tile(np.asarray([f, f, f / 2, f / 2], np.float32), (b, 1)),
      "boxes": boxes,
      "box_valid": np.ones((b, r), bool),
      "category": rng.integers(0, 20, (b, r)).astype(np.int32),
      "object_id": np.tile(np.arange(1, r + 1, dtype=np.int32), (b, 1)),
      "nocs": rng.uniform(0, 1, (b, r, s, s, 3)).astype(np.float32),
      "nocs_valid": rng.uniform(size=(b, r, s, s)) < 0.6,
      "mask": (rng.uniform(size=(b, r, s, s)) < 0.6).astype(np.float32),
      "mask_valid": np.ones((b, r, s, s), bool),
      "size": rng.uniform(0.3, 2.0, (b, r, 3)).astype(np.float32),
      "rotation": rot,
      "rotation_allo": rot,
      "translation": translation,
      "centroid_2d": (center + rng.normal(0, 2, center.shape)).astype(np.float32),
      "num_dropped": np.zeros((b,), np.int32),
      "num_truncated": np.zeros((b,), np.int32),
      "frame_id": np.asarray([f"frame_{i}".encode() for i in range(b)]),
  }


def sum_of_floats(tree):
  """Scalar float32 sum of every floating leaf of `tree`: a loss that touches every output
  (the benches' stand-in for the real loss when timing or tracing a backward)."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  return sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree_util.tree_leaves(tree)
             if jnp.issubdtype(x.dtype, jnp.floating))


def build_train_step(config, batch: dict, devices=None):
  """(step_fn, state, global_batch, model, tx) exactly as `train.train` builds them
  (on `devices`, default all)."""
  from nocsformer_jax import optim, sharding, train, train_state  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.models import registry  # pylint: disable=g-import-not-at-top
  mesh = sharding.make_mesh(config.mesh, devices=devices)
  model = registry.build_model(config)
  tx, schedule = optim.make_optimizer(config)
  state, state_shardings = train_state.create_train_state(config, model, tx, mesh)
  global_batch = sharding.make_global_batch(batch, mesh)
  step = train.make_train_step(config, model, tx, schedule, state_shardings,
                               train.batch_shardings_for(global_batch, mesh))
  return step, state, global_batch, model, tx


def chunked_attention(q, k, v, bias=None, mask=None, *, scale=None, is_causal=False,
                      implementation=None, local_window_size=None, chunk=256, **unused):
  """The einsum attention over blocks of `chunk` queries (lax.map), so only a
  (B, N, chunk, S) block of logits is live at a time (cache-sized on CPU)."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  del implementation, local_window_size, unused
  if bias is not None or mask is not None or is_causal:
    raise NotImplementedError("chunked_attention: bias/mask/causal not supported")
  b, t, n, h = q.shape
  if t <= chunk:
    from nocsformer_jax.models import layers  # pylint: disable=g-import-not-at-top
    return layers.dot_product_attention(q, k, v, scale=scale, implementation="einsum")
  scale = h ** -0.5 if scale is None else scale
  num = -(-t // chunk)
  qp = jnp.pad(q * jnp.asarray(scale, q.dtype), ((0, 0), (0, num * chunk - t), (0, 0), (0, 0)))
  qp = jnp.moveaxis(qp.reshape(b, num, chunk, n, h), 1, 0)  # (num, B, chunk, N, H)
  kt, vt = jnp.swapaxes(k, 1, 2), jnp.swapaxes(v, 1, 2)  # (B, N, S, H)

  def block(qc):
    logits = jnp.einsum("bqnh,bnsh->bnqs", qc, kt)
    probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(v.dtype)
    return jnp.einsum("bnqs,bnsh->bqnh", probs, vt)

  out = jax.lax.map(block, qp)  # (num, B, chunk, N, H)
  return jnp.moveaxis(out, 0, 1).reshape(b, num * chunk, n, h)[:, :t]


@contextlib.contextmanager
def attention_patch(kind: str = "default"):
  """While tracing inside, every attention of the library (`layers.dot_product_attention`)
  runs as `kind` — a bench-only switch, whatever the modules' `attention_impl`:

    default    unchanged (`None`: the einsum formulation on CPU, jax's choice elsewhere);
    xla        `jax.nn.dot_product_attention(implementation="xla")` (the library's attention
               before the einsum path; the side-by-side reference);
    chunkedN   the einsum formulation over blocks of N queries (`chunked_attention`).
  """
  from nocsformer_jax.models import layers  # pylint: disable=g-import-not-at-top
  original = layers.dot_product_attention

  def forced(q, k, v, *, scale=None, implementation=None):
    del implementation
    if kind == "xla":
      return original(q, k, v, scale=scale, implementation="xla")
    return chunked_attention(q, k, v, scale=scale, chunk=int(kind[7:] or 256))

  if kind not in ("default", "xla") and not kind.startswith("chunked"):
    raise ValueError(f"unknown attention kind {kind!r} (default | xla | chunkedN)")
  if kind != "default":
    layers.dot_product_attention = forced
  try:
    yield
  finally:
    layers.dot_product_attention = original
