"""`Params`: the input-pipeline settings, read from the config in one place."""

import dataclasses

import ml_collections

from nocsformer_jax import config_checks
from nocsformer_jax import geometry
from nocsformer_jax.data import conventions


@dataclasses.dataclass(frozen=True)
class Params:
  """The input-pipeline settings read from `config` (one place)."""
  image_size: int
  max_instances: int
  roi_output_size: int
  scale_range: tuple[float, float]
  shuffle_buffer: int
  seed: int
  # How the release's maps sit on the image grid (geometry.MAP_ALIGNMENTS), as measured:
  # the run's, for examples of a subset not in `subset_conventions`.
  map_alignment: str = "block"
  # The NOCS normalisation of the targets (the run's: the model predicts in it).
  nocs_normalization: str = "diagonal"
  # `(subset, its NOCS normalisation, its map alignment)`: what each subset's maps mean.
  subset_conventions: tuple[tuple[str, str, str], ...] = ()

  @classmethod
  def from_config(cls, config: ml_collections.ConfigDict) -> "Params":
    """Raises `config_checks.ConfigError` for values no pipeline can use."""
    problems = config_checks.input_problems(config)
    alignment = config.data.map_alignment
    if alignment not in geometry.MAP_ALIGNMENTS:
      problems.append(f"config.data.map_alignment={alignment!r} must be one of "
                      f"{geometry.MAP_ALIGNMENTS} here ('auto' is resolved from the dataset "
                      "by with_data_conventions first)")
    normalization = config.data.nocs_normalization
    if normalization not in geometry.NORMALIZATIONS:
      problems.append(f"config.data.nocs_normalization={normalization!r} must be one of "
                      f"{geometry.NORMALIZATIONS} here ('auto' is resolved from the dataset "
                      "by with_data_conventions first)")
    subsets = {}
    try:
      subsets = conventions.parse_subset_conventions(config.data.subset_conventions)
    except conventions.ConventionError as e:
      problems.append(str(e))
    if problems:
      raise config_checks.ConfigError("; ".join(problems))
    inp = config.input
    lo, hi = (float(v) for v in inp.scale_range)
    return cls(image_size=int(inp.image_size), max_instances=int(inp.max_instances),
               roi_output_size=2 * int(config.model.roi_size), scale_range=(lo, hi),
               shuffle_buffer=int(inp.shuffle_buffer), seed=int(config.seed),
               map_alignment=str(alignment), nocs_normalization=str(normalization),
               subset_conventions=tuple(
                   (name, norm or str(normalization), align or str(alignment))
                   for name, (norm, align) in sorted(subsets.items())))
