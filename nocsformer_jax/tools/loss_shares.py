r"""How much each weighted loss term pulls on the model: values and gradient shares.

  python -m nocsformer_jax.tools.loss_shares --config=configs/omninocs.py:synthetic \
      [--workdir=W [--step=N]] [--batches=4] [--config.loss.w_ss=0.1 ...]

Over `--batches` training batches (augmented, as the trainer sees them), prints for
every weighted term of the NOCSformer total (`losses.weighted_terms`) its
weighted value and the norm of its weighted gradient, on all trainable
parameters and on the NOCS head's: a loss weight chosen by this table gives
the term the share it is meant to have, instead of one read off a paper that
does not state it. With `--workdir`, the parameters of that run's checkpoint
(the latest, or `--step`) under that run's config; without, a fresh init.
"""

import types

from absl import flags
from ml_collections import config_flags

from nocsformer_jax import cli


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> types.SimpleNamespace:
  """The command line's flags."""
  defined = types.SimpleNamespace(
      config=config_flags.DEFINE_config_file("config", None, "Experiment config.",
                                             flag_values=flag_values, lock_config=True),
      workdir=flags.DEFINE_string("workdir", None, "Run whose checkpoint to read (optional).",
                                  flag_values=flag_values),
      step=flags.DEFINE_integer("step", None, "Checkpoint step (default: the latest).",
                                flag_values=flag_values),
      batches=flags.DEFINE_integer("batches", 4, "Training batches to average over.",
                                   lower_bound=1, flag_values=flag_values),
      seed=flags.DEFINE_integer("seed", 0, "Init seed without --workdir.",
                                flag_values=flag_values))
  flags.mark_flag_as_required("config", flag_values=flag_values)
  return defined


def term_gradient_norms(model, params, batch, config, nocs_head_key="nocs_head"):
  """Per weighted term: (weighted value, |grad| all params, |grad| NOCS-head params).

  One compiled function: the forward once, the backward of every term by a
  vmapped VJP.

  Args:
    model: the NOCSformer module.
    params: its parameters.
    batch: one global batch (`input_pipeline`'s keys).
    config: the run config (its `loss` weights).
    nocs_head_key: top-level parameter collection of the NOCS head.

  Returns:
    dict term -> (value, grad_norm, nocs_head_grad_norm), floats.
  """
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import losses  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.models import registry  # pylint: disable=g-import-not-at-top

  weight_keys = losses.weighted_terms(config)
  names = list(weight_keys)
  weights = jnp.asarray([float(config.loss[weight_keys[t]]) for t in names])

  def weighted_terms(p):
    outputs = model.apply({"params": p}, batch["image"], batch["boxes"], batch["box_valid"],
                          batch["intrinsics"], train=False)
    terms = registry.compute_losses(outputs, batch, config)[1]
    return weights * jnp.stack([terms[t] for t in names])

  def norms(grads):  # Leaves with a leading term axis -> (terms,) global norms.
    leaves = jax.tree.leaves(grads)
    if not leaves:
      return jnp.zeros(len(names))
    return jnp.sqrt(sum(jnp.sum(jnp.square(g).reshape(len(names), -1), -1) for g in leaves))

  @jax.jit
  def measure(p):
    values, vjp = jax.vjp(weighted_terms, p)
    (grads,) = jax.vmap(vjp)(jnp.eye(len(names), dtype=values.dtype))
    return values, norms(grads), norms(grads.get(nocs_head_key, {}))

  values, total, head = (jax.device_get(x) for x in measure(params))
  return {t: (float(values[i]), float(total[i]), float(head[i])) for i, t in enumerate(names)}


def main(argv, defined: types.SimpleNamespace) -> int:
  cli.no_arguments(argv)
  args = cli.values(defined)
  import jax  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import inference  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import input_pipeline  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import losses  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import train_state  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.models import registry  # pylint: disable=g-import-not-at-top

  config = input_pipeline.with_data_conventions(args.config)
  if args.workdir:
    # The run's model, with the loss weights of --config (the ones being chosen).
    run_config = inference.load_config(args.workdir)
    model, params, step = inference.restore_params(run_config, args.workdir, args.step)
    where = f"{args.workdir} step {step}"
  else:
    model = registry.build_model(config)
    params = train_state.init_params(config, model, jax.random.PRNGKey(args.seed))
    where = f"init (seed {args.seed})"
  iterator = input_pipeline.create_train_iterator(config)
  rows = []
  for _ in range(args.batches):
    batch = {k: jax.numpy.asarray(v) for k, v in next(iterator).items()
             if np.asarray(v).dtype.kind in "biuf"}
    rows.append(term_gradient_norms(model, params, batch, config))
  mean = {t: np.mean([r[t] for r in rows], axis=0) for t in rows[0]}
  total_value = sum(v[0] for v in mean.values())
  print(f"loss shares at {where}, {args.batches} batches of {config.batch_size}")
  print(f"{'term':12s} {'weight':>8s} {'value':>9s} {'share':>6s} {'|grad|':>9s} "
        f"{'|grad| nocs head':>17s}")
  weight_keys = losses.weighted_terms(config)
  for term, (value, grad, head) in mean.items():
    weight = config.loss[weight_keys[term]]
    print(f"{term:12s} {weight:8.3g} {value:9.4g} {value / total_value:6.1%} {grad:9.4g} "
          f"{head:17.4g}")
  return 0


if __name__ == "__main__":
  cli.run(main, define_flags)
