"""Tests of nocsformer_jax.checkpointing (Orbax manager wrapper, init_from hook)."""

import functools
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax import checkpointing
from nocsformer_jax import optim
from nocsformer_jax import sharding
from nocsformer_jax import train_state

import subprocesses  # tests/helpers (conftest.py puts it on the path)
import tiny_sharded_worker

ROOT = subprocesses.ROOT


def _state():
  tx, _ = optim.make_optimizer(tiny_sharded_worker.config())
  params = tiny_sharded_worker.TinyModel().init(jax.random.PRNGKey(0), jnp.zeros((1, 6)))
  return train_state.initial_state(params["params"], tx, jax.random.PRNGKey(3)), tx


def _assert_trees_equal(a, b):
  assert jax.tree.structure(a) == jax.tree.structure(b)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_keep_n_and_resume_latest(tmp_path):
  state, tx = _state()
  grads = jax.tree.map(jnp.ones_like, state.params)
  step_fn = jax.jit(functools.partial(train_state.apply_gradients, tx=tx))
  ckpt = checkpointing.Checkpointer(tmp_path, save_every=2, keep=2)
  assert ckpt.restore(jax.eval_shape(lambda: state)) is None  # Fresh workdir.
  saved = {}
  for step in range(1, 8):
    state = step_fn(state, grads)
    if ckpt.save(step, state, {"examples_seen": np.int64(16 * step)}):
      saved[step] = state
  assert sorted(saved) == [2, 4, 6]
  assert ckpt.save(7, state, {"examples_seen": 112}, force=True)  # The final step.
  saved[7] = state
  assert not ckpt.save(7, state, force=True)  # Already there.
  ckpt.close()
  assert (tmp_path / "checkpoints").is_dir()

  # A new manager on the same workdir resumes from the latest step by itself.
  ckpt = checkpointing.Checkpointer(tmp_path, save_every=2, keep=2)
  assert ckpt.all_steps() == [6, 7]  # keep = 2.
  abstract = jax.eval_shape(lambda: state)
  restored, input_state = ckpt.restore(abstract)
  _assert_trees_equal(restored, saved[7])
  assert isinstance(restored, train_state.TrainState) and int(restored.step) == 7
  assert input_state == {"examples_seen": 112}
  restored, input_state = ckpt.restore(abstract, step=6)
  _assert_trees_equal(restored, saved[6])
  assert input_state == {"examples_seen": 96}
  ckpt.close()


def test_a_relative_workdir_is_taken_from_the_current_folder(tmp_path, monkeypatch):
  # Orbax refuses relative paths; the quick start passes one (--workdir=workdir/synthetic).
  state, _ = _state()
  monkeypatch.chdir(tmp_path)
  ckpt = checkpointing.Checkpointer("runs/a", save_every=1)
  assert ckpt.save(1, state, {"examples_seen": 8})
  ckpt.close()
  assert (tmp_path / "runs" / "a" / "checkpoints" / "1").is_dir()
  monkeypatch.chdir(tmp_path / "runs")  # Another folder, another relative path, same run.
  ckpt = checkpointing.Checkpointer("a", read_only=True)
  restored, input_state = ckpt.restore(jax.eval_shape(lambda: state))
  ckpt.close()
  _assert_trees_equal(restored, state)
  assert input_state == {"examples_seen": 8}


def test_write_text_atomic_keeps_the_old_text_when_the_write_dies(tmp_path, monkeypatch):
  path = tmp_path / "metrics.jsonl"
  checkpointing.write_text_atomic(path, "step 1\n")
  checkpointing.write_text_atomic(path, "step 1\nstep 2\n")
  assert path.read_text() == "step 1\nstep 2\n"
  path_type = type(checkpointing.workdir_path(path))
  write_text = path_type.write_text

  class Killed(Exception):
    pass

  def killed_halfway(self, text, *args, **kwargs):  # The process dies mid-write.
    write_text(self, text[:4], *args, **kwargs)
    raise Killed

  monkeypatch.setattr(path_type, "write_text", killed_halfway)
  with pytest.raises(Killed):
    checkpointing.write_text_atomic(path, "step 1\nstep 2\nstep 3\n")
  monkeypatch.undo()
  assert path.read_text() == "step 1\nstep 2\n"  # The history is intact.


