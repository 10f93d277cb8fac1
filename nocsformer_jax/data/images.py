"""Source RGB images of release frames: where they live and how they decode to 8-bit RGB.

A frame's image is `<images_root>/<subset>/<image_name>` (SPEC §3: the release
ships no images; each source dataset's images are laid out under its subset
name). The TFDS build and `validate_release --images` read them through this
module, so both accept and refuse the same files:

  * 8-bit RGB PNGs are kept byte for byte (`read_image` returns no array);
  * 16-bit grey or colour images are scaled by 255 / 65535 (PIL's own
    conversion of 16-bit grey clips at 255, which turns a typical image white;
    for 16-bit colour PNGs PIL gives the high bytes);
  * any other 8-bit mode (grey, palette, RGBA, JPEG) is converted to RGB;
  * 32-bit integer or float images have no defined range and are refused.

Pixel arrays are the stored ones: EXIF orientation is not applied, because the
source datasets' intrinsics and boxes refer to the stored pixels.
"""

import pathlib
from typing import Any

import numpy as np

from nocsformer_jax.data import release


class ImageError(release.ReleaseError):
  """An image is missing, undecodable or of an unsupported pixel type; names the frame."""


def image_path(images_root: Any, frame: release.Frame) -> pathlib.Path:
  """`<images_root>/<subset>/<image_name>`, refusing paths that leave the subset folder."""
  return release.resolve(pathlib.Path(images_root) / frame.subset, frame.image_name,
                         frame_name=frame.omninocs_name)


def _png_bit_depth(path: pathlib.Path) -> int:
  """Bits per channel from a PNG's IHDR chunk (byte 24 of the file)."""
  with open(path, "rb") as f:
    header = f.read(25)
  return header[24] if len(header) == 25 else 0


def read_image(path: pathlib.Path, frame_name: str) -> tuple[np.ndarray | None, tuple[int, int]]:
  """Decodes an image fully (so truncated files are caught) and returns its RGB pixels.

  Returns:
    `(rgb, (H, W))`: `rgb` is `(H, W, 3)` uint8, or None when the file is an
    8-bit RGB PNG whose bytes can be stored as they are.

  Raises:
    ImageError: naming the frame and the file.
  """
  from PIL import Image  # pylint: disable=g-import-not-at-top
  where = f"frame {frame_name!r}: image {str(path)!r}"
  if not path.is_file():
    raise ImageError(f"{where} is missing")
  try:
    with Image.open(path) as im:
      im.load()
      hw = (im.height, im.width)
      if im.format == "PNG" and im.mode == "RGB" and _png_bit_depth(path) == 8:
        return None, hw
      if im.mode.startswith("I;16"):
        grey = (np.asarray(im).astype(np.uint32) * 255 + 32767) // 65535
        return np.repeat(grey.astype(np.uint8)[..., None], 3, axis=-1), hw
      if im.mode in ("I", "F"):
        raise ImageError(f"{where} has 32-bit {im.mode!r} pixels; expected an 8- or 16-bit "
                         "grey or colour image")
      return np.asarray(im.convert("RGB"), np.uint8), hw
  except (OSError, ValueError) as e:
    raise ImageError(f"{where} cannot be decoded: {e}") from None

