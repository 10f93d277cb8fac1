"""The training loop end to end on the tiny config and dataset.

Covers: metrics (TensorBoard + metrics.jsonl), checkpoints, the eval loop
picking up checkpoints written after it started, eval_<step>.json with the
SPEC §5 keys and the baselines, SIGKILL + restart == uninterrupted run, and
the non-finite-loss stop.
"""

import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import tensorflow as tf

from nocsformer_jax import checkpointing
from nocsformer_jax import config_checks
from nocsformer_jax import input_pipeline
from nocsformer_jax import preemption
from nocsformer_jax import train
from nocsformer_jax import visualization
from nocsformer_jax.input_pipeline import prepare

REPO = pathlib.Path(__file__).resolve().parents[1]

SPEC_KEYS = ("nocs_mae", "nocs_psnr", "mask_iou", "skipped", "ap3d@25", "ap3d@50",
             "ap3d_legacy@25", "ap3d_legacy@50", "iou3d_mean", "mATE", "mATE_3d", "mASE", "mAOE",
             "mATE_all_pairs", "mASE_all_pairs", "mAOE_all_pairs", "gravity_acc@1",
             "gravity_acc@5", "gravity_acc@90", "heading_acc@5", "heading_acc@10",
             "heading_acc@90", "per_category")
LOSS_TERMS = ("train/mask", "train/nocs", "train/nocs_ce", "train/nocs_l1", "train/ss",
              "train/size", "train/rot", "train/centroid", "train/pnp")


def _main_command(config, workdir, *extra):
  return [sys.executable, "-m", "nocsformer_jax.main", f"--config={REPO}/configs/omninocs.py:tiny",
          f"--config.data.name={config.data.name}", f"--config.data.data_dir={config.data.data_dir}",
          "--config.data.build_if_missing=False", f"--workdir={workdir}", *extra]


def _env():
  return dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3", JAX_PLATFORMS="cpu")


def _records(workdir):
  lines = (pathlib.Path(workdir) / "metrics.jsonl").read_text().splitlines()
  return [json.loads(line) for line in lines]


