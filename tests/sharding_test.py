"""Tests of nocsformer_jax.sharding.

The multi-device checks run in fresh subprocesses with 16 fake CPU devices
(the pytest process may already have initialised JAX with one device), via
tests/helpers/tiny_sharded_worker.py; the 2-process run goes through
launch/local_multiprocess.py and jax.distributed on 127.0.0.1.
"""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from nocsformer_jax import sharding

from subprocesses import ROOT, WORKER, run_worker, worker_env  # tests/helpers (conftest.py)

MESH_2D = [["data", 4], ["model", 4]]
RULES = [["Dense_0/kernel$", [None, "model"]], ["Dense_0/bias$", ["model"]],
         ["Dense_1/kernel$", ["model", None]]]


def test_mesh_shape_resolves_rest_and_rejects_bad_meshes():
  assert sharding.mesh_shape([("data", -1)], 16) == (("data",), (16,))
  assert sharding.mesh_shape([("data", -1), ("model", 4)], 16) == (("data", "model"), (4, 4))
  with pytest.raises(ValueError, match="not divisible"):
    sharding.mesh_shape([("data", -1), ("model", 3)], 16)
  with pytest.raises(ValueError, match="needs 8 devices"):
    sharding.mesh_shape([("data", 2), ("model", 4)], 16)
  with pytest.raises(ValueError, match="at most one -1"):
    sharding.mesh_shape([("data", -1), ("model", -1)], 16)


def test_partition_rules_on_one_device():
  mesh = sharding.make_mesh([("data", 1), ("model", 1)], devices=jax.devices()[:1])
  tree = {"a": {"Dense_0": {"kernel": np.zeros((4, 6)), "bias": np.zeros((6,))}},
          "step": np.zeros(())}
  sh = sharding.tree_shardings(tree, mesh, [(r"Dense_0/kernel$", (None, "model")),
                                            (r"Dense_0/", ("data",))])
  assert sh["a"]["Dense_0"]["kernel"].spec == P(None, "model")
  assert sh["a"]["Dense_0"]["bias"].spec == P("data")  # First matching rule wins.
  assert sh["step"].spec == P()
  with pytest.raises(ValueError, match="names mesh axis 'fsdp'"):
    sharding.tree_shardings(tree, mesh, [(r"kernel", ("fsdp",))])
  with pytest.raises(ValueError, match="more entries than a/Dense_0/bias"):
    sharding.tree_shardings(tree, mesh, [(r"bias", ("data", "model"))])


def test_make_global_batch_single_process():
  mesh = sharding.make_mesh([("data", 1)], devices=jax.devices()[:1])
  batch = sharding.make_global_batch(
      {"image": np.ones((2, 3)), "frame_id": np.asarray([b"a", b"b"]), "n": np.asarray(3)},
      mesh)
  assert set(batch) == {"image", "n"}  # Bytes stay on the host.
  assert batch["image"].shape == (2, 3) and batch["image"].sharding.spec == P("data")


def test_create_sharded_init_has_the_default_compiles_bits():
  """The init's compiler options (`INIT_COMPILER_OPTIONS`: LLVM -O1 on CPU) change no bit."""
  from configs import omninocs  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import optim, train_state  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.models import registry  # pylint: disable=g-import-not-at-top
  config = omninocs.get_config("tiny")
  model = registry.build_model(config)
  tx, _ = optim.make_optimizer(config)
  init_fn = train_state._state_init_fn(config, model, tx)  # pylint: disable=protected-access
  key = jax.random.PRNGKey(config.seed)
  mesh = sharding.make_mesh([("data", 1)], devices=jax.devices()[:1])
  state, _ = sharding.create_sharded(init_fn, key, mesh=mesh)
  assert sharding.INIT_COMPILER_OPTIONS.get(jax.devices()[0].platform)  # Options in force.
  reference = jax.tree_util.tree_leaves_with_path(jax.jit(init_fn)(key))
  leaves = jax.tree_util.tree_leaves_with_path(state)
  assert len(leaves) == len(reference) > 100
  for (path, leaf), (_, ref) in zip(leaves, reference):
    np.testing.assert_array_equal(np.asarray(leaf), np.asarray(ref),
                                  err_msg=jax.tree_util.keystr(path))


