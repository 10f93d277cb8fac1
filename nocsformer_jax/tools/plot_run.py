r"""Learning curves of a run as PNGs: train losses and every eval metric vs step.

  python -m nocsformer_jax.tools.plot_run WORKDIR [--out=DIR] [--smooth=10]

Reads `WORKDIR/metrics.jsonl` (the trainer's rows: `train/<term>` per logged
step) and every `WORKDIR/eval_<step>.json` (the eval loop's, or the main job's
final eval), and writes into `WORKDIR/plots/` (or `--out`):

  train_losses.png   one panel per loss term (`train/*`, raw and a centred
                     mean over `--smooth` rows), the total first
  eval_metrics.png   one panel per scalar eval metric, the model's value at
                     each evaluated step; the non-learned baselines of the same
                     file (`baselines`) as dashed lines
  attribution.png    when the eval files carry the oracle attribution
                     (`eval.attribution`): one panel per attribution column,
                     one line per oracle, so the gap each quantity leaves can be
                     followed over training

With a single eval file the metric panels are single points (and the dashed
baselines): still the comparison a reader wants. Prints the files written.
"""

import json
import math
import pathlib
import re
import sys
import types
from typing import Any

from absl import flags
import numpy as np

from nocsformer_jax import cli

_EVAL_FILE = re.compile(r"^eval_(\d+)\.json$")
# Bookkeeping entries of an eval file that are not metrics.
_NOT_METRICS = {"step", "eval_seconds", "skipped", "num_frames", "num_gt", "num_pred",
                "num_pairs"}
# The paper's headline metrics first, in this order; the rest alphabetically.
_FIRST = ("nocs_mae", "nocs_psnr", "mask_iou", "ap3d@25", "ap3d@50", "iou3d_mean", "mATE",
          "mASE", "mAOE")
_LOWER_IS_BETTER = re.compile(r"(mae|^mA[TSO]E)")  # nocs_mae, depth_log_mae, mATE...
# Loss-term rows that are counts or schedules, not losses.
_NOT_LOSSES = {"train/num_instances", "train/grad_norm"}


class PlotError(ValueError):
  """A run folder with nothing to plot, or a file that cannot be read; names it."""


def read_train_rows(workdir: pathlib.Path) -> list[dict[str, Any]]:
  """Rows of `metrics.jsonl` (a torn last line, from a killed run, is skipped)."""
  path = workdir / "metrics.jsonl"
  if not path.exists():
    return []
  rows = []
  lines = path.read_text().splitlines()
  for number, line in enumerate(lines, 1):
    if not line.strip():
      continue
    try:
      rows.append(json.loads(line))
    except json.JSONDecodeError as e:
      if number == len(lines):  # The line a killed writer left half-written.
        continue
      raise PlotError(f"{path}:{number}: not JSON ({e})") from None
  return rows


def read_evals(workdir: pathlib.Path) -> list[tuple[int, dict[str, Any]]]:
  """`(step, eval dict)` of every `eval_<step>.json`, by step."""
  out = []
  for path in workdir.iterdir():
    match = _EVAL_FILE.match(path.name)
    if match:
      try:
        out.append((int(match.group(1)), json.loads(path.read_text())))
      except json.JSONDecodeError as e:
        raise PlotError(f"{path}: not JSON ({e})") from None
  return sorted(out, key=lambda item: item[0])


def scalar_metrics(result: dict[str, Any]) -> dict[str, float]:
  """The finite scalar metrics of one eval dict (per-category tables and counts left out)."""
  return {k: float(v) for k, v in result.items()
          if k not in _NOT_METRICS and isinstance(v, (int, float)) and not isinstance(v, bool)
          and math.isfinite(float(v))}


