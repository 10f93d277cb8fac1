"""Synthetic releases on disk: renders frames (on a pool of processes) and writes them.

Output layout of `generate_release(out_dir, ...)` (that of the TFDS builder's
`manual_dir`):

  out_dir/omninocs/synthetic_<split>_metadata.json      release root (returned)
  out_dir/omninocs/synthetic/<split>/<index>_nocs.png   ..._instances.png
  out_dir/images/synthetic/<split>/<index>.png          RGB, uint8
  out_dir/depth/synthetic/<split>/<index>.png           depth, uint16 millimetres
                                                        (0 = no depth, e.g. sky)

`image_name` is `<split>/<index>.png`, relative to the images root
`out_dir/images/synthetic`. Frames are deterministic per `(seed, split, index)`,
independent of how many frames are generated.
"""

import dataclasses
import pathlib
from typing import Any, Mapping

import cv2
import numpy as np

from nocsformer_jax import geometry
from nocsformer_jax.data import release
from nocsformer_jax.data import worker_pool
from nocsformer_jax.data.synthetic import render
from nocsformer_jax.data.synthetic.lidar import LidarPattern

SUBSET = "synthetic"
RELEASE_DIR = "omninocs"
IMAGES_DIR = "images"
DEPTH_DIR = "depth"
DEPTH_UNITS = 0.001  # Metres per depth-PNG unit.
SPLIT_SEEDS = {"train": 0, "val": 1, "test": 2}


def frame_rng(seed: int, split: str, index: int) -> np.random.Generator:
  """The generator of frame `index` of `split` (independent of the frame count)."""
  return np.random.default_rng([int(seed), SPLIT_SEEDS[split], int(index)])


def frame_names(split: str, index: int) -> tuple[str, str]:
  """(image_name relative to the images root, omninocs_name)."""
  return f"{split}/{index:06d}.png", f"{SUBSET}/{split}/{index:06d}"


def images_root(out_dir: Any) -> pathlib.Path:
  """Root that `image_name` is relative to."""
  return pathlib.Path(out_dir) / IMAGES_DIR / SUBSET


def depth_root(out_dir: Any) -> pathlib.Path:
  """Root of the depth PNGs (same relative names as the images)."""
  return pathlib.Path(out_dir) / DEPTH_DIR / SUBSET


def generate_release(out_dir: Any, num_frames_per_split: Mapping[str, int],
                     image_size: tuple[int, int] = (256, 256), seed: int = 0, *,
                     nocs_downscale: float = 1.0, num_objects: tuple[int, int] = (3, 6),
                     write_depth: bool = True, num_workers: int = 1,
                     normalization: str = "diagonal",
                     map_alignment: str = "block", lidar_splits: tuple[str, ...] = (),
                     lidar: LidarPattern = LidarPattern(),
                     symmetric_labels: str = "arbitrary") -> pathlib.Path:
  """Renders and writes a synthetic release (layout in the module doc).

  Args:
    out_dir: output folder (created).
    num_frames_per_split: e.g. `{"train": 64, "val": 16, "test": 16}`.
    image_size: `(H, W)` rendered image size.
    seed: dataset seed; frame i of a split is always the same frame.
    nocs_downscale: image / NOCS-map resolution.
    num_objects: inclusive range of objects per scene.
    write_depth: also write the 16-bit millimetre depth PNGs.
    num_workers: rendering processes (frames are independent; the output is
      the same for any count). 1 renders in this process.
    normalization: NOCS convention of the written maps, `"diagonal"` (paper
      eq. 1) or `"per_axis"` (the unit cube); the scenes are the same.
    map_alignment: where the map pixels sit at `nocs_downscale > 1`
      (`geometry.MAP_ALIGNMENTS`: block-centred or a `[::d]` subsample).
    lidar_splits: splits whose NOCS are sparse, on `lidar`'s returns (the
      `lidar` module); the others are dense. Frame i is the same scene either way.
    lidar: the scan pattern of `lidar_splits`.
    symmetric_labels: `render.render_frame`'s: `"arbitrary"` (symmetric objects' label
      frames turned by a random symmetry) or `"as_rendered"`.

  Returns:
    The release root `out_dir/omninocs`.
  """
  out_dir = pathlib.Path(out_dir)
  root = out_dir / RELEASE_DIR
  for split in (*num_frames_per_split, *lidar_splits):
    if split not in release.SPLITS:
      raise ValueError(f"unknown split {split!r}; expected one of {release.SPLITS}")
  geometry.nocs_scale(np.ones(3), normalization)  # Refuses an unknown name before any work.
  geometry.map_pixel_shift(nocs_downscale, map_alignment)  # Likewise.
  render.check_symmetric_labels(symmetric_labels)
  jobs = [_FrameJob(out_dir, seed, split, index, tuple(image_size), tuple(num_objects),
                    float(nocs_downscale), bool(write_depth), normalization, map_alignment,
                    lidar if split in lidar_splits else None, symmetric_labels)
          for split, count in num_frames_per_split.items() for index in range(int(count))]
  if num_workers > 1 and len(jobs) > 1:
    with worker_pool.process_pool(num_workers) as pool:
      # Small chunks (16 frames, about a second): the last ones leave a core idle only
      # that long, where len / num_workers frames a chunk would leave it idle for many.
      frames = list(pool.map(_render_and_write, jobs, chunksize=16))
  else:
    frames = [_render_and_write(job) for job in jobs]
  for split in num_frames_per_split:
    release.write_metadata(root, SUBSET, split, [f for f in frames if f.split == split])
  return root


@dataclasses.dataclass(frozen=True)
class _FrameJob:
  """Everything one worker needs to render and write one frame (picklable)."""
  out_dir: pathlib.Path
  seed: int
  split: str
  index: int
  image_size: tuple[int, int]
  num_objects: tuple[int, int]
  nocs_downscale: float
  write_depth: bool
  normalization: str = "diagonal"
  map_alignment: str = "block"
  lidar: LidarPattern | None = None
  symmetric_labels: str = "arbitrary"


def _render_and_write(job: _FrameJob) -> release.Frame:
  """Renders frame `job.index` of `job.split` and writes its maps, image and depth."""
  cv2.setNumThreads(1)  # One frame per process; the pool provides the parallelism.
  out = render.render_frame(frame_rng(job.seed, job.split, job.index), job.image_size,
                            num_objects=job.num_objects, nocs_downscale=job.nocs_downscale,
                            normalization=job.normalization,
                            map_alignment=job.map_alignment, lidar=job.lidar,
                            symmetric_labels=job.symmetric_labels)
  image_name, omninocs_name = frame_names(job.split, job.index)
  frame = release.Frame(image_name=image_name, omninocs_name=omninocs_name,
                        nocs_image_downscale=job.nocs_downscale,
                        intrinsics=out["intrinsics"], objects=out["objects"], subset=SUBSET,
                        split=job.split, image_size=job.image_size)
  release.write_frame_maps(job.out_dir / RELEASE_DIR, frame, out["nocs_raw"], out["instances"])
  _write_png(images_root(job.out_dir) / image_name, cv2.cvtColor(out["image"], cv2.COLOR_RGB2BGR))
  if job.write_depth:
    mm = np.round(out["depth"] / DEPTH_UNITS)
    _write_png(depth_root(job.out_dir) / image_name,
               np.where(mm < 65535, mm, 0).astype(np.uint16))  # Beyond 65.5 m: no depth.
  return frame


def _write_png(path: pathlib.Path, image: np.ndarray) -> None:
  path.parent.mkdir(parents=True, exist_ok=True)
  if not cv2.imwrite(str(path), image):
    raise OSError(f"cannot write {path}")
