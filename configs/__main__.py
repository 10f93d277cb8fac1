"""Prints the folder of these configs, for `--config` where they are installed:

  python -m nocsformer_jax.main --config=$(python -m nocsformer_jax.configs)/omninocs.py:synthetic
"""

import pathlib

print(pathlib.Path(__file__).resolve().parent)
