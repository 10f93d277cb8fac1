r"""Rebuilds this fixture from a git clone of open-mmlab/mmdetection3d (see README.md).

  python tests/data/kitti/extract_from_mmdet3d.py MMDET3D_GIT_DIR [COMMIT]

Images and point clouds are copied byte for byte, except that frame 000000's point
cloud (mmdetection3d's 800-point test cloud, which has no return on the frame's
pedestrian) gets the 377 returns of that pedestrian back from mmdetection3d's
ground-truth database (`kitti_gt_database/0_Pedestrian_0.bin`, stored relative to the
box's bottom centre; shifted back by `box3d_lidar` of `kitti_dbinfos_train.pkl`). mmdetection3d keeps these frames'
calibration and labels in its "info" pickles, not in KITTI's text files; this script
writes them back in the KITTI object format (`calib/<id>.txt`, `label_2/<id>.txt`).
The pickles are read with an unpickler that accepts only NumPy arrays and plain
containers.
"""

import io
import pathlib
import pickle
import subprocess
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
COMMIT = "fe25f7a51d36e3702f961e198894580d83c4387b"
# frame id -> (image, point cloud, info pickle) in the mmdetection3d tree.
FRAMES = {
    "000000": ("tests/data/kitti/training/image_2/000000.png",
               "tests/data/kitti/training/velodyne/000000.bin",
               "tests/data/kitti/kitti_infos_train.pkl"),
    "000008": ("demo/data/kitti/000008.png", "demo/data/kitti/000008.bin",
               "demo/data/kitti/000008.pkl"),
}
# frame id -> (gt-database points, dbinfos pickle, class, index): returns appended to the cloud.
GT_DATABASE = {
    "000000": ("tests/data/kitti/kitti_gt_database/0_Pedestrian_0.bin",
               "tests/data/kitti/kitti_dbinfos_train.pkl", "Pedestrian", 0),
}
# mmdetection3d's KITTI label indices (metainfo "categories" of its info files).
LABEL_NAMES = {0: "Pedestrian", 1: "Cyclist", 2: "Car", 3: "Van", 4: "Truck",
               5: "Person_sitting", 6: "Tram", 7: "Misc", -1: "DontCare"}


class _ArraysOnly(pickle.Unpickler):

  def find_class(self, module, name):
    if module.split(".")[0] == "numpy" or (module, name) in {
        ("_codecs", "encode"), ("collections", "OrderedDict")}:
      return super().find_class(module, name)
    raise pickle.UnpicklingError(f"refusing {module}.{name}")


def _show(git_dir: str, commit: str, path: str) -> bytes:
  return subprocess.run(["git", "-C", git_dir, "show", f"{commit}:{path}"], check=True,
                        capture_output=True).stdout


def _gt_database_points(git_dir: str, commit: str, points: str, infos: str, name: str,
                       index: int) -> np.ndarray:
  """`(N, 4)` float32 returns of a ground-truth database entry, back in the LiDAR frame."""
  entry = _ArraysOnly(io.BytesIO(_show(git_dir, commit, infos))).load()[name][index]
  assert entry["path"] == points.split("/", 3)[-1], entry["path"]
  cloud = np.frombuffer(_show(git_dir, commit, points), np.float32).reshape(-1, 4).copy()
  assert len(cloud) == entry["num_points_in_gt"]
  cloud[:, :3] += np.asarray(entry["box3d_lidar"][:3], np.float32)
  return cloud


def _row(values, fmt: str) -> str:
  return " ".join(fmt % v for v in np.asarray(values, np.float64).reshape(-1))


def calib_text(info: dict) -> str:
  """KITTI `calib/<id>.txt`: P0..P3 (3x4), R0_rect (3x3), Tr_velo_to_cam, Tr_imu_to_velo (3x4)."""
  cams = info["images"]
  lines = [f"P{k}: " + _row(np.asarray(cams[f"CAM{k}"]["cam2img"])[:3, :4], "%.12e")
           for k in range(4)]
  lines.append("R0_rect: " + _row(np.asarray(cams["R0_rect"])[:3, :3], "%.6e"))
  lidar = info["lidar_points"]
  lines.append("Tr_velo_to_cam: " + _row(np.asarray(lidar["Tr_velo_to_cam"])[:3], "%.6e"))
  lines.append("Tr_imu_to_velo: " + _row(np.asarray(lidar["Tr_imu_to_velo"])[:3], "%.6e"))
  return "\n".join(lines) + "\n"


def label_text(info: dict) -> str:
  """KITTI `label_2/<id>.txt`; mmdetection3d's `bbox_3d` is (x, y, z, l, h, w, rotation_y)."""
  lines = []
  for obj in info["instances"]:
    x, y, z, l, h, w, ry = obj["bbox_3d"]
    name = LABEL_NAMES[obj["bbox_label"]]
    fields = [obj["truncated"], obj["occluded"], obj["alpha"], *obj["bbox"], h, w, l, x, y, z, ry]
    text = [name, "%.2f" % fields[0], "%d" % fields[1]] + ["%.2f" % v for v in fields[2:]]
    lines.append(" ".join(text))
  return "\n".join(lines) + "\n"


def main(git_dir: str, commit: str = COMMIT) -> None:
  training = HERE / "training"
  for frame_id, (image, points, infos) in FRAMES.items():
    data = _ArraysOnly(io.BytesIO(_show(git_dir, commit, infos))).load()
    (info,) = [d for d in data["data_list"]
               if d["images"]["CAM2"]["img_path"] == f"{frame_id}.png"]
    for folder, source in (("image_2", image), ("velodyne", points)):
      path = training / folder / (frame_id + pathlib.PurePosixPath(source).suffix)
      path.parent.mkdir(parents=True, exist_ok=True)
      payload = _show(git_dir, commit, source)
      if folder == "velodyne" and frame_id in GT_DATABASE:
        payload += _gt_database_points(git_dir, commit, *GT_DATABASE[frame_id]).tobytes()
      path.write_bytes(payload)
    for folder, text in (("calib", calib_text(info)), ("label_2", label_text(info))):
      path = training / folder / f"{frame_id}.txt"
      path.parent.mkdir(parents=True, exist_ok=True)
      path.write_text(text)


if __name__ == "__main__":
  main(*sys.argv[1:])
