"""A dataset's conventions: measured from its maps, recorded by the build, resolved by a run.

Two conventions decide the numbers and are not stated by a release's files:
its NOCS normalisation and how its maps sit on the image grid (the map
alignment, `geometry.MAP_ALIGNMENTS`). Both are measured the same way.

NOCS normalisation.

Paper eq. 1 divides by the box diagonal (`"diagonal"`); the maps of the
official release look per-axis (`"per_axis"`, the unit cube: real frames of
the official notebook span ~0.95 of NOCS on a car's short axes, which the
diagonal rule cannot). Which one a release uses decides every metric
coordinate the model derives (localization, point clouds, the reprojection
loss), so it is a property of the data, not a guess of the config:

  * each object with enough valid NOCS votes (`validation.object_convention_vote`);
  * the TFDS build tallies the votes per subset (`ConventionTally`) and records
    them in the prepared dataset's metadata under `METADATA_KEY`
    (`dataset_record`); a subset whose frames disagree is refused (strict) or
    named in the log and recorded as `"mixed"`;
  * a run's `config.data.nocs_normalization` is `"auto"` by default and takes
    the recorded value (`resolve`); an explicit value that contradicts the
    record stops the run, naming both.

Map alignment. With OpenCV-convention intrinsics (SPEC §2), each valid NOCS
pixel's point (NOCS + box) projects to where the map pixel was sampled; its
mean offset from the block centre `(d (j + 0.5), d (i + 0.5))` is 0 for
`"block"` maps and `-(d - 1) / 2` image pixels for `"subsample"` maps
(`validation.object_alignment_offset`, summed per frame into
`MapCheck.alignment`). `AlignmentTally` keeps the offsets per
subset and downscale; the build records them under `ALIGNMENT_METADATA_KEY`,
and `config.data.map_alignment = "auto"` takes the recorded rule. At downscale
1 every rule reads the same pixels (recorded `"block"`); an offset there, or
one that fits no rule, is `"other"`: intrinsics not in the OpenCV convention
or maps of an unknown rule, refused like a mixed subset.
"""

import collections
import dataclasses
from typing import Any, Mapping

from nocsformer_jax import geometry
from nocsformer_jax.data import categories
from nocsformer_jax.data import validation

AUTO = "auto"
METADATA_KEY = "nocs_normalization"
CHOICES = (AUTO,) + tuple(geometry.NORMALIZATIONS)
ALIGNMENT_METADATA_KEY = "map_alignment"
ALIGNMENT_CHOICES = (AUTO,) + tuple(geometry.MAP_ALIGNMENTS)
# Not a convention but another fact of the data the build records: {split: the most objects
# of a frame}, the eval's box count (`input_pipeline.eval_max_instances`).
MAX_OBJECTS_METADATA_KEY = "max_objects_per_frame"
# Another: the category names of the data with their object counts (`categories_record`).
CATEGORIES_METADATA_KEY = "categories"
# Another: the instance masks per subset, objects with a mask, point-like or without pixels
# and the median fill (`validation.masks_record`; `has_mask` of each object is the build's).
MASKS_METADATA_KEY = "masks"
_SHOWN_FRAMES = 5  # Example frames of each kind kept in the record and in messages.


class ConventionError(ValueError):
  """A dataset's recorded convention and the config disagree, or none can be resolved."""


@dataclasses.dataclass
class ConventionTally:
  """Votes of one subset: per object, and per frame (the majority of its objects)."""
  subset: str
  object_votes: collections.Counter = dataclasses.field(default_factory=collections.Counter)
  frame_votes: collections.Counter = dataclasses.field(default_factory=collections.Counter)
  example_frames: dict[str, list[str]] = dataclasses.field(
      default_factory=lambda: collections.defaultdict(list))

  def add_frame(self, frame_name: str, votes: list[str]) -> None:
    """Adds one frame's object votes (`validation.MapCheck.convention_votes`)."""
    if not votes:
      return
    self.object_votes.update(votes)
    counts = collections.Counter(votes)
    kind = max(sorted(counts), key=counts.__getitem__)
    self.frame_votes[kind] += 1
    if len(self.example_frames[kind]) < _SHOWN_FRAMES:
      self.example_frames[kind].append(frame_name)

  @property
  def convention(self) -> str:
    """`"diagonal"`, `"per_axis"`, `"mixed"` or `"unknown"` (no object with enough NOCS)."""
    return validation.convention_from_votes(self.object_votes)

  def disagreement(self) -> str | None:
    """None unless `convention` is `"mixed"`; else a message naming frames of each kind."""
    if self.convention != "mixed":
      return None
    kinds = "; ".join(f"{kind}: {self.frame_votes[kind]} frame(s), "
                      f"{self.object_votes[kind]} object(s), e.g. "
                      + ", ".join(self.example_frames[kind]) for kind in sorted(self.frame_votes))
    return (f"subset {self.subset!r}: its frames disagree on the NOCS normalisation ({kinds}); "
            "a subset must use one convention")

  def record(self) -> dict[str, Any]:
    """JSON-able summary: the convention and the numbers behind the vote."""
    total = sum(self.object_votes.values())
    return {"convention": self.convention,
            "object_votes": dict(sorted(self.object_votes.items())),
            "object_fractions": {k: v / total for k, v in sorted(self.object_votes.items())},
            "frame_votes": dict(sorted(self.frame_votes.items())),
            "example_frames": {k: list(v) for k, v in sorted(self.example_frames.items())}}


