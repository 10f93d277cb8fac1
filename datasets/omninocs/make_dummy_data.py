"""Regenerates `dummy_data/` (the builder test's manual_dir) with the project's own writers.

  python datasets/omninocs/make_dummy_data.py [--out=datasets/omninocs/dummy_data]

Layout (that of `<manual_dir>`, see MANUAL_DOWNLOAD_INSTRUCTIONS):

  omninocs/synthetic_{train,val}_metadata.json + maps   synthetic scenes (downscale 1),
                                                        rendered by data.synthetic
  omninocs/kitti_train_metadata.json + maps             synthetic scenes written as a
                                                        second subset (downscale 2), plus
                                                        * a frame with no objects,
                                                        * a block of unknown (65535) pixels,
                                                        * one BAD frame (image missing),
                                                          which the builder must skip
  images/<subset>/<image_name>                          the RGB PNGs

Expected examples per config: synthetic train 3 / val 2; kitti train 3 (+1 bad,
skipped); all train 6 / val 2. Everything is deterministic (fixed seeds), so
rerunning rewrites identical files.
"""

import pathlib
import shutil
import tempfile
import types

from absl import flags
import cv2
import numpy as np

from nocsformer_jax import cli
from nocsformer_jax.data import release
from nocsformer_jax.data import synthetic

IMAGE_SIZE = (48, 64)  # (H, W): tiny, the whole folder stays ~100 kB.
SYNTHETIC_FRAMES = {"train": 3, "val": 2}
KITTI_DOWNSCALE = 2.0
EXPECTED = {
    "synthetic": {"train": 3, "val": 2},
    "kitti": {"train": 3},
    "all": {"train": 6, "val": 2},
}
BAD_FRAME = "kitti/train/bad_missing_image"


def _kitti_frames(out: pathlib.Path) -> None:
  root = out / "omninocs"
  images = out / "images" / "kitti"
  frames = []
  for index in range(3):
    # "as_rendered": the committed fixture predates dataset 1.4.0's turned symmetric
    # labels, and the builder's tests need release-format frames, not those labels.
    rendered = synthetic.render_frame(np.random.default_rng([7, index]), IMAGE_SIZE,
                                      num_objects=(2, 3), nocs_downscale=KITTI_DOWNSCALE,
                                      symmetric_labels="as_rendered")
    name = f"kitti/train/{index:06d}"
    image_name = f"training/image_2/{index:06d}.png"
    objects = rendered["objects"]
    nocs_raw, instances = rendered["nocs_raw"], rendered["instances"].copy()
    if index == 1:  # No objects: empty maps, kept as a valid frame.
      objects = []
      nocs_raw = np.zeros_like(nocs_raw)
      instances = np.zeros_like(instances)
    elif index == 2:  # Unknown pixels on the background.
      background = np.argwhere(instances == release.BACKGROUND_ID)
      for r, c in background[:12]:
        instances[r, c] = release.UNKNOWN_ID
    frame = release.Frame(image_name=image_name, omninocs_name=name,
                          nocs_image_downscale=KITTI_DOWNSCALE,
                          intrinsics=rendered["intrinsics"], objects=objects, subset="kitti",
                          split="train", image_size=IMAGE_SIZE)
    release.write_frame_maps(root, frame, nocs_raw, instances)
    path = images / image_name
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rendered["image"], cv2.COLOR_RGB2BGR))
    frames.append(frame)
  # A bad frame: valid maps, but its image is not in images/kitti.
  bad = release.Frame(image_name="training/image_2/missing.png", omninocs_name=BAD_FRAME,
                      nocs_image_downscale=frames[0].nocs_image_downscale,
                      intrinsics=frames[0].intrinsics, objects=frames[0].objects,
                      subset="kitti", split="train", image_size=IMAGE_SIZE)
  release.write_frame_maps(root, bad, release.read_nocs_raw(root, frames[0]),
                           release.read_instances(root, frames[0]))
  release.write_metadata(root, "kitti", "train", frames[:1] + [bad] + frames[1:])


def write_dummy_data(out: pathlib.Path) -> pathlib.Path:
  """(Re)writes the dummy manual_dir at `out`; returns it."""
  out = pathlib.Path(out)
  if out.exists():
    shutil.rmtree(out)
  with tempfile.TemporaryDirectory() as tmp:
    synthetic.generate_release(tmp, SYNTHETIC_FRAMES, IMAGE_SIZE, seed=0, write_depth=False,
                               symmetric_labels="as_rendered")
    shutil.copytree(pathlib.Path(tmp) / "omninocs", out / "omninocs")
    shutil.copytree(pathlib.Path(tmp) / "images", out / "images")
  _kitti_frames(out)
  return out


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> types.SimpleNamespace:
  """The command line's flags."""
  return types.SimpleNamespace(
      out=flags.DEFINE_string("out", str(pathlib.Path(__file__).parent / "dummy_data"),
                              "Folder to (re)write.", flag_values=flag_values))


def main(argv, defined: types.SimpleNamespace) -> int:
  cli.no_arguments(argv)
  out = write_dummy_data(pathlib.Path(defined.out.value))
  files = [p for p in out.rglob("*") if p.is_file()]
  print(f"wrote {len(files)} files ({sum(p.stat().st_size for p in files) / 1024:.0f} kB) to {out}")
  return 0


if __name__ == "__main__":
  cli.run(main, define_flags)
