"""The training state shared by `train`, `sharding` and `checkpointing`.

A plain pytree (flax.struct dataclass) holding only arrays, so it can be
created under `jax.jit(..., out_shardings=...)`, donated to the train step and
checkpointed by Orbax as is. The optax transformation is *not* stored in it
(it is rebuilt from the config); pass it explicitly.

The whole model's params live in `params`, the frozen backbone included: the
optimizer (see `optim.make_optimizer`) gives the frozen sub-tree no state and
no update, so it is stored once, next to the trainable params.
"""

from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax


@flax.struct.dataclass
class TrainState:
  """step: () int32 optimizer updates done; rng: (2,) uint32 raw PRNG key."""
  step: jax.Array
  params: Any
  opt_state: Any
  rng: jax.Array


def create_train_state(params: Any, tx: optax.GradientTransformation,
                       rng: jax.Array) -> TrainState:
  """A step-0 state; `rng` is a raw `(2,)` uint32 key (`jax.random.PRNGKey`)."""
  rng = jnp.asarray(rng)
  if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
    rng = jax.random.key_data(rng)  # Store raw key data: plain arrays checkpoint anywhere.
  return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                    opt_state=tx.init(params), rng=rng)


def apply_gradients(state: TrainState, grads: Any, tx: optax.GradientTransformation,
                    rng: jax.Array | None = None) -> TrainState:
  """One optimizer update; `rng` (if given) replaces the state's key."""
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  return state.replace(step=state.step + 1, params=params, opt_state=opt_state,
                       rng=state.rng if rng is None else rng)
