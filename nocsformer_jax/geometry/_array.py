"""Dispatch between NumPy and jax.numpy so one definition serves both."""

import numpy as np


def array_namespace(*arrays):
  """Returns `jax.numpy` if any argument is a JAX array or tracer, else NumPy."""
  for a in arrays:
    if type(a).__module__.startswith("jax") or hasattr(a, "aval"):
      import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
      return jnp
  return np
