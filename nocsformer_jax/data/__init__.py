"""OmniNOCS data layer: release format and validation, source images, categories, NOCS
preparation, synthetic scenes.

Import the submodules directly (`from nocsformer_jax.data import release`);
this package imports nothing heavy itself so tools stay light.
"""
