"""conventions: the NOCS normalisation tallied from votes, recorded, and resolved by a run."""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nocsformer_jax import geometry
from nocsformer_jax.data import conventions
from nocsformer_jax.data import release
from nocsformer_jax.data import synthetic
from nocsformer_jax.data import validation
from nocsformer_jax.models import localization


def _tally(frames):
  tally = conventions.ConventionTally("kitti")
  for name, votes in frames:
    tally.add_frame(name, votes)
  return tally


def test_tally_votes_per_object_and_per_frame():
  tally = _tally([("a", ["per_axis"] * 6), ("b", ["per_axis", "diagonal", "per_axis"]),
                  ("c", []), ("d", ["per_axis"])])
  assert tally.convention == "per_axis"  # 9 of 10 objects: the 90% majority.
  record = tally.record()
  assert record["object_votes"] == {"diagonal": 1, "per_axis": 9}
  assert record["frame_votes"] == {"per_axis": 3}  # "c" has no votes; "b" is 2:1 per_axis.
  assert record["example_frames"] == {"per_axis": ["a", "b", "d"]}
  np.testing.assert_allclose(record["object_fractions"]["diagonal"], 0.1)
  assert tally.disagreement() is None


def test_mixed_subset_names_frames_of_both_kinds():
  tally = _tally([(f"kitti/train/{i}", ["per_axis"] * 2) for i in range(3)]
                 + [(f"kitti/train/d{i}", ["diagonal"] * 2) for i in range(2)])
  assert tally.convention == "mixed"  # 6 of 10 < 90%.
  message = tally.disagreement()
  assert "kitti/train/0" in message and "kitti/train/d0" in message
  assert "diagonal: 2 frame(s), 4 object(s)" in message
  assert "per_axis: 3 frame(s), 6 object(s)" in message


def test_dataset_record_agrees_across_subsets_or_is_mixed():
  per_axis = _tally([("a", ["per_axis"])])
  diagonal = _tally([("b", ["diagonal"])])
  empty = _tally([])
  assert conventions.dataset_record({"x": per_axis, "y": empty})["convention"] == "per_axis"
  assert conventions.dataset_record({"x": per_axis, "y": diagonal})["convention"] == "mixed"
  assert conventions.dataset_record({"y": empty})["convention"] == "unknown"
  assert conventions.dataset_record({})["convention"] == "unknown"
  record = conventions.dataset_record({"x": per_axis})
  assert record["subsets"]["x"]["object_votes"] == {"per_axis": 1}


@pytest.mark.parametrize("recorded", geometry.NORMALIZATIONS)
def test_auto_takes_the_record_and_explicit_values_must_agree(recorded):
  record = conventions.dataset_record({"kitti": _tally([("a", [recorded])])})
  assert conventions.resolve("auto", record, "omninocs/kitti") == recorded
  assert conventions.resolve(recorded, record, "omninocs/kitti") == recorded
  other = next(n for n in geometry.NORMALIZATIONS if n != recorded)
  with pytest.raises(conventions.ConventionError, match=f"'{other}' contradicts.*omninocs/kitti"
                     f".*measured '{recorded}'"):
    conventions.resolve(other, record, "omninocs/kitti")


def _alignment(subsets):
  tallies = {}
  for name in subsets:
    tallies[name] = conventions.AlignmentTally(name)
    tallies[name].add_frame(f"{name}/0", 1.0, validation.AlignmentOffset(0.0, 0.0, 100))
  return conventions.dataset_record(tallies)


def test_subsets_of_both_normalisations_each_keep_theirs():
  norms = conventions.dataset_record({"waymo": _tally([("a", ["per_axis"])]),
                                      "nuscenes": _tally([("b", ["diagonal"])])})
  align = _alignment(["waymo", "nuscenes"])
  run_norm, run_align, subsets = conventions.resolve_subsets("auto", "auto", "", norms, align,
                                                             "omninocs/all")
  # The run predicts in paper eq. 1's normalisation when its subsets differ.
  assert (run_norm, run_align) == ("diagonal", "block")
  assert conventions.format_subset_conventions(subsets) == (
      "nuscenes:diagonal:block,waymo:per_axis:block")
  # An explicit run value: the run's, and checked against each subset not named.
  with pytest.raises(conventions.ConventionError, match="contradicts.*subset 'nuscenes'.*"
                     "subset_conventions=nuscenes:<value>"):
    conventions.resolve_subsets("per_axis", "auto", "", norms, align, "omninocs/all")
  run_norm, _, subsets = conventions.resolve_subsets(
      "per_axis", "auto", "nuscenes:diagonal", norms, align, "omninocs/all")
  assert run_norm == "per_axis" and subsets["nuscenes"].nocs_normalization == "diagonal"
  # A named override applies to its subset only, and the subset must exist.
  _, _, subsets = conventions.resolve_subsets("auto", "auto", "waymo:diagonal:subsample", norms,
                                              align, "omninocs/all")
  assert subsets["waymo"] == conventions.SubsetConventions("diagonal", "subsample")
  assert subsets["nuscenes"] == conventions.SubsetConventions("diagonal", "block")
  with pytest.raises(conventions.ConventionError, match=r"names \['kitti'\].*does not have"):
    conventions.resolve_subsets("auto", "auto", "kitti:diagonal", norms, align, "omninocs/all")


