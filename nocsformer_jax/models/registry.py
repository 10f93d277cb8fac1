"""The model registry: `config.model.kind` -> its Flax module and its training loss.

    MODELS["nocsformer"] = ModelKind(build_nocsformer, losses.nocsformer_losses)

`build_model(config)` and `compute_losses(outputs, batch, config)` are the only
places a kind is dispatched; a third model (or a head ablation) is one module and one
entry here. The rest are kind-independent helpers (init, input specs, parameter counts).
"""

import dataclasses
from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from nocsformer_jax import losses
from nocsformer_jax.models import cubeformer
from nocsformer_jax.models import nocsformer

LossFn = Callable[[Mapping[str, jax.Array], Mapping[str, Any], Any],
                  tuple[jax.Array, dict[str, jax.Array]]]


@dataclasses.dataclass(frozen=True)
class ModelKind:
  """build: `(config) -> module`; loss: `(outputs, batch, config) -> (total, terms)`."""
  build: Callable[[Any], nn.Module]
  loss: LossFn


def _frozen_model_config(config) -> ml_collections.FrozenConfigDict:
  """`config.model`, frozen: modules hash their attributes."""
  return ml_collections.FrozenConfigDict(config.model)


def build_nocsformer(config) -> nocsformer.NOCSformer:
  """NOCSformer of `config.model`; its depth solve reads the data's NOCS normalisation."""
  return nocsformer.NOCSformer(_frozen_model_config(config),
                               nocs_normalization=str(config.data.nocs_normalization))


def build_cubeformer(config) -> cubeformer.Cubeformer:
  """Cubeformer of `config.model` (it regresses the box: no NOCS convention to read)."""
  return cubeformer.Cubeformer(_frozen_model_config(config))


MODELS: dict[str, ModelKind] = {
    "nocsformer": ModelKind(build_nocsformer, losses.nocsformer_losses),
    "cubeformer": ModelKind(build_cubeformer, losses.cubeformer_losses),
}


def model_kind(kind: str) -> ModelKind:
  if kind not in MODELS:
    raise ValueError(f"config.model.kind must be one of {tuple(MODELS)}, got {kind!r}")
  return MODELS[kind]


def build_model(config: ml_collections.ConfigDict) -> nn.Module:
  """The module of `config.model.kind`, built from `config.model` (and, for NOCSformer,
  `config.data.nocs_normalization`, which must be resolved: not "auto")."""
  return model_kind(config.model.kind).build(config)


def compute_losses(outputs: Mapping[str, jax.Array], batch: Mapping[str, Any],
                   config) -> tuple[jax.Array, dict[str, jax.Array]]:
  """The training loss of `config.model.kind`: `(total scalar, {term: scalar})`."""
  return model_kind(config.model.kind).loss(outputs, batch, config)


def model_inputs_spec(batch_size: int, image_size: int, max_instances: int) -> dict:
  """`jax.ShapeDtypeStruct`s of the model inputs (for `jax.eval_shape` / init)."""
  return {
      "images": jax.ShapeDtypeStruct((batch_size, image_size, image_size, 3), jnp.float32),
      "boxes": jax.ShapeDtypeStruct((batch_size, max_instances, 4), jnp.float32),
      "box_valid": jax.ShapeDtypeStruct((batch_size, max_instances), jnp.bool_),
      "intrinsics": jax.ShapeDtypeStruct((batch_size, 4), jnp.float32),
  }


def dummy_inputs(batch_size: int, image_size: int, max_instances: int) -> dict:
  """Concrete small inputs matching `model_inputs_spec` (for `init`)."""
  boxes = np.tile(np.asarray([0.0, 0.0, image_size, image_size], np.float32),
                  (batch_size, max_instances, 1))
  f = float(image_size)
  return {
      "images": jnp.zeros((batch_size, image_size, image_size, 3), jnp.float32),
      "boxes": jnp.asarray(boxes),
      "box_valid": jnp.ones((batch_size, max_instances), bool),
      "intrinsics": jnp.tile(jnp.asarray([[f, f, f / 2, f / 2]], jnp.float32), (batch_size, 1)),
  }


def init_variables(model: nn.Module, rng: jax.Array, batch_size: int, image_size: int,
                   max_instances: int) -> dict:
  """Random-init variables (`{"params": ...}`)."""
  inputs = dummy_inputs(batch_size, image_size, max_instances)
  params_rng, dropout_rng = jax.random.split(rng)
  return model.init({"params": params_rng, "dropout": dropout_rng}, **inputs, train=False)


def param_counts(params: Any) -> dict:
  """Parameter count per top-level part (+ "total"); works on arrays or ShapeDtypeStructs."""
  size = lambda tree: sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree))
  counts = {k: size(v) for k, v in params.items()}
  counts["total"] = sum(counts.values())
  return counts

