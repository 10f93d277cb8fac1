"""Device mesh, partition rules and global batches (`jax.jit` + `NamedSharding`).

* Mesh: `config.mesh` is a list of `(axis_name, size)`; one size may be -1
  (= all remaining devices). Default `[("data", -1)]`: pure data parallelism.
* Params / optimizer state: `config.partition_rules` is a list of
  `(regex, spec)`; the first regex that `re.search`es the '/'-joined path of
  a leaf picks its `PartitionSpec(*spec)` (entries: axis name, tuple of axis
  names, or None). Leaves that match no rule are replicated. Paths are those
  of the whole state, e.g. `params/head/Dense_0/kernel` and
  `opt_state/.../mu/head/Dense_0/kernel`, so a rule ending in
  `Dense_0/kernel$` shards a kernel and its Adam moments alike.
* Batch: the leading (batch) axis is split over the batch axes (`data` by
  default), everything else replicated.
* Multi-host: `initialize_multihost(config)` calls `jax.distributed.initialize`
  when `config.multihost` (auto-detected on TPU pods / SLURM; explicit via
  `JAX_COORDINATOR_ADDRESS`, `JAX_NUM_PROCESSES`, `JAX_PROCESS_ID`, as
  `launch/local_multiprocess.py` sets them). Each process feeds its own slice
  of the global batch; `make_global_batch` assembles the global `jax.Array`s and
  `local_rows` takes a process's rows back.
"""

import os
import re
from typing import Any, Callable, Sequence

import jax
# The client of `jax.distributed` (its barriers): JAX has no public accessor.
from jax._src import distributed
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from nocsformer_jax.optim import path_to_str

DEFAULT_BATCH_AXES = ("data",)


def mesh_shape(mesh_config: Sequence[Sequence[Any]], num_devices: int) -> tuple[tuple[str, ...],
                                                                              tuple[int, ...]]:
  """Resolves `[(name, size), ...]` (one size may be -1) against `num_devices`."""
  names, sizes = [], []
  for entry in mesh_config:
    if len(entry) != 2:
      raise ValueError(f"config.mesh entries must be (axis_name, size), got {entry!r}")
    names.append(str(entry[0]))
    sizes.append(int(entry[1]))
  if len(set(names)) != len(names):
    raise ValueError(f"config.mesh has repeated axis names: {names}")
  rest = [i for i, s in enumerate(sizes) if s == -1]
  if len(rest) > 1:
    raise ValueError(f"config.mesh may have at most one -1 size, got {list(mesh_config)}")
  known = int(np.prod([s for s in sizes if s != -1]))
  if any(s == 0 or s < -1 for s in sizes):
    raise ValueError(f"config.mesh sizes must be positive or -1, got {list(mesh_config)}")
  if rest:
    if num_devices % known:
      raise ValueError(f"config.mesh {list(mesh_config)}: {num_devices} devices are not "
                       f"divisible by the fixed axes' product {known}")
    sizes[rest[0]] = num_devices // known
  if int(np.prod(sizes)) != num_devices:
    raise ValueError(f"config.mesh {list(mesh_config)} needs {int(np.prod(sizes))} devices, "
                     f"have {num_devices}")
  return tuple(names), tuple(sizes)


def make_mesh(mesh_config: Sequence[Sequence[Any]] = (("data", -1),),
              devices: Sequence[jax.Device] | None = None) -> Mesh:
  """A `Mesh` over `devices` (default: all global devices) from `config.mesh`."""
  # Auto axes: classic GSPMD propagation from the jit in/out shardings, so model
  # code needs no per-op sharding annotations.
  if devices is None:
    names, sizes = mesh_shape(mesh_config, jax.device_count())
    axis_types = (jax.sharding.AxisType.Auto,) * len(names)
    # jax.make_mesh orders devices for the physical topology (ICI rings on TPU).
    return jax.make_mesh(sizes, names, axis_types=axis_types)
  devices = list(devices)
  names, sizes = mesh_shape(mesh_config, len(devices))
  axis_types = (jax.sharding.AxisType.Auto,) * len(names)
  return Mesh(np.asarray(devices).reshape(sizes), names, axis_types=axis_types)


def _to_spec(spec: Any) -> P:
  if isinstance(spec, P):
    return spec
  if spec is None:
    return P()
  if isinstance(spec, str):
    return P(spec)
  return P(*[tuple(s) if isinstance(s, (list, tuple)) else s for s in spec])


def compile_rules(rules: Sequence[Sequence[Any]]) -> list[tuple[re.Pattern, P]]:
  """`[(regex, spec tuple)]` from the config -> compiled `(pattern, PartitionSpec)`."""
  compiled = []
  for rule in rules or ():
    if len(rule) != 2:
      raise ValueError(f"config.partition_rules entries must be (regex, spec), got {rule!r}")
    pattern = rule[0] if isinstance(rule[0], re.Pattern) else re.compile(rule[0])
    compiled.append((pattern, _to_spec(rule[1])))
  return compiled


def _spec_axes(entry) -> tuple[str, ...]:
  if entry is None:
    return ()
  return tuple(entry) if isinstance(entry, tuple) else (entry,)


