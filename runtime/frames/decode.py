"""Encoded images (stills, a bag's CompressedImage, a stream's JPEG packets) to pixels, header first.

A 48 KB PNG can declare 20000x20000 pixels and take gigabytes to decode, so every encoded frame's size is read
from its header (Pillow reads only the header) and one above MAX_PIXELS is refused before it is decoded.
`--max-pixels N` (or set_max_pixels) raises the limit for recordings that really are that large.

Stills are decoded as open_clip's users decode them, `PIL.Image.open(path).convert("RGB")`: no EXIF rotation
(a phone photo's boxes are in its stored pixel grid, as PIL gives it) and 16-bit PNGs reduced as Pillow does.
Video frames, bags and streams keep OpenCV's decoder, which their tick rule and speed were measured with.
"""

from __future__ import annotations

import io
import warnings

import cv2
import numpy as np
from PIL import Image

from ..base.errors import CookstateError

DEFAULT_MAX_PIXELS = 50_000_000  # 8K UHD is 33 MP; a frame above this is refused unless the limit is raised
_limit = {"pixels": DEFAULT_MAX_PIXELS}


def set_max_pixels(pixels: int) -> None:
    if isinstance(pixels, bool) or not isinstance(pixels, int) or pixels < 1:
        raise CookstateError(f"--max-pixels must be a whole number ≥ 1, got {pixels!r}")
    _limit["pixels"] = pixels


def max_pixels() -> int:
    return _limit["pixels"]


def _header(data: bytes) -> Image.Image | None:
    """Pillow's lazy open, which reads the header only; None where Pillow does not know the format. Pillow's
    own bomb guard is set aside for ours (one limit, one message)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        previous, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
        try:
            return Image.open(io.BytesIO(data))
        except Exception:  # noqa: BLE001 - any header Pillow cannot parse
            return None
        finally:
            Image.MAX_IMAGE_PIXELS = previous


def _check_size(width: int, height: int, what: str) -> None:
    if width * height > _limit["pixels"]:
        raise CookstateError(
            f"{what} is {width}x{height} = {width * height / 1e6:.0f} megapixels, above the limit of "
            f"{_limit['pixels'] / 1e6:g}; decoding it would take gigabytes (pass --max-pixels N to allow it)"
        )


def decode_still(data: bytes, what: str) -> np.ndarray:
    """BGR uint8 pixels of an image file's bytes, as PIL.Image.open(...).convert("RGB") gives them."""
    image = _header(data)
    if image is None:
        raise CookstateError(f"{what}: not an image format cookstate can decode")
    _check_size(image.width, image.height, what)
    try:
        rgb = np.asarray(image.convert("RGB"))
    except Exception as exc:  # noqa: BLE001 - a truncated or corrupt body behind a valid header
        raise CookstateError(f"{what}: the image data is damaged ({exc})") from None
    return np.ascontiguousarray(rgb[:, :, ::-1])


def decode_frame(data: np.ndarray, what: str) -> np.ndarray | None:
    """BGR uint8 pixels of an encoded frame (JPEG, PNG) by OpenCV, its size checked from its header first;
    None where it cannot be decoded (the caller's bad-frame policy decides)."""
    if not data.size:
        return None
    image = _header(data.tobytes())
    if image is not None:
        _check_size(image.width, image.height, what)
    return cv2.imdecode(data, cv2.IMREAD_COLOR)
