"""Release format: exact round trips, file channel order, paths, JSON parsing."""

import json
import struct
import zlib

import numpy as np
import pytest

from nocsformer_jax.data import release


def _decode_png16(path):
  """Minimal independent PNG decoder (16-bit gray / RGBA, non-interlaced) -> file order."""
  data = open(path, "rb").read()
  assert data[:8] == b"\x89PNG\r\n\x1a\n"
  pos, idat, header = 8, b"", None
  while pos < len(data):
    length, kind = struct.unpack(">I4s", data[pos:pos + 8])
    body = data[pos + 8:pos + 8 + length]
    if kind == b"IHDR":
      header = struct.unpack(">IIBBBBB", body)
    elif kind == b"IDAT":
      idat += body
    pos += 12 + length
  width, height, depth, colour, _, _, interlace = header
  assert depth == 16 and interlace == 0
  channels = {0: 1, 2: 3, 4: 2, 6: 4}[colour]
  bpp, stride = 2 * channels, 2 * channels * width
  raw = zlib.decompress(idat)
  out, prev = bytearray(), bytearray(stride)
  for row in range(height):
    filt, line = raw[row * (stride + 1)], bytearray(raw[row * (stride + 1) + 1:(row + 1) * (stride + 1)])
    for i in range(stride):
      a = line[i - bpp] if i >= bpp else 0
      b, c = prev[i], (prev[i - bpp] if i >= bpp else 0)
      if filt == 1:
        line[i] = (line[i] + a) & 255
      elif filt == 2:
        line[i] = (line[i] + b) & 255
      elif filt == 3:
        line[i] = (line[i] + (a + b) // 2) & 255
      elif filt == 4:
        p = a + b - c
        pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
        line[i] = (line[i] + (a if pa <= pb and pa <= pc else b if pb <= pc else c)) & 255
    out += line
    prev = line
  return np.frombuffer(bytes(out), ">u2").reshape(height, width, channels)


def _encode_png16_rgba(path, array):
  """Minimal independent PNG encoder: (h, w, 4) uint16 in file order, filter 0."""
  h, w, _ = array.shape
  rows = b"".join(b"\x00" + array[i].astype(">u2").tobytes() for i in range(h))
  def chunk(kind, body):
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
  png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 6, 0, 0, 0))
         + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_bytes(png)


def _frame(name="scene/0001", objects=None, **kw):
  return release.Frame(image_name="img/0001.png", omninocs_name=name, nocs_image_downscale=1.0,
                       intrinsics=np.array([50.0, 51.0, 3.0, 2.5]),
                       objects=[] if objects is None else objects, **kw)


def _object(object_id=1, **kw):
  rng = np.random.default_rng(object_id)
  q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
  q *= np.sign(np.linalg.det(q))
  return release.ObjectAnnotation(object_id=object_id, category="chair", rotation=q,
                                  translation=rng.normal(size=3), size=rng.uniform(.1, 2, 3), **kw)


def _maps(rng, h=5, w=6):
  raw = rng.integers(0, 65536, (h, w, 4), dtype=np.uint16)
  raw[0, 0] = [0, 0, 0, 0]
  raw[0, 1] = [65535, 65535, 65535, 65535]
  inst = rng.integers(0, 65536, (h, w), dtype=np.uint16)
  inst[0, :2] = [0, release.UNKNOWN_ID]
  return raw, inst


def test_write_read_exact(tmp_path):
  raw, inst = _maps(np.random.default_rng(0))
  frame = _frame()
  release.write_frame_maps(tmp_path, frame, raw, inst)
  np.testing.assert_array_equal(release.read_nocs_raw(tmp_path, frame), raw)
  np.testing.assert_array_equal(release.read_instances(tmp_path, frame), inst)
  assert release.read_nocs_raw(tmp_path, frame).dtype == np.uint16
  nocs, valid = release.read_nocs(tmp_path, frame)
  np.testing.assert_allclose(nocs, raw[..., :3] / 65535.0, atol=1e-7)
  np.testing.assert_array_equal(valid, raw[..., 3] != 0)