# Defined next to the measurement, so the validator's report keeps the same tallies.
AlignmentTally = validation.AlignmentTally


def dataset_record(tallies: Mapping[str, Any]) -> dict[str, Any]:
  """The metadata entry of a prepared dataset: overall convention + one record per subset.

  Overall: the one convention of every subset that has one; `"mixed"` if a
  subset is mixed or two subsets differ; `"unknown"` if no subset has votes.
  """
  subsets = {name: tally.record() for name, tally in sorted(tallies.items())}
  kinds = {r["convention"] for r in subsets.values()} - {"unknown"}
  overall = kinds.pop() if len(kinds) == 1 else "mixed" if kinds else "unknown"
  return {"convention": overall, "subsets": subsets}


def categories_record(names: Mapping[str, Mapping[str, int]]) -> dict[str, Any]:
  """The category record of a prepared dataset from `{subset: {stored name: objects}}`.

  `{"names": {name: objects}, "unknown": {name: objects} (names the category table
  does not know), "subsets": {subset: {name: objects}}}`, names sorted.
  """
  total = collections.Counter()
  for counts in names.values():
    total.update(counts)
  return {"names": dict(sorted(total.items())),
          "unknown": {n: c for n, c in sorted(total.items()) if not categories.is_known(n)},
          "subsets": {s: dict(sorted(c.items())) for s, c in sorted(names.items())}}


def recorded_convention(metadata: Mapping[str, Any] | None,
                        key: str = METADATA_KEY) -> dict[str, Any] | None:
  """The `key` record of a prepared dataset's `info.metadata`, None if absent."""
  if metadata is None:
    return None
  items = dict(metadata.items())  # Loads a lazy TFDS MetadataDict.
  record = items.get(key)
  return record if isinstance(record, Mapping) else None


def _evidence(subset_record: Mapping[str, Any]) -> str:
  if "object_votes" in subset_record:
    return f"object votes {subset_record.get('object_votes')}"
  return "mean offsets " + ", ".join(
      f"d={d}: {[round(x, 3) for x in r.get('mean_offset_px', [])]} px"
      for d, r in subset_record.get("downscales", {}).items())


def resolve(requested: str, record: Mapping[str, Any] | None, dataset: str,
            field: str = METADATA_KEY) -> str:
  """The convention a run uses: `requested` checked against the dataset's `record`.

  Args:
    requested: `config.data.<field>`: `"auto"` or one of the field's values.
    record: the dataset's record of the field (`recorded_convention`).
    dataset: the dataset's name, for messages.
    field: `METADATA_KEY` (NOCS normalisation) or `ALIGNMENT_METADATA_KEY`.

  Raises:
    ConventionError: `auto` with no usable record (none, `mixed`, `other`,
      `unknown`), or an explicit value that contradicts a definite record; the
      message names the dataset, both values and the fix.
  """
  values = {METADATA_KEY: tuple(geometry.NORMALIZATIONS),
            ALIGNMENT_METADATA_KEY: tuple(geometry.MAP_ALIGNMENTS)}[field]
  what = {METADATA_KEY: "NOCS convention", ALIGNMENT_METADATA_KEY: "map pixel alignment"}[field]
  if requested not in (AUTO,) + values:
    raise ConventionError(f"config.data.{field}={requested!r}; expected one of "
                          f"{(AUTO,) + values}")
  recorded = record.get("convention") if record else None
  definite = recorded in values
  votes = ""
  if record:
    votes = "; ".join(f"{name}: {r.get('convention')} ({_evidence(r)})"
                      for name, r in record.get("subsets", {}).items())
  if requested == AUTO:
    if definite:
      return recorded
    why = (f"records no {what} (prepared before the build measured it, or with Beam): "
           "rebuild it, or check it with `python -m nocsformer_jax.tools.validate_release` "
           "and set it" if record is None else f"records the {what} {recorded!r} "
           f"({votes}): fix the release or set it")
    raise ConventionError(f"dataset {dataset} {why} explicitly with "
                          f"--config.data.{field}={'|'.join(values)}")
  if definite and requested != recorded:
    raise ConventionError(
        f"config.data.{field}={requested!r} contradicts dataset {dataset}, whose "
        f"maps were measured {recorded!r} by its build ({votes}); use "
        f"--config.data.{field}={AUTO} (or {recorded})")
  return requested