@pytest.mark.slow
def test_killed_save_leaves_only_finalized_steps(tmp_path):
  proc = subprocess.run([sys.executable, str(subprocesses.WORKER), "save_and_die",
                         str(tmp_path)], env=subprocesses.worker_env(1), cwd=ROOT,
                        capture_output=True, text=True, timeout=180)
  assert proc.returncode == -9, proc.stderr[-3000:]  # SIGKILL.
  ckpt_dir = tmp_path / "checkpoints"
  # The kill came while step 2 was being written (or, at worst, just after).
  assert any(p.name.startswith("2") for p in ckpt_dir.iterdir()), list(ckpt_dir.iterdir())
  # A leftover of a save interrupted earlier, as Orbax names its temporary dirs.
  junk = tmp_path / "checkpoints" / "3.orbax-checkpoint-tmp"
  junk.mkdir(parents=True)
  (junk / "garbage").write_text("partial")
  ckpt = checkpointing.Checkpointer(tmp_path, save_every=1, keep=5)
  steps = ckpt.all_steps()
  assert 1 in steps and 3 not in steps and set(steps) <= {1, 2}
  assert not junk.exists()  # Temporary dirs are cleaned up when the manager opens.
  small = {"w": jax.ShapeDtypeStruct((4,), jnp.float32)}
  restored, input_state = ckpt.restore(small, step=1)
  np.testing.assert_array_equal(restored["w"], np.ones(4))
  assert input_state == {"pos": 1}
  if 2 in steps:  # Only if the write had finished before the kill: then it is whole.
    big = dict(small, big=jax.ShapeDtypeStruct((16, 1024, 1024), jnp.float32))
    assert float(ckpt.restore(big, step=2)[0]["big"].sum()) == 16 * 1024 * 1024
  ckpt.close()


# A failed TensorStore read leaves un-awaited coroutines that are collected later, as
# "Exception ignored" warnings in whichever test runs next: these run in a fresh process.
def _in_fresh_process(body: str, *args) -> None:
  code = (f"import sys; sys.path[:0] = [{str(ROOT / 'tests')!r}, "
          f"{str(ROOT / 'tests' / 'helpers')!r}]; import checkpointing_test as t; "
          f"t.{body}(*{args!r})")
  proc = subprocess.run([sys.executable, "-c", code], env=subprocesses.worker_env(1),
                        cwd=ROOT, capture_output=True, text=True, timeout=180)
  assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["truncate_arrays", "drop_metadata", "truncate_input"])
def test_unreadable_latest_step_falls_back_and_is_set_aside(tmp_path, damage):
  _in_fresh_process("_unreadable_latest_step_body", str(tmp_path), damage)


@pytest.mark.slow
def test_restore_of_another_models_state_names_the_step(tmp_path):
  _in_fresh_process("_another_models_state_body", str(tmp_path))


def _unreadable_latest_step_body(tmp_path, damage):
  tmp_path = pathlib.Path(tmp_path)
  state, tx = _state()
  grads = jax.tree.map(jnp.ones_like, state.params)
  step_fn = jax.jit(functools.partial(train_state.apply_gradients, tx=tx))
  ckpt = checkpointing.Checkpointer(tmp_path, save_every=1, keep=3, async_save=False)
  saved = {}
  for step in (1, 2):
    state = step_fn(state, grads)
    ckpt.save(step, state, {"examples": 8 * step})
    saved[step] = state
  ckpt.close()
  latest = tmp_path / "checkpoints" / "2"
  if damage == "truncate_arrays":
    files = [f for f in (latest / "state").rglob("*") if f.is_file() and "/d/" in str(f)]
    assert files
    for f in files:
      f.write_bytes(b"")
  elif damage == "drop_metadata":
    (latest / "state" / "_METADATA").unlink()
  else:
    for f in (latest / "input").iterdir():
      if f.is_file():
        f.write_text("{")

  abstract = jax.eval_shape(lambda: state)
  reader = checkpointing.Checkpointer(tmp_path, save_every=0, keep=None, read_only=True)
  with pytest.raises(checkpointing.CheckpointError, match=r"checkpoints/2 cannot be restored"):
    reader.restore(abstract, step=2)  # An explicit step does not fall back.
  restored, input_state = reader.restore(abstract)  # Read-only: falls back, moves nothing.
  _assert_trees_equal(restored, saved[1])
  assert input_state == {"examples": 8} and latest.exists()
  reader.close()

  ckpt = checkpointing.Checkpointer(tmp_path, save_every=1, keep=3, async_save=False)
  restored, _ = ckpt.restore(abstract)
  _assert_trees_equal(restored, saved[1])
  assert ckpt.all_steps() == [1]
  assert (tmp_path / "checkpoints" / "2.unreadable").is_dir()  # Kept for inspection.
  assert ckpt.save(2, saved[2], {"examples": 16})  # The step can be saved anew.
  ckpt.close()
  reader = checkpointing.Checkpointer(tmp_path, read_only=True)
  again, _ = reader.restore(abstract)
  _assert_trees_equal(again, saved[2])
  reader.close()