def test_written_channel_order_matches_independent_decoder(tmp_path):
  raw, inst = _maps(np.random.default_rng(1))
  frame = _frame()
  release.write_frame_maps(tmp_path, frame, raw, inst)
  np.testing.assert_array_equal(_decode_png16(release.nocs_path(tmp_path, frame)), raw)
  np.testing.assert_array_equal(_decode_png16(release.instances_path(tmp_path, frame))[..., 0], inst)


def test_reads_file_order_written_by_independent_encoder(tmp_path):
  raw = np.zeros((2, 3, 4), np.uint16)
  raw[..., 0], raw[..., 1], raw[..., 2], raw[..., 3] = 1000, 20000, 40000, 65535  # X, Y, Z, valid.
  frame = _frame()
  _encode_png16_rgba(release.nocs_path(tmp_path, frame), raw)
  got = release.read_nocs_raw(tmp_path, frame)
  np.testing.assert_array_equal(got[0, 0], [1000, 20000, 40000, 65535])


def test_pil_sees_x_in_first_channel(tmp_path):
  from PIL import Image  # PIL reduces 16-bit RGBA to the high bytes, enough for the order.
  raw = np.zeros((2, 2, 4), np.uint16)
  raw[..., 0], raw[..., 1], raw[..., 2], raw[..., 3] = 0x1100, 0x2200, 0x3300, 0xFFFF
  frame = _frame()
  release.write_frame_maps(tmp_path, frame, raw, np.zeros((2, 2), np.uint16))
  pixel = np.asarray(Image.open(release.nocs_path(tmp_path, frame)))[0, 0]
  np.testing.assert_array_equal(pixel[:4], [0x11, 0x22, 0x33, 0xFF])


def test_raw_from_nocs_quantises_and_zeroes_invalid():
  nocs = np.array([[[0.0, 0.5, 1.0], [0.25, 0.25, 0.25]]])
  raw = release.raw_from_nocs(nocs, np.array([[True, False]]))
  np.testing.assert_array_equal(raw[0, 0], [0, 32768, 65535, 65535])
  np.testing.assert_array_equal(raw[0, 1], [0, 0, 0, 0])


def test_metadata_round_trip_exact_and_keeps_empty_frames(tmp_path):
  frames = [_frame("a/1", [_object(3, score=0.75, box2d=np.array([1., 2., 30., 40.])), _object(9)],
                   image_size=(480, 640)),
            _frame("a/2", [])]
  path = release.write_metadata(tmp_path, "REAL275", "val", frames)
  assert path.name == "NOCSreal275_val_metadata.json"
  got = list(release.read_frames(tmp_path))
  assert [f.omninocs_name for f in got] == ["a/1", "a/2"]
  assert got[1].objects == [] and got[0].subset == "NOCSreal275" and got[0].split == "val"
  assert got[0].image_size == (480, 640) and got[1].image_size is None
  for a, b in zip(frames[0].objects, got[0].objects):
    assert a.object_id == b.object_id and a.category == b.category and a.score == b.score
    np.testing.assert_array_equal(a.rotation, b.rotation)  # Exact float64 round trip.
    np.testing.assert_array_equal(a.translation, b.translation)
    np.testing.assert_array_equal(a.size, b.size)
  np.testing.assert_array_equal(got[0].objects[0].box2d, [1, 2, 30, 40])
  assert got[0].objects[1].score is None and got[0].objects[1].box2d is None
  np.testing.assert_array_equal(got[0].intrinsics, [50, 51, 3, 2.5])


def test_metadata_files_sorted_and_filtered(tmp_path):
  for subset, split in (("waymo", "train"), ("kitti", "val"), ("KITTI", "train")):
    release.write_metadata(tmp_path, subset, split, [])
  listed = release.metadata_files(tmp_path)
  assert [(s, p) for s, p, _ in listed] == [("kitti", "train"), ("kitti", "val"), ("waymo", "train")]
  assert [(s, p) for s, p, _ in release.metadata_files(tmp_path, subset="Kitti3D")] == [
      ("kitti", "train"), ("kitti", "val")]
  assert [(s, p) for s, p, _ in release.metadata_files(tmp_path, split="train")] == [
      ("kitti", "train"), ("waymo", "train")]