@pytest.mark.slow
def test_train_with_a_separate_eval_loop(tiny_config, tmp_path, monkeypatch):
  # The eval loop starts first, on an empty workdir, and must pick up the
  # checkpoints the training run writes afterwards. Both get the workdir
  # relative to the current folder, as the README's quick start does (Orbax
  # itself only takes absolute paths).
  monkeypatch.chdir(tmp_path.parent)
  relative = tmp_path.name
  evaluator = subprocess.Popen(_main_command(tiny_config, relative, "--mode=eval"),
                               cwd=tmp_path.parent, env=_env(), stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
  try:
    time.sleep(2)
    assert evaluator.poll() is None, evaluator.stderr.read()[-3000:]
    result = train.train(tiny_config, relative)
    _, err = evaluator.communicate(timeout=300)
  finally:
    if evaluator.poll() is None:
      evaluator.kill()
  assert evaluator.returncode == 0, err[-3000:]

  assert result["step"] == 4 and np.isfinite(result["train/loss"])
  records = _records(tmp_path)
  assert [r["step"] for r in records] == [1, 2, 3, 4]
  for record in records:
    for key in ("train/loss", "learning_rate", "steps_per_sec", *LOSS_TERMS):
      assert np.isfinite(record[key]), key
  # Linear warmup: the learning rate grows over the first steps.
  assert records[0]["learning_rate"] < records[-1]["learning_rate"]
  assert list(tmp_path.glob("events.out.tfevents.*"))  # TensorBoard.
  assert json.loads((tmp_path / checkpointing.CONFIG_FILE).read_text())["total_steps"] == 4
  assert checkpointing.Checkpointer(tmp_path, read_only=True).all_steps() == [2, 4]

  for step in (2, 4):
    metrics = json.loads((tmp_path / f"eval_{step}.json").read_text())
    assert metrics["step"] == step
    for key in SPEC_KEYS:
      assert key in metrics, key
    assert metrics["num_frames"] == 4  # The whole val split.
    assert list(metrics["baselines"]) == ["gt_category_mean", "gt_category_box_filling",
                                          "class_agnostic_mean"]
    for base in metrics["baselines"].values():
      assert 0 < base["mask_iou"] <= 1 and 0 <= base["nocs_mae"] < 1
    # Box filling predicts every pixel of the box, so every instance with a GT
    # mask is scored. The category-mean mask, thresholded at 0.5, can miss a
    # tiny object's few pixels (a last-bit change of the paste flipped one), so
    # it may skip a few, never most.
    baselines = metrics["baselines"]
    assert baselines["gt_category_box_filling"]["skipped"] == 0
    assert 0 <= baselines["gt_category_mean"]["skipped"] <= metrics["num_gt"] // 4
  figure = visualization.read_png(tmp_path / "eval_4_vis" / "000.png")
  assert figure.shape[0] >= visualization.PANEL_MIN_HEIGHT and figure.shape[1] > figure.shape[0]
  # The same figures in TensorBoard, next to the eval scalars.
  tags = set()
  for event_file in (tmp_path / "eval").glob("events.out.tfevents.*"):
    for record in tf.compat.v1.train.summary_iterator(str(event_file)):
      tags.update(v.tag for v in record.summary.value)
  assert "eval/vis_000" in tags and "eval/nocs_mae" in tags, sorted(tags)


def _wait_for_step(workdir, step, proc, timeout=300):
  deadline = time.time() + timeout
  while time.time() < deadline:
    if (pathlib.Path(workdir) / "checkpoints" / str(step)).is_dir():
      return
    if proc.poll() is not None:
      raise AssertionError(f"training exited ({proc.returncode}) before step {step}")
    time.sleep(0.05)
  raise AssertionError(f"no checkpoint {step} within {timeout}s")


@pytest.mark.slow
def test_sigkill_and_restart_ends_like_an_uninterrupted_run(tiny_config, tmp_path):
  flags = ("--mode=train", "--config.total_steps=6")
  straight, killed = tmp_path / "straight", tmp_path / "killed"
  subprocess.run(_main_command(tiny_config, straight, *flags), cwd=REPO, env=_env(), check=True,
                 capture_output=True, timeout=300)

  proc = subprocess.Popen(_main_command(tiny_config, killed, *flags), cwd=REPO, env=_env(),
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  try:
    _wait_for_step(killed, 4, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
  finally:
    if proc.poll() is None:
      proc.kill()
  assert proc.returncode == -signal.SIGKILL
  # The same command again resumes by itself from the last checkpoint.
  resumed = subprocess.run(_main_command(tiny_config, killed, *flags), cwd=REPO, env=_env(),
                           check=True, capture_output=True, text=True, timeout=300)
  # The terminal: a progress line (at most every 30 s, and the last step), and INFO lines
  # from the library only (absl's prefix names the file: none of Orbax's, TFDS's, clu's or JAX's).
  assert re.search(r"step 6/6  loss \d+\.\d{4}  \d+\.\d\d steps/s  ETA 0s",
                   resumed.stderr), resumed.stderr[-3000:]
  library_files = {p.name for p in (REPO / "nocsformer_jax").rglob("*.py")}
  info_files = set(re.findall(r"^I\d{4} [\d:.]+ +\d+ ([\w.]+):\d+\]", resumed.stderr,
                              re.MULTILINE))
  assert info_files and info_files <= library_files, info_files - library_files

  # Steps logged by the killed run after its checkpoint are not duplicated by the resume.
  logged = {name: [r["step"] for r in _records(d)]
            for name, d in (("straight", straight), ("killed", killed))}
  assert logged["killed"] == logged["straight"], logged
  final = {name: [r for r in _records(d) if r["step"] == 6][0]
           for name, d in (("straight", straight), ("killed", killed))}
  for key in ("train/loss", *LOSS_TERMS):
    np.testing.assert_allclose(final["killed"][key], final["straight"][key], rtol=1e-5,
                               err_msg=key)
  # Every checkpoint left behind is complete (restorable steps only).
  steps = checkpointing.Checkpointer(killed, read_only=True).all_steps()
  assert steps and max(steps) == 6
  assert not [p for p in (killed / "checkpoints").iterdir() if "tmp" in p.name]


@pytest.mark.slow
def test_non_finite_loss_stops_naming_the_step_and_keeps_good_checkpoints(tiny_config,
                                                                        tmp_path):
  # An absurd learning rate blows the parameters up after the first update.
  tiny_config.optim.learning_rate = 1e30
  tiny_config.optim.warmup_steps = 1
  tiny_config.ckpt_steps = 1
  with pytest.raises(train.NonFiniteLossError, match=r"non-finite loss at step (\d+)") as info:
    train.train(tiny_config, str(tmp_path))
  bad_step = int(re.search(r"step (\d+)", str(info.value)).group(1))
  assert bad_step >= 2
  steps = checkpointing.Checkpointer(tmp_path, read_only=True).all_steps()
  assert steps and max(steps) < bad_step


def test_a_pinned_dataset_version_must_be_the_prepared_one(tmp_path):
  import ml_collections  # pylint: disable=g-import-not-at-top
  assert input_pipeline.split_dataset_name("omninocs/synthetic:1.1.0") == ("omninocs", "synthetic", "1.1.0")
  assert input_pipeline.split_dataset_name("omninocs/all") == ("omninocs", "all", "")
  assert input_pipeline.split_dataset_name("mnist:3.0.1") == ("mnist", "", "3.0.1")
  info = tmp_path / "omninocs" / "synthetic" / "1.0.0" / "dataset_info.json"
  info.parent.mkdir(parents=True)
  info.write_text("{}")
  config = ml_collections.ConfigDict({"data": {
      "data_dir": str(tmp_path), "build_if_missing": False, "manual_dir": None}})
  for present in ("omninocs/synthetic", "omninocs/synthetic:1.0.0"):
    config.data.name = present
    input_pipeline.ensure_dataset(config)  # Prepared: returns without building.
  config.data.name = "omninocs/synthetic:1.1.0"
  with pytest.raises(config_checks.SetupError, match="synthetic:1.1.0 is not prepared"):
    input_pipeline.ensure_dataset(config)


def test_jsonl_writer_keeps_each_step_once_across_a_resume(tmp_path):
  path = tmp_path / "metrics.jsonl"
  path.write_text("".join(json.dumps({"step": k, "train/loss": 1.0 / k}) + "\n"
                          for k in range(1, 6)) + '{"step": 6, "trai')  # Cut by the kill.
  writer = train.JsonlWriter(path, enabled=True, resume_step=3)
  writer.write(4, {"train/loss": 0.5})
  assert [r["step"] for r in _records(tmp_path)] == [1, 2, 3, 4]
  assert _records(tmp_path)[-1]["train/loss"] == 0.5
  train.JsonlWriter(tmp_path / "off.jsonl", enabled=False).write(1, {"x": 1.0})
  assert not (tmp_path / "off.jsonl").exists()  # Non-chief processes write nothing.


def test_workdir_keeps_object_store_urls_and_makes_local_paths_absolute(tmp_path, monkeypatch):
  # pathlib would turn gs://bucket into gs:/bucket (a local folder named "gs:").
  assert str(checkpointing.workdir_path("gs://bucket/runs/a") / "config.json") == \
      "gs://bucket/runs/a/config.json"
  monkeypatch.chdir(tmp_path)
  assert str(checkpointing.workdir_path("runs/a")) == str(tmp_path / "runs" / "a")


def test_ensure_dataset_looks_where_tfds_reads(tmp_path, monkeypatch):
  import ml_collections  # pylint: disable=g-import-not-at-top
  info = tmp_path / "omninocs" / "synthetic" / "1.2.0" / "dataset_info.json"
  info.parent.mkdir(parents=True)
  info.write_text("{}")
  monkeypatch.setenv("TFDS_DATA_DIR", str(tmp_path))
  config = ml_collections.ConfigDict({"data": {
      "name": "omninocs/synthetic", "data_dir": None, "build_if_missing": False,
      "manual_dir": None}})
  input_pipeline.ensure_dataset(config)  # Found through $TFDS_DATA_DIR, as tfds.builder finds it.
  monkeypatch.setenv("TFDS_DATA_DIR", str(tmp_path / "elsewhere"))
  with pytest.raises(config_checks.SetupError, match="elsewhere"):
    input_pipeline.ensure_dataset(config)


def test_a_dataset_build_prints_one_line_and_reports_its_error(tmp_path, capfd):
  marker = tmp_path / "dataset_info.json"
  # Much output, as the builder's description and progress bars write: none of it reaches the
  # terminal, and the build does not stall on an unread pipe.
  script = (f"import pathlib, sys; sys.stdout.write('d' * 100_000); sys.stderr.write('x' * "
            f"2_000_000); pathlib.Path({str(marker)!r}).write_text('{{}}')")
  prepare._run_build("demo", [sys.executable, "-c", script], marker.exists, str(tmp_path))
  assert marker.exists()
  out, err = capfd.readouterr()
  assert "xxx" not in err and "ddd" not in out
  with pytest.raises(config_checks.SetupError, match=r"did not prepare demo"):
    prepare._run_build("demo", [sys.executable, "-c", "pass"], lambda: False, "d")
  failing = [sys.executable, "-c", "raise ValueError('no frames')"]
  with pytest.raises(config_checks.SetupError, match=r"building demo failed .*exited 1\): "
                     r"ValueError: no frames; its log: ") as failed:
    prepare._run_build("demo", failing, lambda: False, "d")
  log = pathlib.Path(str(failed.value).rsplit("its log: ", 1)[1])
  assert "Traceback" in log.read_text()  # The build's own log is kept for a failed build.
  log.unlink()


def test_a_notice_during_a_dataset_build_ends_it_and_keeps_nothing(tmp_path):
  # A build that would run a minute; SIGINT ends it (TFDS then removes its temporary folder).
  marker, ended = tmp_path / "dataset_info.json", tmp_path / "ended"
  script = ("import pathlib, time\ntry:\n  time.sleep(60)\nexcept KeyboardInterrupt:\n"
            f"  pathlib.Path({str(ended)!r}).write_text('SIGINT')\n  raise")
  polls = []
  with pytest.raises(preemption.Preempted, match="preempted while building demo, nothing of "
                     "it kept; rerun the same command"):
    prepare._run_build("demo", [sys.executable, "-c", script], marker.exists, str(tmp_path),
                       stop=lambda: polls.append(1) or len(polls) > 2)
  assert ended.read_text() == "SIGINT" and not marker.exists()  # Ended, not waited for.


@pytest.mark.slow
def test_a_first_run_that_cannot_start_says_why_in_one_line(tiny_config, tmp_path):
  # A workdir that is a file.
  a_file = tmp_path / "a_file"
  a_file.write_text("x")
  with pytest.raises(config_checks.SetupError, match="a_file exists and is not a directory"):
    train.run(tiny_config, str(a_file), mode="train")
  # A manual-data dataset that is not prepared, with no manual data given: before any build.
  config = tiny_config.copy_and_resolve_references()
  config.data.name, config.data.data_dir = "omninocs/kitti", str(tmp_path / "data")
  config.data.build_if_missing = True
  with pytest.raises(config_checks.SetupError, match=r"needs the OmniNOCS release: pass "
                     r"--config.data.manual_dir=MANUAL.*:synthetic needs no data"):
    train.run(config, str(tmp_path / "wd"), mode="train")
  config.data.manual_dir = str(tmp_path / "nothing_here")
  with pytest.raises(config_checks.SetupError, match=r"nothing_here/omninocs/ does not exist"):
    train.run(config, str(tmp_path / "wd"), mode="train")
  # A build that fails: its error line, not CalledProcessError.
  (tmp_path / "manual" / "omninocs").mkdir(parents=True)
  config.data.manual_dir = str(tmp_path / "manual")
  with pytest.raises(config_checks.SetupError, match=r"building omninocs/kitti failed .*exited 1\): "
                     r".*no metadata files for subsets \['kitti'\]"):
    train.run(config, str(tmp_path / "wd"), mode="train")
  assert not (tmp_path / "wd").exists()  # Nothing written by any of them.
  # The command line: one line, exit 2, no traceback.
  result = subprocess.run(
      [sys.executable, "-m", "nocsformer_jax.main", f"--config={REPO}/configs/omninocs.py:tiny",
       "--config.data.name=omninocs/kitti", f"--config.data.data_dir={tmp_path / 'data'}",
       f"--workdir={tmp_path / 'wd'}"], cwd=REPO, env=_env(), capture_output=True, text=True,
      timeout=120)
  assert result.returncode == 2 and "--config.data.manual_dir=MANUAL" in result.stderr
  assert "Traceback" not in result.stderr and not (tmp_path / "wd").exists()


@pytest.mark.slow
def test_resuming_with_another_model_fails_before_touching_the_workdir(tiny_config, tmp_path):
  # A workdir as a run leaves it: its config and a finalized checkpoint.
  saved = tiny_config.to_json_best_effort(indent=2)
  (tmp_path / checkpointing.CONFIG_FILE).write_text(saved)
  ckpt = checkpointing.Checkpointer(tmp_path, async_save=False)
  ckpt.save(2, {"w": np.zeros(3, np.float32)}, {"examples": 4}, force=True)
  ckpt.close()
  other = tiny_config.copy_and_resolve_references()
  other.model.nocs_head.width *= 2
  other.total_steps += 10  # Not state-defining: only logged.
  with pytest.raises(ValueError, match=r"another model.*model\.nocs_head\.width: 16 -> 32"):
    train.train(other, str(tmp_path))
  assert (tmp_path / checkpointing.CONFIG_FILE).read_text() == saved  # Still the run's own.
  changes = checkpointing.check_resume_config(tiny_config, saved, "w")
  assert changes == []
  longer = tiny_config.copy_and_resolve_references()
  longer.total_steps += 10
  assert checkpointing.check_resume_config(longer, saved, "w") == [
      f"total_steps: {tiny_config.total_steps} -> {tiny_config.total_steps + 10}"]
  # A model key the saved config predates (added to the code since): logged, not fatal.
  older = json.loads(saved)
  del older["model"]["box_geometry"]
  assert checkpointing.check_resume_config(tiny_config, json.dumps(older), "w") == [
      f"model.box_geometry: '<absent>' -> {tiny_config.model.box_geometry!r}"]


@pytest.mark.slow
def test_config_values_no_run_can_use_are_refused_before_the_workdir(tiny_config, tmp_path):
  config_checks.check_config(tiny_config)  # The shipped variants pass.
  bad = tiny_config.copy_and_resolve_references()
  bad.batch_size, bad.total_steps, bad.input.image_size = 0, -1, 50
  bad.data.nocs_normalization = "unit_cube"
  bad.optim.learning_rate = -1.0
  with pytest.raises(config_checks.ConfigError) as raised:
    train.run(bad, str(tmp_path / "wd"), mode="train")
  message = str(raised.value)
  assert "config.batch_size=0 must be a positive integer" in message
  assert "config.total_steps=-1 must be an integer >= 0" in message
  assert "config.input.image_size=50 must be a positive multiple of the 14-pixel patch" in message
  assert "config.data.nocs_normalization='unit_cube' must be one of ('auto'" in message
  assert "config.optim.learning_rate=-1.0 must be finite and >= 0" in message
  assert not (tmp_path / "wd").exists()
  result = subprocess.run(_main_command(tiny_config, tmp_path / "wd2", "--config.batch_size=-2"),
                          cwd=REPO, env=_env(), capture_output=True, text=True, timeout=120)
  assert result.returncode == 2 and "config.batch_size=-2" in result.stderr, result.stderr[-2000:]
  assert "Traceback" not in result.stderr and not (tmp_path / "wd2").exists()


@pytest.fixture(scope="module")
def per_axis_data_dir(tmp_path_factory) -> str:
  """`omninocs/synthetic_tiny_per_axis`: the tiny dataset's scenes with per-axis NOCS maps."""
  from nocsformer_jax.tfds.omninocs import omninocs_dataset_builder as ob  # pylint: disable=g-import-not-at-top
  out = tmp_path_factory.mktemp("tfds_per_axis")
  config = ob.OmniNocsConfig(name="synthetic_tiny_per_axis", synthetic=True,
                             synthetic_frames={"train": 4, "val": 2},
                             synthetic_image_size=(48, 64), synthetic_normalization="per_axis")
  ob.Builder(config=config, data_dir=str(out)).download_and_prepare(
      download_dir=str(out / "downloads"))
  return str(out)


@pytest.mark.slow
def test_auto_normalization_trains_with_the_datasets_own_convention(
    tiny_config, per_axis_data_dir, tmp_path):
  # The tiny dataset is diagonal: "auto" resolves to it (no training needed to show that).
  tiny_config.data.nocs_normalization = "auto"
  tiny_config.data.map_alignment = "auto"
  resolved = input_pipeline.with_data_conventions(tiny_config)
  assert resolved.data.nocs_normalization == "diagonal"
  assert resolved.data.map_alignment == "block"  # Downscale-1 maps: recorded "block".
  # Its per-axis twin trains (losses and the eval's localization read per-axis NOCS).
  tiny_config.data.name = "omninocs/synthetic_tiny_per_axis"
  tiny_config.data.data_dir = per_axis_data_dir
  tiny_config.total_steps = 1
  train.train(tiny_config, str(tmp_path))
  saved = json.loads((tmp_path / checkpointing.CONFIG_FILE).read_text())
  # What the predictor and later evals rebuild the model with.
  assert saved["data"]["nocs_normalization"] == "per_axis"
  assert saved["data"]["map_alignment"] == "block"
  assert tiny_config.data.nocs_normalization == "auto"  # The caller's config is not changed.


@pytest.mark.slow
def test_an_explicit_normalization_that_contradicts_the_data_stops_before_training(
    tiny_config, per_axis_data_dir, tmp_path):
  tiny_config.data.name = "omninocs/synthetic_tiny_per_axis"
  tiny_config.data.data_dir = per_axis_data_dir
  tiny_config.data.nocs_normalization = "diagonal"
  with pytest.raises(ValueError, match="'diagonal' contradicts dataset "
                     "omninocs/synthetic_tiny_per_axis.*measured 'per_axis'"):
    train.train(tiny_config, str(tmp_path))
  assert not (tmp_path / checkpointing.CONFIG_FILE).exists()
  assert not (tmp_path / "checkpoints").exists()