def running_mean(values: np.ndarray, window: int) -> np.ndarray:
  """Mean of a `window` of values centred on each index (fewer at the ends).

  Centred, not trailing: a trailing mean drawn at its last step lags a falling
  loss by half a window and reads as a loss higher than it is.
  """
  values = np.asarray(values, np.float64)
  if window <= 1 or len(values) == 0:
    return values
  cumsum = np.concatenate([[0.0], np.cumsum(values)])
  idx = np.arange(len(values))
  first = idx - (window - 1) // 2  # An even window reaches one further ahead than back.
  start, stop = np.maximum(first, 0), np.minimum(first + window, len(values))
  return (cumsum[stop] - cumsum[start]) / (stop - start)


def _pyplot():
  """matplotlib's pyplot on the file-only backend (imported late: `--help` stays light)."""
  import matplotlib  # pylint: disable=g-import-not-at-top
  matplotlib.use("Agg")
  from matplotlib import pyplot as plt  # pylint: disable=g-import-not-at-top
  return plt


def _panels(plt, n: int):
  """A figure of `n` panels, 4 to a row (the unused ones hidden), and those `n` axes."""
  cols = min(4, max(1, n))
  nrows = math.ceil(n / cols)
  fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 3 * nrows), squeeze=False)
  for ax in list(axes.flat)[n:]:
    ax.axis("off")
  return fig, list(axes.flat)[:n]


def _save(plt, fig, path: pathlib.Path, title: str) -> None:
  fig.suptitle(title)
  fig.tight_layout(rect=(0, 0, 1, 0.97))
  fig.savefig(path, dpi=80)
  plt.close(fig)


def _metric_order(name: str) -> tuple[int, str]:
  """Sort key: the paper's headline metrics first (`_FIRST`), the rest alphabetically."""
  return (_FIRST.index(name) if name in _FIRST else len(_FIRST), name)


def _panel_title(name: str) -> str:
  better = "closer to 0" if name == "depth_log_bias" else (
      "lower" if _LOWER_IS_BETTER.search(name) else "higher")
  return f"{name} ({better} is better)"


def plot_train(rows: list[dict[str, Any]], path: pathlib.Path, smooth: int) -> bool:
  """Writes the loss-term panels; False when there is no loss to plot."""
  terms = sorted({k for r in rows for k in r if k.startswith("train/")} - _NOT_LOSSES,
                 key=lambda k: (k != "train/loss", k))
  if not terms:
    return False
  plt = _pyplot()
  fig, axes = _panels(plt, len(terms))
  for ax, term in zip(axes, terms):
    pts = [(r["step"], r[term]) for r in rows if term in r and "step" in r]
    steps, values = (np.asarray(v, np.float64) for v in zip(*pts))
    ax.plot(steps, values, color="0.75", linewidth=0.8, label="logged")
    ax.plot(steps, running_mean(values, smooth), color="C0", label=f"mean of {smooth}")
    ax.set_title(term.removeprefix("train/"))
    ax.set_xlabel("step")
    if np.all(values > 0) and values.max() / max(values.min(), 1e-12) > 20:
      ax.set_yscale("log")
    ax.grid(alpha=0.3)
  axes[0].legend(fontsize=8)
  _save(plt, fig, path, "training losses (metrics.jsonl)")
  return True


def plot_evals(evals: list[tuple[int, dict[str, Any]]], path: pathlib.Path) -> bool:
  """Writes the eval-metric panels with dashed baselines; False without eval files."""
  series = [(step, scalar_metrics(result)) for step, result in evals]
  names = sorted({k for _, m in series for k in m}, key=_metric_order)
  if not names:
    return False
  baselines = evals[-1][1].get("baselines") or {}
  plt = _pyplot()
  fig, axes = _panels(plt, len(names))
  for ax, name in zip(axes, names):
    pts = [(step, m[name]) for step, m in series if name in m]
    steps, values = zip(*pts)
    ax.plot(steps, values, "o-", color="C0", label="model")
    for k, (baseline, result) in enumerate(sorted(baselines.items())):
      value = scalar_metrics(result).get(name) if isinstance(result, dict) else None
      if value is not None:
        ax.axhline(value, linestyle="--", color=f"C{k + 1}", label=baseline)
    ax.set_title(_panel_title(name), fontsize=10)
    ax.set_xlabel("step")
    ax.set_xlim(0, 1.05 * max(step for step, _ in series))
    ax.grid(alpha=0.3)
  axes[0].legend(fontsize=8)
  _save(plt, fig, path,
        f"eval metrics ({evals[-1][1].get('split', 'eval')} split; dashed: baselines)")
  return True


