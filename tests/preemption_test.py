"""Training that survives its machines: preemption notices, failed writes, a process that dies.

Each stopped run is resumed by the same call (or command) and must end exactly as an
uninterrupted run: the losses of metrics.jsonl and the params bit for bit.
"""

import errno
import json
import os
import pathlib
import random
import signal
import subprocess
import sys
import tempfile

import jax
import numpy as np
import pytest
from etils import epath

from nocsformer_jax import checkpointing
from nocsformer_jax import eval_loop
from nocsformer_jax import preemption
from nocsformer_jax import sharding
from nocsformer_jax import train
from nocsformer_jax import train_state
from nocsformer_jax.models import registry

import signal_at_step  # tests/helpers (conftest.py puts it on the path)

REPO = pathlib.Path(__file__).resolve().parents[1]
SIGNAL_AT_STEP = REPO / "tests" / "helpers" / "signal_at_step.py"
# Every logged key but the speed, which no two runs share.
_TIMED = ("steps_per_sec",)


def _losses(workdir) -> list[dict]:
  lines = (pathlib.Path(workdir) / "metrics.jsonl").read_text().splitlines()
  return [{k: v for k, v in json.loads(line).items() if k not in _TIMED} for line in lines]


def _params(config, workdir, step):
  model = registry.build_model(config)
  mesh = sharding.make_mesh(config.mesh)
  abstract, _ = train_state.abstract_params(config, model, mesh)
  params, _ = checkpointing.restore_params(workdir, abstract, step)
  return jax.device_get(params)


def _assert_same_run(config, straight, resumed):
  assert _losses(resumed) == _losses(straight)  # Exact: floats as JSON wrote them.
  a = _params(config, straight, config.total_steps)
  b = _params(config, resumed, config.total_steps)
  assert jax.tree.structure(a) == jax.tree.structure(b)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(x, y)


def _config(tiny_config):
  # Logs every 3 steps, saves every 2: a stop between them must carry the unlogged steps.
  tiny_config.total_steps, tiny_config.ckpt_steps, tiny_config.log_train_steps = 6, 2, 3
  return tiny_config


def _failing_write_text(monkeypatch, fails):
  """`epath` writes (Orbax's JSON items, metrics.jsonl) raise ENOSPC where `fails(path)`."""
  cls = type(epath.Path("/"))
  write_text = cls.write_text

  def write(self, *args, **kwargs):
    if fails(str(self)):
      raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))
    return write_text(self, *args, **kwargs)

  monkeypatch.setattr(cls, "write_text", write)


@pytest.mark.slow
def test_one_process_stopped_by_sigterm_resumes_as_a_straight_run(tiny_config, tmp_path,
                                                                  monkeypatch):
  config = _config(tiny_config)
  train.train(config, str(tmp_path / "straight"))
  workdir = tmp_path / "stopped"
  previous_handler = signal.getsignal(signal.SIGTERM)

  # A preemption notice at a random step: the checkpoint of that step, whole, and the line.
  step = random.Random(0).randint(1, config.total_steps - 1)
  with monkeypatch.context() as patch:
    signal_at_step.signal_at(signal.SIGTERM, step, patch.setattr)
    with pytest.raises(preemption.Preempted, match=f"preempted at step {step}, checkpoint "
                       "saved; rerun the same command to resume"):
      train.train(config, str(workdir))
  assert signal.getsignal(signal.SIGTERM) == previous_handler  # Put back.
  assert checkpointing.saved_steps(workdir)[-1] == step

  # The same call again ends as the straight run.
  train.train(config, str(workdir))
  _assert_same_run(config, tmp_path / "straight", workdir)

  # --mode=eval: a notice stops it before a batch, without that step's eval_<step>.json (the
  # rerun evaluates the steps that have none).
  config.eval.baselines = False
  with pytest.raises(preemption.Preempted, match="preempted during an eval"):
    eval_loop.continuous_eval(config, str(workdir), stop=lambda: True)
  assert not list(workdir.glob("eval_*.json"))


def test_a_failed_metrics_write_names_the_file(tmp_path, monkeypatch):
  path = tmp_path / "metrics.jsonl"
  writer = train.JsonlWriter(path, enabled=True)
  writer.write(1, {"train/loss": 1.0})
  _failing_write_text(monkeypatch, lambda p: p.endswith("metrics.jsonl.tmp"))
  with pytest.raises(checkpointing.WriteError, match=r"writing .*/metrics.jsonl failed: "
                     r"OSError: \[Errno 28\] No space left on device"):
    writer.write(2, {"train/loss": 0.5})
  assert [json.loads(line)["step"] for line in path.read_text().splitlines()] == [1]


def test_a_failed_checkpoint_write_names_it_and_keeps_the_earlier_ones(tmp_path, monkeypatch):
  state = {"w": np.arange(4, dtype=np.float32)}
  ckpt = checkpointing.Checkpointer(tmp_path, keep=1)
  ckpt.save(1, state, {"examples": 2}, force=True)
  ckpt.wait_until_finished()
  with monkeypatch.context() as patch:
    _failing_write_text(patch, lambda path: "/checkpoints/2." in path)  # Step 2's files.
    ckpt.save(2, {"w": state["w"] + 1}, {"examples": 4}, force=True)
    with pytest.raises(checkpointing.WriteError, match=r"writing checkpoint .*/checkpoints/2 "
                       r"failed: .*\[Errno 28\] No space left on device"):
      ckpt.close()
  # Step 1 is kept (despite keep=1) and whole: what a rerun resumes from (the rerun removes
  # the leftover of step 2, checkpointing_test.test_killed_save_leaves_only_finalized_steps).
  reader = checkpointing.Checkpointer(tmp_path, read_only=True)
  assert reader.all_steps() == [1]
  restored, position = reader.restore(state)
  np.testing.assert_array_equal(restored["w"], state["w"])
  assert position == {"examples": 2}


