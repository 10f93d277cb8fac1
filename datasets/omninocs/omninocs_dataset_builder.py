"""The entry of this TFDS folder: `tfds build datasets/omninocs` (or `tfds build omninocs`
from `datasets/`) loads the `Builder` defined here.

The builder is `nocsformer_jax.tfds.omninocs.omninocs_dataset_builder`, installed with the
package; TFDS's folder loader takes the builder defined in this module, hence the subclass.
It is not registered (the package's class is `omninocs` already).
"""

from nocsformer_jax.tfds.omninocs import omninocs_dataset_builder


class Builder(omninocs_dataset_builder.Builder, skip_registration=True):
  """OmniNOCS, built from the repository's TFDS folder."""