def partition_spec(path: str, shape: Sequence[int], rules, mesh: Mesh) -> P:
  """The spec of one leaf: first matching rule, checked against shape and mesh."""
  for pattern, spec in rules:
    if not pattern.search(path):
      continue
    if len(spec) > len(shape):
      raise ValueError(f"partition rule {pattern.pattern!r} -> {spec} has more entries than "
                       f"{path} has dims (shape {tuple(shape)})")
    for dim, entry in zip(shape, spec):
      axes = _spec_axes(entry)
      for a in axes:
        if a not in mesh.shape:
          raise ValueError(f"partition rule {pattern.pattern!r} for {path} names mesh axis "
                           f"{a!r}; mesh axes are {tuple(mesh.shape)}")
      n = int(np.prod([mesh.shape[a] for a in axes])) if axes else 1
      if dim % n:
        raise ValueError(f"partition rule {pattern.pattern!r}: {path} dim of size {dim} is "
                         f"not divisible by mesh axes {axes} (size {n}); shape {tuple(shape)}")
    return spec
  return P()


def tree_shardings(tree: Any, mesh: Mesh, rules: Sequence[Sequence[Any]] = ()) -> Any:
  """`NamedSharding` for every leaf of `tree` (arrays or `ShapeDtypeStruct`s)."""
  compiled = compile_rules(rules)

  def leaf_sharding(path, leaf):
    return NamedSharding(mesh, partition_spec(path_to_str(path), np.shape(leaf), compiled, mesh))

  return jax.tree_util.tree_map_with_path(leaf_sharding, tree)


def batch_axes_in(mesh: Mesh, batch_axes: Sequence[str] = DEFAULT_BATCH_AXES) -> tuple[str, ...]:
  axes = tuple(a for a in batch_axes if a in mesh.shape)
  if not axes:
    raise ValueError(f"none of the batch axes {tuple(batch_axes)} is in the mesh "
                     f"{dict(mesh.shape)}")
  return axes


def batch_sharding(mesh: Mesh, batch_axes: Sequence[str] = DEFAULT_BATCH_AXES,
                   ndim: int = 1) -> NamedSharding:
  """Leading axis split over the batch axes; rank-0 leaves replicated."""
  if ndim == 0:
    return NamedSharding(mesh, P())
  return NamedSharding(mesh, P(batch_axes_in(mesh, batch_axes)))


def check_batch_divisible(global_batch: int, mesh: Mesh,
                          batch_axes: Sequence[str] = DEFAULT_BATCH_AXES) -> int:
  """Checks the global batch splits evenly; returns the per-process batch size."""
  axes = batch_axes_in(mesh, batch_axes)
  shards = int(np.prod([mesh.shape[a] for a in axes]))
  if global_batch % shards:
    raise ValueError(f"config.batch_size={global_batch} (global) is not divisible by the "
                     f"{shards} batch shards of mesh axes {axes} (mesh {dict(mesh.shape)}, "
                     f"{mesh.devices.size} devices)")
  processes = jax.process_count()
  if global_batch % processes:
    raise ValueError(f"config.batch_size={global_batch} is not divisible by the "
                     f"{processes} processes")
  if processes > 1:
    check_process_batch_layout(global_batch, mesh, batch_axes)
  return global_batch // processes


def check_process_batch_layout(global_batch: int, mesh: Mesh,
                               batch_axes: Sequence[str] = DEFAULT_BATCH_AXES,
                               process_of: Callable[[Any], int] | None = None) -> None:
  """Each process must address its own `1/process_count` of the batch rows.

  `make_global_batch` takes `global_batch / process_count` distinct examples from
  every process; a mesh whose batch axes do not span the processes (e.g. only
  `model` across hosts) gives some process rows that others also hold, and
  building the batch would fail deep in JAX. `process_of(device)` defaults to
  `device.process_index` (replaceable to test layouts in one process).
  """
  process_of = process_of or (lambda d: d.process_index)
  rows: dict[int, set[int]] = {}
  spec = batch_sharding(mesh, batch_axes, 1)
  for device, index in spec.devices_indices_map((global_batch,)).items():
    rows.setdefault(process_of(device), set()).update(range(*index[0].indices(global_batch)))
  share = global_batch // max(len(rows), 1)
  for process, held in sorted(rows.items()):
    if len(held) != share:
      raise ValueError(
          f"mesh {dict(mesh.shape)}: process {process} holds {len(held)} of the "
          f"{global_batch} batch rows, but every process must hold its own {share}: the batch "
          f"axes {batch_axes_in(mesh, batch_axes)} must span the {len(rows)} processes (put "
          "the cross-host dimension on the data axis, e.g. mesh [('data', -1), ('model', k)] "
          "with k <= the devices per host)")