@dataclasses.dataclass(frozen=True)
class SubsetConventions:
  """What one subset's maps mean: its NOCS normalisation and its map alignment."""
  nocs_normalization: str
  map_alignment: str


def parse_subset_conventions(text: str) -> dict[str, tuple[str | None, str | None]]:
  """`config.data.subset_conventions` -> `{subset: (normalisation or None, alignment or None)}`.

  The text is comma-separated `subset:value[:value]` entries, each value a NOCS
  normalisation or a map alignment (`nocsreal275:diagonal`, `waymo:per_axis:block`);
  "" names none.

  Raises:
    ConventionError: an entry that is not of that form.
  """
  out: dict[str, tuple[str | None, str | None]] = {}
  for entry in (e.strip() for e in str(text).split(",")):
    if not entry:
      continue
    subset, *values = (v.strip() for v in entry.split(":"))
    norms = [v for v in values if v in geometry.NORMALIZATIONS]
    aligns = [v for v in values if v in geometry.MAP_ALIGNMENTS]
    if (not subset or not values or len(norms) > 1 or len(aligns) > 1
        or len(norms) + len(aligns) != len(values)):
      raise ConventionError(
          f"config.data.subset_conventions entry {entry!r}: expected subset:value[:value] "
          f"with a value of {geometry.NORMALIZATIONS} and/or of {geometry.MAP_ALIGNMENTS}")
    out[subset] = (norms[0] if norms else None, aligns[0] if aligns else None)
  return out


def format_subset_conventions(subsets: Mapping[str, SubsetConventions]) -> str:
  """The resolved `config.data.subset_conventions`: every subset, both values, sorted."""
  return ",".join(f"{name}:{c.nocs_normalization}:{c.map_alignment}"
                  for name, c in sorted(subsets.items()))


def _subset_value(requested: str, override: str | None, record: Mapping[str, Any] | None,
                  subset: str, dataset: str, field: str) -> str:
  """One subset's value: its override, else `requested` checked against its record."""
  if override is not None:
    return override
  subset_record = (record or {}).get("subsets", {}).get(subset)
  sub = None if subset_record is None else {"convention": subset_record.get("convention"),
                                            "subsets": {subset: subset_record}}
  try:
    return resolve(requested, sub, f"{dataset} (subset {subset!r})", field)
  except ConventionError as e:
    raise ConventionError(f"{e}; or name the subset in --config.data.subset_conventions="
                          f"{subset}:<value>") from None


def resolve_subsets(normalization: str, alignment: str, overrides: str,
                    normalization_record: Mapping[str, Any] | None,
                    alignment_record: Mapping[str, Any] | None,
                    dataset: str) -> tuple[str, str, dict[str, SubsetConventions]]:
  """The conventions of a run over a dataset whose subsets may differ.

  Each subset takes its override (`config.data.subset_conventions`), else the
  run's `config.data.nocs_normalization` / `map_alignment` checked against the
  subset's record (`resolve`: `auto` takes the record). The run's own values, in
  which the model predicts NOCS (`nocs_normalization`) and the predictor writes
  maps (`map_alignment`): an explicit request, else the value every subset shares,
  else `"diagonal"` (paper eq. 1) and `"block"`. Examples of a subset of another
  normalisation have their NOCS targets converted to the run's
  (`geometry.convert_nocs`) and their predictions converted back for scoring.

  Returns:
    `(normalization, alignment, {subset: SubsetConventions})` over the subsets of
    the records.

  Raises:
    ConventionError: an override of a subset the dataset does not have, or a subset
      with no usable value (see `resolve`).
  """
  named = parse_subset_conventions(overrides)
  subsets = sorted(set((normalization_record or {}).get("subsets", {}))
                   | set((alignment_record or {}).get("subsets", {})))
  unknown = sorted(set(named) - set(subsets))
  if unknown:
    raise ConventionError(f"config.data.subset_conventions names {unknown}, which dataset "
                          f"{dataset} does not have (its subsets: {subsets})")
  if not subsets:  # No record at all: the dataset-level rule says why.
    return (resolve(normalization, normalization_record, dataset),
            resolve(alignment, alignment_record, dataset, ALIGNMENT_METADATA_KEY), {})
  out = {s: SubsetConventions(
      _subset_value(normalization, named.get(s, (None, None))[0], normalization_record, s,
                    dataset, METADATA_KEY),
      _subset_value(alignment, named.get(s, (None, None))[1], alignment_record, s, dataset,
                    ALIGNMENT_METADATA_KEY)) for s in subsets}

  def run_value(requested, values, default):
    if requested != AUTO:
      return requested
    return values.pop() if len(values) == 1 else default

  return (run_value(normalization, {c.nocs_normalization for c in out.values()}, "diagonal"),
          run_value(alignment, {c.map_alignment for c in out.values()}, "block"), out)
