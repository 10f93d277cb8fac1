"""Training and evaluation loop (issue 5; not built yet)."""


def run(config, workdir, mode="train_and_eval", eval_step=None):
  del config, workdir, mode, eval_step
  raise SystemExit(
      "nocsformer_jax: training is not built yet (issue 5). The geometry core, configs and "
      "test suite are in place; `python -m nocsformer_jax.main` will train once it lands.")
