"""TFDS dataset builders, installed with the package so that `tfds build` needs no checkout.

`omninocs/` is the OmniNOCS builder (`omninocs/omninocs_dataset_builder.py`). Nothing in the
library imports this package: runs read prepared datasets by name and build them with the
`tfds` command line (`input_pipeline.prepare`).
"""