def _another_models_state_body(tmp_path):
  tmp_path = pathlib.Path(tmp_path)
  state, _ = _state()
  ckpt = checkpointing.Checkpointer(tmp_path, async_save=False)
  ckpt.save(1, state, {}, force=True)
  ckpt.close()
  other = jax.eval_shape(lambda: state.replace(
      params=jax.tree.map(lambda x: jnp.zeros(x.shape + (2,), x.dtype), state.params)))
  reader = checkpointing.Checkpointer(tmp_path, read_only=True)
  with pytest.raises(checkpointing.CheckpointError, match="no readable checkpoint.*checkpoints/1"):
    reader.restore(other)
  reader.close()


@pytest.mark.slow
def test_restore_on_one_device_a_checkpoint_saved_on_16(tmp_path):
  values = tmp_path / "saved.npz"
  subprocesses.run_worker(["save", str(tmp_path), str(values),
                            '[["data", 4], ["model", 4]]',
                            '[["Dense_0/kernel$", [null, "model"]]]'])
  saved = dict(np.load(values))
  mesh = sharding.make_mesh([("data", 1)], devices=jax.devices()[:1])
  abstract, _ = sharding.sharded_abstract(lambda: _state()[0], mesh=mesh)
  ckpt = checkpointing.Checkpointer(tmp_path)
  restored, input_state = ckpt.restore(abstract)
  ckpt.close()
  assert input_state == {"examples_seen": 32}
  flat = {optim.path_to_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(restored)[0]}
  assert set(flat) == set(saved)
  for name, x in flat.items():
    assert x.sharding.device_set == {jax.devices()[0]}, name
    np.testing.assert_array_equal(np.asarray(x), saved[name], err_msg=name)
  assert int(restored.step) == 2
  # The params alone (what the eval loop and the predictor read), onto the same device.
  params, step = checkpointing.restore_params(tmp_path, abstract.params)
  assert step == 2
  _assert_trees_equal(params, restored.params)


def test_restore_params_reads_only_the_params_of_a_saved_train_state(tmp_path):
  state, tx = _state()
  state = train_state.apply_gradients(state, jax.tree.map(jnp.ones_like, state.params), tx)
  ckpt = checkpointing.Checkpointer(tmp_path, async_save=False)  # As the train loop saves.
  ckpt.save(3, state, {"examples": 6}, force=True)
  ckpt.save(5, state.replace(params=jax.tree.map(lambda x: x + 1, state.params)), {},
            force=True)
  ckpt.close()
  mesh = sharding.make_mesh([("data", 1)], devices=jax.devices()[:1])
  on_mesh = lambda tree: sharding.abstract_with_shardings(tree, sharding.tree_shardings(tree, mesh))
  abstract = on_mesh(state.params)
  params, step = checkpointing.restore_params(tmp_path, abstract, 3)
  assert step == 3
  _assert_trees_equal(params, state.params)
  for leaf in jax.tree.leaves(params):
    assert leaf.sharding.device_set == {jax.devices()[0]}
  latest, step = checkpointing.restore_params(tmp_path, abstract)  # None: the latest.
  assert step == 5
  _assert_trees_equal(latest, jax.tree.map(lambda x: x + 1, state.params))
  # Another model's params: a leaf missing or one too many names the step.
  missing = dict(state.params)
  missing.pop(sorted(missing)[0])
  extra = {**state.params, "Dense_9": {"kernel": jnp.zeros((2, 2))}}
  for other, message in ((missing, "unexpected"), (extra, "missing.*Dense_9/kernel")):
    with pytest.raises(checkpointing.CheckpointError, match=f"checkpoints/3 holds the params "
                       f"of another model.*{message}"):
      checkpointing.restore_params(tmp_path, on_mesh(other), 3)


def test_saved_step_names_a_missing_checkpoint(tmp_path):
  with pytest.raises(checkpointing.MissingCheckpointError, match="no checkpoint in"):
    checkpointing.saved_step(tmp_path)
  state, _ = _state()
  ckpt = checkpointing.Checkpointer(tmp_path, async_save=False)
  ckpt.save(2, state, {}, force=True)
  ckpt.close()
  assert checkpointing.saved_step(tmp_path) == checkpointing.saved_step(tmp_path, 2) == 2
  with pytest.raises(FileNotFoundError, match=r"no checkpoint for step 3 .*saved steps: \[2\]"):
    checkpointing.saved_step(tmp_path, 3)
  with pytest.raises(checkpointing.MissingCheckpointError):
    checkpointing.restore_params(tmp_path, jax.eval_shape(lambda: state.params), 3)