def attribution_series(evals: list[tuple[int, dict[str, Any]]]
                       ) -> dict[str, dict[str, list[tuple[int, float]]]]:
  """`{column: {oracle: [(step, value)]}}` of the eval files that carry an attribution."""
  series: dict[str, dict[str, list[tuple[int, float]]]] = {}
  for step, result in evals:
    for oracle, row in (result.get("attribution") or {}).items():
      for column, value in scalar_metrics(row).items():
        series.setdefault(column, {}).setdefault(oracle, []).append((step, value))
  return series


def plot_attribution(evals: list[tuple[int, dict[str, Any]]], path: pathlib.Path) -> bool:
  """Writes one panel per attribution column, a line per oracle; False without any."""
  series = attribution_series(evals)
  if not series:
    return False
  columns = sorted(series, key=_metric_order)
  plt = _pyplot()
  fig, axes = _panels(plt, len(columns))
  for ax, column in zip(axes, columns):
    oracles = series[column]
    for k, oracle in enumerate(oracles):
      steps, values = zip(*oracles[oracle])
      # The model solid and black, the all-GT check dotted: the oracles between them.
      style = ({"color": "k", "linewidth": 2.0} if oracle == "none" else
               {"color": "0.5", "linestyle": ":"} if oracle == "all" else
               {"color": f"C{k % 10}", "linestyle": "-"})
      ax.plot(steps, values, marker="o", markersize=3,
              label="model" if oracle == "none" else oracle, **style)
    ax.set_title(_panel_title(column), fontsize=10)
    ax.set_xlabel("step")
    ax.grid(alpha=0.3)
  axes[0].legend(fontsize=7, title="GT for", title_fontsize=7)
  _save(plt, fig, path,
        "oracle attribution: the model, and each quantity replaced by its ground truth")
  return True


def plot_run(workdir: Any, out: Any = None, smooth: int = 10) -> list[pathlib.Path]:
  """Writes the run's PNGs; returns their paths.

  Raises:
    PlotError: no such folder, nothing to plot in it, or an unreadable file.
  """
  workdir = pathlib.Path(workdir)
  if not workdir.is_dir():
    raise PlotError(f"{workdir}: not a run folder")
  out = pathlib.Path(out) if out else workdir / "plots"
  rows, evals = read_train_rows(workdir), read_evals(workdir)
  if rows or evals:
    out.mkdir(parents=True, exist_ok=True)
  written = []
  if rows and plot_train(rows, out / "train_losses.png", smooth):
    written.append(out / "train_losses.png")
  if evals and plot_evals(evals, out / "eval_metrics.png"):
    written.append(out / "eval_metrics.png")
  if evals and plot_attribution(evals, out / "attribution.png"):
    written.append(out / "attribution.png")
  if not written:
    raise PlotError(f"{workdir}: no metrics.jsonl rows and no eval_<step>.json to plot")
  return written


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> types.SimpleNamespace:
  """The command line's flags (WORKDIR is the one argument)."""
  return types.SimpleNamespace(
      out=flags.DEFINE_string("out", None, "Output folder (default WORKDIR/plots).",
                              flag_values=flag_values),
      smooth=flags.DEFINE_integer("smooth", 10, "Running-mean window (rows).",
                                  flag_values=flag_values))


def main(argv, defined: types.SimpleNamespace) -> int:
  workdir = cli.one_argument(argv, "WORKDIR: the run's --workdir")
  try:
    for path in plot_run(workdir, defined.out.value, max(1, defined.smooth.value)):
      print(path)
  except PlotError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  cli.run(main, define_flags)