@pytest.mark.parametrize("text", ["waymo", "waymo:cube", ":diagonal", "waymo:diagonal:per_axis",
                                  "waymo:block:subsample"])
def test_subset_conventions_text_is_checked(text):
  with pytest.raises(conventions.ConventionError, match="subset:value"):
    conventions.parse_subset_conventions(text)


def test_subset_conventions_text_takes_either_value_in_any_order():
  assert conventions.parse_subset_conventions(" waymo:block:per_axis , kitti:diagonal,") == {
      "waymo": ("per_axis", "block"), "kitti": ("diagonal", None)}
  assert conventions.parse_subset_conventions("") == {}


def test_auto_without_a_usable_record_says_how_to_fix_it():
  with pytest.raises(conventions.ConventionError, match="records no NOCS convention.*rebuild"):
    conventions.resolve("auto", None, "omninocs/old")
  mixed = conventions.dataset_record({"kitti": _tally([("a", ["per_axis"]), ("b", ["diagonal"])])})
  with pytest.raises(conventions.ConventionError, match="'mixed'.*nocs_normalization=diagonal"):
    conventions.resolve("auto", mixed, "omninocs/kitti")
  # An explicit choice is the user's word where nothing was measured.
  assert conventions.resolve("per_axis", None, "omninocs/old") == "per_axis"
  assert conventions.resolve("diagonal", mixed, "omninocs/kitti") == "diagonal"
  with pytest.raises(conventions.ConventionError, match="expected one of"):
    conventions.resolve("unit_cube", None, "omninocs/kitti")


def test_recorded_convention_reads_a_metadata_mapping():
  record = {"convention": "per_axis", "subsets": {}}
  assert conventions.recorded_convention({conventions.METADATA_KEY: record}) == record
  assert conventions.recorded_convention({}) is None
  assert conventions.recorded_convention(None) is None


@pytest.mark.parametrize("normalization", geometry.NORMALIZATIONS)
def test_generator_writes_either_convention_and_the_vote_finds_it(normalization):
  rendered = synthetic.render_frame(np.random.default_rng([3, 1]), (96, 128),
                                    num_objects=(4, 5), normalization=normalization)
  nocs, valid = release.nocs_from_raw(rendered["nocs_raw"])
  votes = [validation.object_convention_vote(nocs[valid & (rendered["instances"] == o.object_id)],
                                             o.size) for o in rendered["objects"]]
  votes = [v for v in votes if v is not None]
  assert votes and validation.convention_from_votes(collections.Counter(votes)) == normalization


@pytest.mark.parametrize("normalization", geometry.NORMALIZATIONS)
def test_oracle_localization_recovers_the_translation_under_either_convention(normalization):
  # GT NOCS (as written, uint16), GT size, rotation and projected centre in the
  # closed-form depth solve: the translation comes back to 1e-4 m only if the
  # maps are read with the convention they were written in.
  with jax.enable_x64(True):
    checked = 0
    for seed in range(3):
      rendered = synthetic.render_frame(np.random.default_rng([11, seed]), (96, 128),
                                        num_objects=(3, 4), normalization=normalization)
      nocs, valid = release.nocs_from_raw(rendered["nocs_raw"])
      k = np.asarray(rendered["intrinsics"], np.float64)
      for obj in rendered["objects"]:
        rows, cols = np.nonzero(valid & (rendered["instances"] == obj.object_id))
        if rows.size < 20:
          continue
        pixels = np.stack([cols, rows], -1) + geometry.PIXEL_CENTER_OFFSET
        centroid = geometry.project(obj.translation[None], k)[0]
        box = np.concatenate([pixels.min(0), pixels.max(0)])
        solve = lambda convention: localization.solve_depth(  # pylint: disable=cell-var-from-loop
            jnp.asarray(nocs[rows, cols], jnp.float64), jnp.ones(rows.size),
            jnp.asarray(pixels), jnp.asarray(obj.size), jnp.asarray(obj.rotation),
            jnp.asarray(centroid), jnp.asarray(k), jnp.asarray(box), normalization=convention)
        out = solve(normalization)
        assert bool(out["pose_valid"])
        np.testing.assert_allclose(out["translation"], obj.translation, atol=1e-4)
        # Read with the other convention, the metric box is wrong by far more.
        other = solve(next(n for n in geometry.NORMALIZATIONS if n != normalization))
        assert np.abs(np.asarray(other["translation"]) - obj.translation).max() > 1e-2
        checked += 1
    assert checked >= 5
