"""The paper's optimizer recipe (appendix C.4) as an optax transformation.

Adam (b1 `ADAM_B1`, b2 `config.optim.adam_b2`), base learning rate
`config.optim.learning_rate` (1e-4), linear warmup over
`config.optim.warmup_steps` (1000) and then *constant*: the paper names a
warmup and 200k steps but no decay, so the paper config applies none
(`config.optim.decay = "none"`). Short runs (the CPU `synthetic` config) can
anneal after the warmup: `"cosine"` or `"linear"` down to 0 at
`config.total_steps`.

Weight decay `config.optim.conv_weight_decay` (1e-6) on convolution kernels and
`config.optim.dense_weight_decay` (1e-4) on dense / MLP / attention kernels,
none on biases, norm scales, embeddings, tokens. The paper does not say in which
sense; it is decoupled (AdamW): `rate * p` is added to the Adam direction and
scaled by the learning rate, a shrink of `lr * rate` per step (1e-8 per step for
dense kernels at the paper's 1e-4, ~0.2 % over 200k steps). An L2 term in the
loss would instead go through Adam, which normalises it: where the loss gradient
is small it would move a weight by up to `lr` per step, far stronger.

Global-norm clipping at `config.optim.grad_clip_norm` (10), computed over the
trainable params only.

With `config.model.backbone.frozen` (the paper), the backbone's params
(`FROZEN_PARAMS`, a regex over the '/'-joined param path) go through
`optax.set_to_zero()` inside `optax.multi_transform`: they never change and no
Adam moments are allocated for them (the Adam state holds `MaskedNode`s in their
place).
"""

import re
from typing import Any

import jax
import jax.numpy as jnp
import optax

# Labels of `param_labels`.
FROZEN = "frozen"
CONV = "conv"
DENSE = "dense"
NO_DECAY = "no_decay"

_CONV_RE = re.compile(r"conv", re.IGNORECASE)  # Conv, ConvTranspose, conv_0, ...
_KERNEL_NAMES = ("kernel", "weight", "w")
# The params of a frozen backbone: the models' `backbone` sub-tree.
FROZEN_PARAMS = r"^backbone(/|$)"
ADAM_B1 = 0.9  # The paper gives no moment decays: optax's and PyTorch's default.


def path_to_str(path: tuple[Any, ...]) -> str:
  """A `jax.tree_util` key path -> 'a/b/0/c' (dict keys, attributes, indices)."""
  parts = []
  for k in path:
    if isinstance(k, jax.tree_util.DictKey):
      parts.append(str(k.key))
    elif isinstance(k, jax.tree_util.GetAttrKey):
      parts.append(str(k.name))
    elif isinstance(k, jax.tree_util.SequenceKey):
      parts.append(str(k.idx))
    elif isinstance(k, jax.tree_util.FlattenedIndexKey):
      parts.append(str(k.key))
    else:
      parts.append(str(k))
  return "/".join(parts)


def weight_decay_kind(path: str, ndim: int) -> str:
  """Which decay a parameter gets, from its '/'-joined path and rank.

  Rule (first match wins):
    1. the leaf is not a kernel (`kernel`/`weight`/`w`): `NO_DECAY` (biases,
       LayerNorm/BatchNorm scales, embeddings, position embeddings, tokens);
    2. a kernel of rank >= 4 is a 2D (transposed) convolution, 1x1 ones
       included: `CONV` (flax `Conv`/`ConvTranspose` kernels are
       `(kh, kw, in, out)`; no dense layer of this model has rank 4);
    3. a rank-3 kernel under a module whose name contains "conv" (1D
       convolutions): `CONV`;
    4. everything else — `Dense` `(in, out)`, `DenseGeneral` / attention
       query/key/value/out `(in, heads, head_dim)` — is a dense/MLP kernel:
       `DENSE`.

  Module names are deliberately not trusted beyond "conv": e.g. a
  `ConvTranspose` named `nocs_head/upsample` is a conv by rank.

  Args:
    path: e.g. 'neck/Conv_0/kernel'.
    ndim: rank of the parameter.

  Returns:
    `CONV`, `DENSE` or `NO_DECAY`.
  """
  parts = path.split("/")
  if parts[-1] not in _KERNEL_NAMES:
    return NO_DECAY
  if ndim >= 4:
    return CONV
  if ndim == 3 and any(_CONV_RE.search(p) for p in parts[:-1]):
    return CONV
  return DENSE