def create_sharded(init_fn: Callable[..., Any], *args, mesh: Mesh,
                   rules: Sequence[Sequence[Any]] = ()) -> tuple[Any, Any]:
  """Runs `init_fn(*args)` so its outputs are created already sharded.

  Shapes come from `jax.eval_shape` (nothing is materialised), the shardings
  from the partition rules, and `jax.jit(init_fn, out_shardings=...)` writes
  every leaf straight into its shards. `args` must be replicable (e.g. a PRNG
  key, small example inputs).

  Returns:
    `(state, shardings)`.
  """
  abstract = jax.eval_shape(init_fn, *args)
  shardings = tree_shardings(abstract, mesh, rules)
  return jax.jit(init_fn, out_shardings=shardings)(*args), shardings


def sharded_abstract(init_fn: Callable[..., Any], *args, mesh: Mesh,
                     rules: Sequence[Sequence[Any]] = ()) -> tuple[Any, Any]:
  """`(abstract outputs carrying their target shardings, shardings)` of `init_fn`.

  What a restore needs (`Checkpointer.restore(abstract)`) without creating
  the state; `jax.jit(init_fn, out_shardings=shardings)` creates it instead.
  """
  abstract = jax.eval_shape(init_fn, *args)
  shardings = tree_shardings(abstract, mesh, rules)
  return abstract_with_shardings(abstract, shardings), shardings


def abstract_with_shardings(tree: Any, shardings: Any) -> Any:
  """`ShapeDtypeStruct`s carrying the target shardings (for restores)."""
  return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=s),
                      tree, shardings)


def initialize_multihost(config) -> bool:
  """`jax.distributed.initialize` when `config.multihost`; returns whether it ran.

  Cluster settings are auto-detected on Cloud TPU and SLURM. When the
  environment sets `JAX_COORDINATOR_ADDRESS` (host:port),
  `JAX_NUM_PROCESSES` and `JAX_PROCESS_ID` they are passed explicitly
  (local multi-process runs; any cluster without auto-detection).
  `JAX_HEARTBEAT_TIMEOUT` (seconds; JAX's default 100) bounds how long the others run on
  when a process dies: the coordination service then ends them with an error naming it
  (docs/preemption.md).
  Must run before anything touches the JAX backend.
  """
  if not config.get("multihost", False):
    return False
  kwargs = {}
  if os.environ.get("JAX_COORDINATOR_ADDRESS"):
    kwargs["coordinator_address"] = os.environ["JAX_COORDINATOR_ADDRESS"]
    kwargs["num_processes"] = int(os.environ["JAX_NUM_PROCESSES"])
    kwargs["process_id"] = int(os.environ["JAX_PROCESS_ID"])
    if os.environ.get("JAX_INITIALIZATION_TIMEOUT"):
      kwargs["initialization_timeout"] = int(os.environ["JAX_INITIALIZATION_TIMEOUT"])
  if os.environ.get("JAX_HEARTBEAT_TIMEOUT"):
    kwargs["heartbeat_timeout_seconds"] = int(os.environ["JAX_HEARTBEAT_TIMEOUT"])
  jax.distributed.initialize(**kwargs)
  return True


# How long `wait_for_processes` waits for the slowest process (JAX's initialization timeout).
PROCESS_BARRIER_TIMEOUT_S = 300


def wait_for_processes(name: str, timeout_s: float = PROCESS_BARRIER_TIMEOUT_S) -> None:
  """Returns once every process has reached the barrier `name` (no-op on one process).

  A barrier of the coordination service, not a device collective: CPU (Gloo) collectives
  give a peer 30 s to join the first one, so processes that reach a run's first collective
  further apart than that (one still importing or building its model on a loaded host)
  would fail there. Meeting here first, they reach it together.

  Raises:
    jax.errors.JaxRuntimeError: a process did not arrive within `timeout_s`.
  """
  if jax.process_count() == 1:
    return
  distributed.global_state.client.wait_at_barrier(name, timeout_in_ms=int(timeout_s * 1000))


def make_global_batch(local_batch: Any, mesh: Mesh,
                      batch_axes: Sequence[str] = DEFAULT_BATCH_AXES) -> Any:
  """This process's slice of the batch (leading axis) -> global `jax.Array`s.

  Every process passes its `global_batch / process_count` examples (in process
  order); rank-0 leaves must be equal on all processes. Non-numeric leaves
  (e.g. `frame_id` bytes) are dropped: they stay on the host.
  """
  out = {}
  for key, value in dict(local_batch).items():
    value = np.asarray(value)
    if value.dtype.kind in "SUO":
      continue
    sharding = batch_sharding(mesh, batch_axes, value.ndim)
    if value.ndim == 0:
      out[key] = jax.make_array_from_process_local_data(sharding, value, value.shape)
      continue
    global_shape = (value.shape[0] * jax.process_count(),) + value.shape[1:]
    out[key] = jax.make_array_from_process_local_data(sharding, value, global_shape)
  return out


def local_rows(x: jax.Array) -> np.ndarray:
  """This process's rows of a batch-sharded global array, in order (the inverse of
  `make_global_batch` for one leaf)."""
  if x.is_fully_addressable:
    return np.asarray(x)
  rows = {}
  for shard in x.addressable_shards:
    rows.setdefault(shard.index[0].start or 0, np.asarray(shard.data))
  return np.concatenate([rows[k] for k in sorted(rows)], axis=0)