def test_canonical_subset():
  assert release.canonical_subset("objectron") == "Objectron"
  assert release.canonical_subset("ARKITSCENES") == "ARKitScenes"
  assert release.canonical_subset("real275") == "NOCSreal275"
  assert release.canonical_subset("Synthetic") == "synthetic"
  assert set(release.SUBSETS) >= {"kitti", "vkitti", "nuscenes", "waymo", "cityscapes", "hypersim",
                                  "Objectron", "ARKitScenes", "NOCSreal275", "sunrgbd", "synthetic"}
  with pytest.raises(release.ReleaseError, match="unknown subset 'coco'"):
    release.canonical_subset("coco")


@pytest.mark.parametrize("path", ["/etc/passwd", "../outside", "a/../../b", "C:/x", "..", ""])
def test_resolve_refuses_escaping_paths(tmp_path, path):
  with pytest.raises(release.ReleaseError, match="frame 'f1'"):
    release.resolve(tmp_path, path, frame_name="f1")


def test_resolve_accepts_inner_paths(tmp_path):
  assert release.resolve(tmp_path, "a/../b/c.png") == tmp_path / "b" / "c.png"


def test_escaping_omninocs_name_refused_on_read_and_write(tmp_path):
  frame = _frame("../evil")
  with pytest.raises(release.ReleaseError, match="escapes"):
    release.read_nocs_raw(tmp_path, frame)
  raw, inst = _maps(np.random.default_rng(0))
  with pytest.raises(release.ReleaseError, match="escapes"):
    release.write_frame_maps(tmp_path / "root", frame, raw, inst)
  assert not (tmp_path / "evil_nocs.png").exists()


def test_missing_and_undecodable_maps_name_the_frame(tmp_path):
  frame = _frame("s/missing")
  with pytest.raises(release.ReleaseError, match="'s/missing'.*missing"):
    release.read_nocs_raw(tmp_path, frame)
  (tmp_path / "s").mkdir()
  (tmp_path / "s" / "missing_instances.png").write_bytes(b"not a png")
  with pytest.raises(release.ReleaseError, match="'s/missing'.*cannot be decoded"):
    release.read_instances(tmp_path, frame)


def test_write_rejects_wrong_dtype(tmp_path):
  with pytest.raises(release.ReleaseError, match="uint16"):
    release.write_frame_maps(tmp_path, _frame(), np.zeros((2, 2, 4), np.uint8),
                             np.zeros((2, 2), np.uint16))


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("intrinsics"), "lacks 'intrinsics'"),
    (lambda d: d["objects"][0].update(rotation=[[1, 0], [0, 1]]), r"rotation has shape \(2, 2\)"),
    (lambda d: d["objects"][0].update(object_id="x"), "object_id 'x' is not an integer"),
    (lambda d: d["objects"][0].pop("size"), "lacks 'size'"),
    (lambda d: d.update(nocs_image_downscale="2"), "nocs_image_downscale"),
    (lambda d: d.update(nocs_image_downscale=10**400), "nocs_image_downscale .* out of range"),
    (lambda d: d["intrinsics"].update(fx="abc"), "intrinsics is not numeric"),
    (lambda d: d["intrinsics"].update(fx=[1.0, 2.0]), "intrinsics is not numeric"),
    (lambda d: d.update(intrinsics=[[1.0, 2.0], [3.0]]), "intrinsics is not numeric"),
    (lambda d: d.update(intrinsics="K"), "intrinsics is not numeric"),
    (lambda d: d.update(intrinsics=[1.0, 2.0, 3.0]), r"intrinsics has shape \(3,\)"),
])
def test_frame_from_json_errors_name_the_frame(mutate, message):
  d = release.frame_to_json(_frame("frame/7", [_object(1)]))
  mutate(d)
  with pytest.raises(release.ReleaseError, match=r"frame 'frame/7'.*" + message):
    release.frame_from_json(d)


def test_read_frames_names_file_and_entry(tmp_path):
  good = release.frame_to_json(_frame("ok"))
  (tmp_path / "kitti_train_metadata.json").write_text(json.dumps([good, {"omninocs_name": "bad"}]))
  with pytest.raises(release.ReleaseError, match="kitti_train_metadata.json entry 1: frame 'bad'"):
    list(release.read_frames(tmp_path))