def _two_processes(tiny_config, workdir, signals=(None, None), heartbeat_timeout=None):
  """Starts `main --mode=train` as 2 processes joined by jax.distributed (one CPU device
  each); `signals[i]`: `(SIGNAL, n)` for process i (tests/helpers/signal_at_step.py).
  Each process's stderr goes to a file beside the workdir (a pipe nobody reads would
  stall a process that logs more than its buffer)."""
  from launch import local_multiprocess  # pylint: disable=g-import-not-at-top
  port = local_multiprocess.free_port()
  flags = [f"--config={REPO}/configs/omninocs.py:tiny", f"--workdir={workdir}", "--mode=train",
           f"--config.data.name={tiny_config.data.name}",
           f"--config.data.data_dir={tiny_config.data.data_dir}",
           "--config.data.build_if_missing=False", "--config.multihost=True",
           f"--config.total_steps={tiny_config.total_steps}",
           f"--config.ckpt_steps={tiny_config.ckpt_steps}",
           f"--config.log_train_steps={tiny_config.log_train_steps}"]
  workdir = pathlib.Path(workdir)
  workdir.parent.mkdir(parents=True, exist_ok=True)
  procs = []
  for i, sig in enumerate(signals):
    env = local_multiprocess.child_env(i, 2, 1, port, init_timeout=60,
                                       heartbeat_timeout=heartbeat_timeout)
    env.update(TF_CPP_MIN_LOG_LEVEL="3", PYTHONPATH=str(REPO))
    command = ([sys.executable, str(SIGNAL_AT_STEP), sig[0], str(sig[1])] if sig else
               [sys.executable, "-m", "nocsformer_jax.main"])
    with tempfile.NamedTemporaryFile("w", dir=workdir.parent, prefix=f"{workdir.name}.p{i}.",
                                     suffix=".err", delete=False) as err:
      proc = subprocess.Popen(command + flags, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                              stderr=err)
    proc.log = pathlib.Path(err.name)
    procs.append(proc)
  return procs


def _finish(procs, timeout=900):
  """`[(exit status, stderr)]` of `procs`; a process that outlives `timeout` fails the test."""
  results = []
  try:
    for proc in procs:
      proc.wait(timeout=timeout)
      results.append((proc.returncode, proc.log.read_text(errors="replace")))
  finally:
    for proc in procs:
      if proc.poll() is None:
        proc.kill()
        proc.wait()
  return results


def _tails(results, chars=3000):
  return [f"exit {status}: ...{err[-chars:]}" for status, err in results]


@pytest.mark.slow
def test_a_notice_to_one_of_two_processes_stops_both_at_one_step(tiny_config, tmp_path):
  config = _config(tiny_config)
  straight, workdir = tmp_path / "straight", tmp_path / "stopped"
  results = _finish(_two_processes(config, straight))
  assert [status for status, _ in results] == [0, 0], _tails(results)
  # A notice (SIGTERM) to process 1 only, at its 2nd step: both stop after the same step,
  # save it, say so in one line and exit 75.
  results = _finish(_two_processes(config, workdir, signals=(None, ("TERM", 2))))
  assert [status for status, _ in results] == [preemption.PREEMPTED_EXIT_STATUS] * 2, \
      _tails(results)
  lines = [[line for line in err.splitlines() if "preempted at step" in line]
           for _, err in results]
  assert [len(found) for found in lines] == [1, 1], _tails(results)
  stopped = {int(found[0].split("preempted at step ")[1].split(",")[0]) for found in lines}
  assert len(stopped) == 1, lines
  stopped = stopped.pop()
  assert 2 <= stopped < config.total_steps
  assert checkpointing.saved_steps(workdir)[-1] == stopped
  # The same command again ends as the uninterrupted run.
  results = _finish(_two_processes(config, workdir))
  assert [status for status, _ in results] == [0, 0], _tails(results)
  _assert_same_run(config, straight, workdir)


@pytest.mark.slow
def test_a_process_that_dies_ends_the_other_within_the_heartbeat_timeout(tiny_config, tmp_path):
  # Process 1 dies (SIGKILL) at its 5th step: process 0 does not hang, it ends with JAX's
  # error within the heartbeat timeout, and the last checkpoint stays whole for a rerun.
  config = _config(tiny_config)
  config.total_steps = 10
  workdir = tmp_path / "killed"
  results = _finish(_two_processes(config, workdir, signals=(None, ("KILL", 5)),
                                   heartbeat_timeout=5))
  assert results[1][0] == -signal.SIGKILL
  assert results[0][0] not in (0, preemption.PREEMPTED_EXIT_STATUS), _tails(results)
  assert "another task died" in results[0][1], _tails(results)
  assert (checkpointing.saved_steps(workdir) or [0])[-1] < config.total_steps
