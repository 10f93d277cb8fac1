"""Benchmark `main`'s train loop with glibc malloc on 4 KiB pages and on transparent huge pages
(`GLIBC_TUNABLES=glibc.malloc.hugetlb=1` in the training process's environment; glibc 2.35+,
THP in `madvise` or `always` mode).

  python bench/huge_pages.py [--config=configs/omninocs.py:synthetic] [--data_dir=DIR]
      [--steps=200] [--skip=20] [--repeats=2] [--json=FILE] [--quick]

The tunable is read when a process starts, so every run is a fresh
`python -m nocsformer_jax.main --mode=train` process, in the order off, on, on, off, off, on,
... (a drift of the machine's speed then falls on both alike). From each: the wall time, the
median steps/s of the logged windows after step `--skip` (from `metrics.jsonl`), and the
child's CPU user / system seconds and minor page faults (its rusage, from `os.wait4`). The
dataset is built once before the runs (not timed). Ratio: the median steps/s on / off.

--quick: the `tiny` config on an 8-frame synthetic dataset built into a temporary folder, 6
steps, one run each (it only shows that the script works).
"""

import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time
import types

from absl import flags

import benchlib


def define_flags() -> types.SimpleNamespace:
  return types.SimpleNamespace(
      config=flags.DEFINE_string("config", "configs/omninocs.py:synthetic", "Config file[:ARG]."),
      data_dir=flags.DEFINE_string("data_dir", None, "TFDS data_dir (default: the config's)."),
      steps=flags.DEFINE_integer("steps", 200, "Training steps of each run."),
      skip=flags.DEFINE_integer("skip", 20, "Windows up to this step are not counted."),
      repeats=flags.DEFINE_integer("repeats", 2, "Runs per setting."),
      json=flags.DEFINE_string("json", None, "Write the results here."),
      quick=flags.DEFINE_bool("quick", False, "The tiny config, 6 steps, one run each (tests)."))


def timed_run(command: list[str], workdir: pathlib.Path, skip: int, huge_pages: bool) -> dict:
  """One training process: wall, steps/s after `skip`, its CPU seconds and page faults.

  glibc reads the tunable when the process starts: it is set in the child's environment.
  """
  env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
  env.update(JAX_PLATFORMS="cpu", TF_CPP_MIN_LOG_LEVEL="3")
  if huge_pages:
    env["GLIBC_TUNABLES"] = benchlib.HUGE_PAGES_TUNABLE
  log = workdir.parent / f"{workdir.name}.log"
  start = time.perf_counter()
  with open(log, "w") as out:
    proc = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, cwd=benchlib.REPO,
                            env=env)
    _, status, usage = os.wait4(proc.pid, 0)
  wall = time.perf_counter() - start
  proc.returncode = os.waitstatus_to_exitcode(status)
  if proc.returncode != 0:
    raise RuntimeError(f"{' '.join(command)} exited {proc.returncode}:\n"
                       f"{log.read_text()[-3000:]}")
  records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
  rates = [r["steps_per_sec"] for r in records if r["step"] > skip]
  applied = huge_pages and not benchlib.huge_pages_unsupported()
  return {"wall_s": wall, "steps_per_s": statistics.median(rates), "windows": len(rates),
          "user_s": usage.ru_utime, "sys_s": usage.ru_stime, "minor_faults": usage.ru_minflt,
          "max_rss_mb": usage.ru_maxrss / 1024, "applied": applied}


def main(args):
  if args.quick:
    args.config, args.steps, args.skip, args.repeats = "configs/omninocs.py:tiny", 6, 2, 1
  benchlib.add_repo_to_path()
  with tempfile.TemporaryDirectory() as tmp:
    overrides = [f"--config.total_steps={args.steps}", f"--config.ckpt_steps={10 * args.steps}"]
    if args.quick:
      # The tests' tiny dataset: train 8 / val 4 frames at 48x64.
      name = benchlib.build_synthetic_dataset(f"{tmp}/data", "synthetic_tiny",
                                              {"train": 8, "val": 4}, (48, 64))
      overrides += [f"--config.data.name={name}", f"--config.data.data_dir={tmp}/data",
                    "--config.data.build_if_missing=False"]
    else:
      from nocsformer_jax import input_pipeline  # pylint: disable=g-import-not-at-top
      config = benchlib.load_config(args.config)
      if args.data_dir:
        config.data.data_dir = args.data_dir
        overrides.append(f"--config.data.data_dir={args.data_dir}")
      input_pipeline.ensure_dataset(config)  # Built before, not timed.
    config_path, _, config_arg = args.config.partition(":")
    config_flag = f"--config={benchlib.REPO / config_path}" + (f":{config_arg}" if config_arg else "")
    order = [("off", "on"), ("on", "off")]
    runs = {"off": [], "on": []}
    for i in range(args.repeats):
      for mode in order[i % 2]:
        workdir = pathlib.Path(tmp) / f"{mode}{i}"
        command = [sys.executable, "-m", "nocsformer_jax.main", config_flag, f"--workdir={workdir}",
                   "--mode=train", *overrides]
        runs[mode].append(timed_run(command, workdir, args.skip, huge_pages=mode == "on"))
        print(f"{mode} run {i}: {runs[mode][-1]}", flush=True)
  keys = ("wall_s", "steps_per_s", "user_s", "sys_s", "minor_faults", "max_rss_mb")
  summary = {mode: {k: statistics.median(r[k] for r in rs) for k in keys}
             for mode, rs in runs.items()}
  rows = [{"huge pages": mode, **summary[mode], "runs": len(runs[mode])} for mode in ("off", "on")]
  ratio = summary["on"]["steps_per_s"] / summary["off"]["steps_per_s"]
  benchlib.print_table(rows, title=f"main --mode=train, {args.config}, {args.steps} steps "
                       f"(medians; steps/s after step {args.skip}); steps/s on / off = {ratio:.3f}")
  result = {"config": args.config, "steps": args.steps, "runs": runs, "summary": summary,
            "ratio": ratio, "applied": all(r["applied"] for r in runs["on"]),
            "machine": benchlib.machine_info()}
  benchlib.write_json(args.json, result)
  return result


if __name__ == "__main__":
  benchlib.run(main, define_flags)