@pytest.mark.slow
def test_sharded_step_equals_single_device_and_params_follow_rules(tmp_path):
  out = tmp_path / "step.json"
  run_worker(["step", str(out), json.dumps(MESH_2D), json.dumps(RULES)])
  result = json.loads(out.read_text())
  assert result["num_devices"] == 16
  np.testing.assert_allclose(result["losses"], result["single"]["losses"], rtol=1e-5)
  assert result["losses"][1] < result["losses"][0]
  state, ref = result["state"], result["single"]["state"]
  assert set(state) == set(ref)
  for name, leaf in state.items():
    np.testing.assert_allclose(leaf["value"], ref[name]["value"], rtol=1e-5, atol=1e-7,
                               err_msg=name)
  # Params and their Adam moments are sharded as the rules say; the rest replicated.
  mu = "opt_state/inner_states/trainable/inner_state/1/mu/"
  for prefix in ("params/", mu):
    assert state[prefix + "Dense_0/kernel"]["spec"] == [None, "model"]
    assert state[prefix + "Dense_0/kernel"]["shard_shape"] == [8, 4]  # (8, 16) / model=4.
    assert state[prefix + "Dense_0/bias"]["spec"] == ["model"]
    assert state[prefix + "Dense_1/kernel"]["spec"] == ["model", None]
    assert state[prefix + "Dense_1/kernel"]["shard_shape"] == [4, 4]
    assert state[prefix + "Dense_1/bias"]["spec"] == []
  assert state["params/backbone/kernel"]["spec"] == []
  assert not any(k.startswith(mu + "backbone") for k in state)  # Frozen: no Adam state.
  assert state["step"]["value"] == 2


@pytest.mark.slow
def test_check_batch_divisible_on_16_devices(tmp_path):
  code = (
      "from nocsformer_jax import sharding\n"
      "m = sharding.make_mesh([('data', -1)])\n"
      "assert sharding.check_batch_divisible(128, m) == 128\n"
      "try:\n"
      "  sharding.check_batch_divisible(12, m)\n"
      "except ValueError as e:\n"
      "  assert 'batch_size=12' in str(e) and '16 batch shards' in str(e), e\n"
      "else:\n"
      "  raise SystemExit('no error')\n"
      "m2 = sharding.make_mesh([('data', -1), ('model', 8)])\n"
      "assert sharding.check_batch_divisible(2, m2) == 2\n"
      "# Two pretend hosts of 8 devices each: the batch must be split between them.\n"
      "host = lambda d: d.id // 8\n"
      "sharding.check_process_batch_layout(16, m2, process_of=host)\n"
      "for axes in ([('data', 1), ('model', 16)], [('model', 2), ('data', 8)]):\n"
      "  try:\n"
      "    sharding.check_process_batch_layout(16, sharding.make_mesh(axes), process_of=host)\n"
      "  except ValueError as e:\n"
      "    assert 'process 0 holds 16 of the 16 batch rows' in str(e), e\n"
      "  else:\n"
      "    raise SystemExit(f'no error for {axes}')\n"
      "print('ok')\n")
  proc = subprocess.run([sys.executable, "-c", code], env=worker_env(16), cwd=ROOT,
                        capture_output=True, text=True, timeout=120)
  assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-3000:]


@pytest.mark.slow
def test_two_processes_match_one_process(tmp_path):
  single, multi = tmp_path / "single.json", tmp_path / "multi.json"
  run_worker(["step", str(single), json.dumps([["data", -1]]), "[]"])
  cmd = [sys.executable, str(ROOT / "launch" / "local_multiprocess.py"), "--num_processes=2",
         "--devices_per_process=8", "--timeout=240", "--init_timeout=60", "--",
         sys.executable, str(WORKER), "step", str(multi), json.dumps([["data", -1]]), "[]",
         "--multihost"]
  proc = subprocess.run(cmd, env=worker_env(8), cwd=ROOT, capture_output=True, text=True,
                        timeout=300)
  assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
  a, b = json.loads(single.read_text()), json.loads(multi.read_text())
  assert (a["num_devices"], a["num_processes"]) == (16, 1)
  assert (b["num_devices"], b["num_processes"]) == (16, 2)
  np.testing.assert_allclose(b["losses"], a["losses"], rtol=1e-5)
