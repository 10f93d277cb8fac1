"""Experiment configs (`get_config(arg)`), importable as `configs.omninocs` with the repository
root on the path (the tests: pytest.ini `pythonpath`); the command line loads them by path,
`--config=configs/omninocs.py:ARG`."""
