"""Experiment configs (`get_config(arg)`), importable as `configs.omninocs` with the repository
root on the path (the tests: pytest.ini `pythonpath`) and installed with the package as
`nocsformer_jax.configs`. The command line loads them by path: from the repository root
`--config=configs/omninocs.py:ARG`, elsewhere
`--config=$(python -m nocsformer_jax.configs)/omninocs.py:ARG`."""
