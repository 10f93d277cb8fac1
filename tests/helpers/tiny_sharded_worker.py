"""Worker for the sharding / checkpointing tests; runs in fresh subprocesses.

A tiny MLP (with a frozen 'backbone' layer) trained for a few steps with the
real optimizer, `sharding.create_sharded`, `make_global_batch` and a jitted,
donated train step with explicit shardings. Not a test module itself.

  python tests/helpers/tiny_sharded_worker.py step OUT.json MESH_JSON RULES_JSON [--multihost]
  python tests/helpers/tiny_sharded_worker.py save CKPT_DIR OUT.npz MESH_JSON RULES_JSON
  python tests/helpers/tiny_sharded_worker.py save_and_die CKPT_DIR
"""

import json
import os
import pathlib
import signal
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from nocsformer_jax import checkpointing
from nocsformer_jax import optim
from nocsformer_jax import sharding
from nocsformer_jax import train_state

GLOBAL_BATCH = 16
RULES = [["Dense_0/kernel$", [None, "model"]], ["Dense_0/bias$", ["model"]],
         ["Dense_1/kernel$", ["model", None]]]


class TinyModel(nn.Module):

  @nn.compact
  def __call__(self, x):
    x = jax.lax.stop_gradient(nn.Dense(8, name="backbone")(x))
    x = nn.relu(nn.Dense(16, name="Dense_0")(x))
    return nn.Dense(4, name="Dense_1")(x)


def config(multihost=False):
  c = ml_collections.ConfigDict()
  c.multihost = multihost
  c.optim = ml_collections.ConfigDict(dict(
      learning_rate=1e-2, warmup_steps=0, conv_weight_decay=1e-6, dense_weight_decay=1e-4,
      grad_clip_norm=10.0, adam_b2=0.999, decay="none"))
  c.model = ml_collections.ConfigDict({"backbone": {"frozen": True}})  # `backbone` gets no update.
  return c


def global_data():
  rng = np.random.default_rng(0)
  return {"x": rng.normal(size=(GLOBAL_BATCH, 6)).astype(np.float32),
          "y": rng.normal(size=(GLOBAL_BATCH, 4)).astype(np.float32)}


def build(mesh, rules, tx):
  model = TinyModel()

  def init(rng):
    params = model.init(rng, jnp.zeros((1, 6)))["params"]
    return train_state.initial_state(params, tx, jax.random.PRNGKey(1))

  state, state_sh = sharding.create_sharded(init, jax.random.PRNGKey(0), mesh=mesh, rules=rules)

  def step(state, batch):
    def loss_fn(params):
      pred = model.apply({"params": params}, batch["x"])
      return jnp.mean(jnp.square(pred - batch["y"]))
    loss, grads = jax.value_and_grad(loss_fn)(state.params)
    return train_state.apply_gradients(state, grads, tx), loss

  batch_sh = {"x": sharding.batch_sharding(mesh), "y": sharding.batch_sharding(mesh)}
  step = jax.jit(step, in_shardings=(state_sh, batch_sh),
                 out_shardings=(state_sh, NamedSharding(mesh, P())), donate_argnums=0)
  return state, state_sh, step


def local_slice(data):
  n = jax.process_count()
  k = GLOBAL_BATCH // n
  i = jax.process_index()
  return {key: v[i * k:(i + 1) * k] for key, v in data.items()}


def run_steps(mesh, rules, num_steps=2):
  tx, _ = optim.make_optimizer(config())
  sharding.check_batch_divisible(GLOBAL_BATCH, mesh)
  state, _, step = build(mesh, rules, tx)
  batch = sharding.make_global_batch(local_slice(global_data()), mesh)
  losses = []
  for _ in range(num_steps):
    state, loss = step(state, batch)
    losses.append(float(loss))
  return state, losses


def describe(state):
  out = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
    name = optim.path_to_str(path)
    out[name] = {"spec": [list(e) if isinstance(e, tuple) else e for e in leaf.sharding.spec],
                 "shard_shape": list(leaf.addressable_shards[0].data.shape),
                 "shape": list(leaf.shape)}
    if leaf.is_fully_addressable:
      out[name]["value"] = np.asarray(leaf).tolist()
  return out


def main(argv):
  mode = argv[1]
  multihost = "--multihost" in argv
  sharding.initialize_multihost(config(multihost))
  if mode == "step":
    out, mesh_cfg, rules = argv[2], json.loads(argv[3]), json.loads(argv[4])
    mesh = sharding.make_mesh(mesh_cfg)
    state, losses = run_steps(mesh, rules)
    result = {"losses": losses, "num_devices": jax.device_count(),
              "num_processes": jax.process_count(), "state": describe(state)}
    if not multihost:
      single = sharding.make_mesh([["data", 1]], devices=jax.devices()[:1])
      ref_state, ref_losses = run_steps(single, [])
      result["single"] = {"losses": ref_losses, "state": describe(ref_state)}
    if jax.process_index() == 0:
      with open(out, "w") as f:
        json.dump(result, f)
  elif mode == "save":
    ckpt_dir, out, mesh_cfg, rules = argv[2], argv[3], json.loads(argv[4]), json.loads(argv[5])
    mesh = sharding.make_mesh(mesh_cfg)
    state, _ = run_steps(mesh, rules)
    ckpt = checkpointing.Checkpointer(ckpt_dir, save_every=1, keep=2)
    ckpt.save(int(state.step), state, {"examples_seen": 32})
    ckpt.close()
    flat = {optim.path_to_str(p): np.asarray(x)
            for p, x in jax.tree_util.tree_flatten_with_path(state)[0]}
    np.savez(out, **flat)
  elif mode == "save_and_die":
    # Step 1 completes; step 2 (a bigger state) is killed while being written.
    ckpt = checkpointing.Checkpointer(argv[2], save_every=1, keep=5)
    small = {"w": jnp.ones((4,))}
    ckpt.save(1, small, {"pos": 1})
    ckpt.wait_until_finished()
    big = {"w": jnp.ones((4,)), "big": jnp.ones((16, 1024, 1024), jnp.float32)}
    ckpt.save(2, big, {"pos": 2})
    # Kill only once the write has visibly started (its temporary directory
    # exists), so the test does not depend on how loaded the machine is.
    deadline = time.time() + 30
    while time.time() < deadline and not any(
        p.name.startswith("2") for p in pathlib.Path(argv[2], "checkpoints").iterdir()):
      time.sleep(0.001)
    os.kill(os.getpid(), signal.SIGKILL)
  else:
    raise SystemExit(f"unknown mode {mode!r}")


if __name__ == "__main__":
  main(sys.argv)