def param_labels(params: Any, frozen_params: str | None = FROZEN_PARAMS) -> Any:
  """Tree of labels (`FROZEN`, `CONV`, `DENSE`, `NO_DECAY`) matching `params`."""
  frozen_re = re.compile(frozen_params) if frozen_params else None

  def label(path, leaf):
    name = path_to_str(path)
    if frozen_re is not None and frozen_re.search(name):
      return FROZEN
    return weight_decay_kind(name, jnp.ndim(leaf))

  return jax.tree_util.tree_map_with_path(label, params)


LR_DECAYS = ("none", "cosine", "linear")


def learning_rate_schedule(config) -> optax.Schedule:
  """Linear warmup from `lr / warmup` at step 0 to `lr` at step `warmup - 1`, then the decay.

  Warmup: `lr(step) = base * (step + 1) / warmup` (the first update already
  moves; a schedule that is 0 at step 0 would waste it). `warmup_steps = 0`
  means no warmup. After it, with `t = (step - warmup) / (total_steps -
  warmup)`, the factor is 1 (`none`), `(1 + cos(pi t)) / 2` (`cosine`) or
  `1 - t` (`linear`); so the first post-warmup step has the base rate and the
  last one (`t < 1`) still moves.
  """
  base = float(config.optim.learning_rate)
  warmup = int(config.optim.warmup_steps)
  decay = str(config.optim.decay)
  if decay not in LR_DECAYS:
    raise ValueError(f"config.optim.decay={decay!r}; expected one of {LR_DECAYS}")
  # Only a decay needs the run length.
  decay_steps = 1 if decay == "none" else max(int(config.total_steps) - max(warmup, 0), 1)

  def schedule(step):
    step = jnp.asarray(step, jnp.float32)
    factor = jnp.asarray(1.0, jnp.float32)
    if warmup > 0:
      factor = jnp.minimum((step + 1.0) / warmup, 1.0)
    t = jnp.clip((step - max(warmup, 0)) / decay_steps, 0.0, 1.0)
    if decay == "cosine":
      factor = factor * (0.5 * (1.0 + jnp.cos(jnp.pi * t)))
    elif decay == "linear":
      factor = factor * (1.0 - t)
    return base * factor

  return schedule


def _decoupled_weight_decay(rates: dict[str, float]) -> optax.GradientTransformation:
  """`u + rate(label(path)) * p` on the Adam direction, the rate chosen from the param's path.

  Works on the sub-trees `optax.multi_transform` hands its inner transforms
  (frozen leaves are `MaskedNode`s, which have no leaves and are skipped).
  """

  def init_fn(params):
    del params
    return optax.EmptyState()

  def update_fn(updates, state, params=None):
    if params is None:
      raise ValueError("weight decay needs params: call tx.update(grads, state, params)")

    def decay(path, u, p):
      rate = rates[weight_decay_kind(path_to_str(path), jnp.ndim(p))]
      return u if rate == 0.0 else u + rate * p

    return jax.tree_util.tree_map_with_path(decay, updates, params), state

  return optax.GradientTransformation(init_fn, update_fn)


def make_optimizer(config) -> tuple[optax.GradientTransformation, optax.Schedule]:
  """The paper's optimizer: returns `(tx, learning_rate_schedule)`.

  `tx.init(params)` allocates Adam moments for trainable params only;
  `tx.update(grads, opt_state, params)` must be given `params` (weight decay).
  """
  schedule = learning_rate_schedule(config)
  rates = {CONV: float(config.optim.conv_weight_decay),
           DENSE: float(config.optim.dense_weight_decay), NO_DECAY: 0.0}
  trainable = optax.chain(
      optax.clip_by_global_norm(float(config.optim.grad_clip_norm)),
      optax.scale_by_adam(b1=ADAM_B1, b2=float(config.optim.adam_b2)),
      _decoupled_weight_decay(rates),
      optax.scale_by_learning_rate(schedule),
  )
  # A trainable backbone (config.model.backbone.frozen = False) freezes nothing.
  frozen_params = FROZEN_PARAMS if config.model.backbone.frozen else None

  def labels(params):
    return jax.tree.map(lambda l: FROZEN if l == FROZEN else "trainable",
                        param_labels(params, frozen_params))

  tx = optax.multi_transform({"trainable": trainable, FROZEN: optax.set_to_zero()}, labels)
  return tx, schedule


def opt_state_size(opt_state: Any) -> int:
  """Number of array elements held by an optimizer state (for checks and logs)."""
  return sum(int(jnp.size(x)) for x in jax.tree.leaves(opt_state))
