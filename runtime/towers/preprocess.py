"""Crop a gaze region and reproduce open_clip's eval transform exactly, without torch.

open_clip's eval transform, per `resize_mode` of a pretrained config, on a PIL image:
- shortest: torchvision Resize(size) (short side to size), CenterCrop(size);
- longest: ResizeKeepRatio(size, longest=1) (long side to size, the other rounded), CenterCropOrPad(size,
  fill=fill_color), which pads the short side with the fill grey level;
- squash: Resize((size, size)), the aspect ratio not kept;
then RGB, ToTensor (/255) and Normalize(mean, std). The resampling (bicubic or bilinear) is PIL's: cv2's
uses other kernels and no antialiasing, which moves pixels by tens of grey levels, so PIL does it here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image

from ..base.errors import CookstateError
from ..base.files import check_int, check_text
from .manifest import INTERPOLATIONS, RESIZE_MODES  # noqa: F401 (RESIZE_MODES: read here too)

_PIL_FILTERS = {"bicubic": Image.Resampling.BICUBIC, "bilinear": Image.Resampling.BILINEAR}
assert tuple(_PIL_FILTERS) == INTERPOLATIONS  # every filter a manifest may name
# The long side of a region may be at most this many times its short side. The shortest-side resize makes
# an image of 224 x (224 * ratio) pixels before the centre crop keeps 224 x 224 of it, so the bound keeps
# time and memory to about MAX_ASPECT_RATIO crops' worth (~6 MB), and the model still sees 1/16 of the
# region or more; a 1x4000 strip would need 224x896000 pixels (~0.8 GB) to show CLIP a 1x1 speck of it.
MAX_ASPECT_RATIO = 16


@dataclass(frozen=True)
class Region:
    name: str
    x: int
    y: int
    w: int
    h: int
    whole: bool = False  # the whole of each frame, whatever its size (the box: the first frame's)

    def __post_init__(self) -> None:
        check_text(self.name, "region name")  # the name goes into series.csv, run.json and recognizers

    def in_frame(self, frame_width: int, frame_height: int) -> "Region":
        """The box this region covers in a frame of this size: itself, or the frame where it is `whole`."""
        if self.whole and (self.w, self.h) != (frame_width, frame_height):
            return Region(self.name, 0, 0, frame_width, frame_height, whole=True)
        return self

    @classmethod
    def from_box(cls, name: str, box, what: str) -> "Region":
        """A region from `[x, y, w, h]` as files and params hold it: four whole numbers ≥ 0, else an error
        naming `what` (the file and key, or the param)."""
        if not isinstance(box, (list, tuple)) or len(box) != 4:
            raise CookstateError(f"{what} must be [x, y, w, h] in whole pixels, got {box!r}")
        x, y, w, h = (check_int(value, f"{what} [x, y, w, h]", minimum=0) for value in box)
        return cls(name, x, y, w, h)

    @classmethod
    def parse(cls, text: str) -> "Region":
        """`NAME=x,y,w,h` in pixels."""
        name, sep, box = text.partition("=")
        try:
            if not sep or not name:
                raise ValueError
            x, y, w, h = (int(v) for v in box.split(","))
        except ValueError:
            raise CookstateError(f"--region {text!r} is not NAME=x,y,w,h with whole pixel numbers") from None
        return cls(name, x, y, w, h)

    @property
    def box(self) -> list[int]:
        return [self.x, self.y, self.w, self.h]

    def check_inside(self, frame_width: int, frame_height: int, where: str = "the frame") -> None:
        """A region that can be scored in a frame of this size: not empty, inside it, not too thin."""
        if self.w <= 0 or self.h <= 0:
            raise CookstateError(f"region {self.name!r} ({self.x},{self.y},{self.w},{self.h}) is empty")
        if max(self.w, self.h) > MAX_ASPECT_RATIO * min(self.w, self.h):
            raise CookstateError(
                f"region {self.name!r} ({self.x},{self.y},{self.w},{self.h}) in {where} is {self.w}x{self.h} pixels; "
                f"its long side may be at most {MAX_ASPECT_RATIO} times its short side (the model would see "
                "only a small centre square of it): choose a squarer region"
            )
        if self.x < 0 or self.y < 0 or self.x + self.w > frame_width or self.y + self.h > frame_height:
            raise RegionOutsideFrame(
                f"region {self.name!r} ({self.x},{self.y},{self.w},{self.h}) lies outside {where}, "
                f"which is {frame_width}x{frame_height} (width x height)"
            )


class RegionOutsideFrame(CookstateError):
    """A box that does not fit this frame: that frame's fault in a recording whose frame size changes."""


def full_region(width: int, height: int) -> Region:
    """The whole frame, the region used when none is given: it follows each frame's size."""
    return Region("full", 0, 0, width, height, whole=True)


def resized_size(width: int, height: int, size: int) -> tuple[int, int]:
    """torchvision Resize(int): the short side becomes `size`, the long side is truncated, not rounded."""
    if width <= height:
        return size, int(size * height / width)
    return int(size * width / height), size


def longest_side_size(width: int, height: int, size: int) -> tuple[int, int]:
    """open_clip ResizeKeepRatio(size, longest=1): the long side becomes `size`, the other is rounded
    half to even (Python's round), at least 1 pixel."""
    ratio = max(height / size, width / size)
    return max(1, round(width / ratio)), max(1, round(height / ratio))


def center_crop_offsets(width: int, height: int, size: int) -> tuple[int, int]:
    """torchvision CenterCrop: offsets rounded half to even, as Python's round does."""
    return int(round((width - size) / 2.0)), int(round((height - size) / 2.0))


def pad_to_size(image: np.ndarray, size: int, fill: int) -> np.ndarray:
    """open_clip center_crop_or_pad's padding: a side shorter than `size` gets (missing // 2) pixels of
    `fill` before it and the rest after it."""
    height, width = image.shape[:2]
    if width >= size and height >= size:
        return image
    new_height, new_width = max(height, size), max(width, size)
    top, left = (new_height - height) // 2, (new_width - width) // 2
    padded = np.full((new_height, new_width, image.shape[2]), fill, dtype=image.dtype)
    padded[top : top + height, left : left + width] = image
    return padded


class Preprocessor:
    """BGR frame + regions -> a reusable float32 batch (N, 3, S, S), as open_clip's transform makes it."""

    def __init__(self, preprocess: dict):
        """`preprocess`: the manifest's entry, which read_manifest has checked (square size, known modes)."""
        size = preprocess["size"]
        self.size = int(size[0] if isinstance(size, (list, tuple)) else size)
        self.resize_mode = preprocess["resize_mode"]
        self.resample = _PIL_FILTERS[preprocess["interpolation"]]
        self.fill_color = int(preprocess.get("fill_color", 0))  # absent in folders exported before 'longest'
        mean = np.asarray(preprocess["mean"], dtype=np.float32)
        std = np.asarray(preprocess["std"], dtype=np.float32)
        # Same float32 operations as ToTensor + Normalize, tabulated once per grey level and channel.
        levels = np.arange(256, dtype=np.float32) / np.float32(255)
        self._lut = ((levels[None, :] - mean[:, None]) / std[:, None]).astype(np.float32)  # (3, 256)
        self._batch = np.empty((0, 3, self.size, self.size), dtype=np.float32)

    def _resize(self, crop: np.ndarray) -> np.ndarray:
        """Resized and centre-cropped, in the crop's channel order: PIL filters each channel alone with the
        same coefficients, so resizing BGR and swapping channels after equals resizing RGB (tested)."""
        height, width = crop.shape[:2]
        if self.resize_mode == "squash":
            target = (self.size, self.size)
        elif self.resize_mode == "longest":
            target = longest_side_size(width, height, self.size)
        else:
            target = resized_size(width, height, self.size)
        image = Image.fromarray(crop)
        if image.size != target:
            image = image.resize(target, self.resample)
        resized = np.asarray(image)
        if self.resize_mode == "longest":
            resized = pad_to_size(resized, self.size, self.fill_color)
        if resized.shape[:2] != (self.size, self.size):
            left, top = center_crop_offsets(resized.shape[1], resized.shape[0], self.size)
            resized = resized[top : top + self.size, left : left + self.size]
        return resized

    def __call__(self, frame_bgr: np.ndarray, regions: list[Region]) -> np.ndarray:
        """Returns a view of an internal buffer that the next call overwrites."""
        if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
            raise CookstateError(
                f"a frame must be a BGR uint8 array of shape (H, W, 3), got {frame_bgr.dtype} {frame_bgr.shape}"
            )
        height, width = frame_bgr.shape[:2]
        regions = [region.in_frame(width, height) for region in regions]
        for region in regions:
            region.check_inside(width, height)
        if self._batch.shape[0] < len(regions):
            self._batch = np.empty((len(regions), 3, self.size, self.size), dtype=np.float32)
        batch = self._batch[: len(regions)]
        for index, region in enumerate(regions):
            crop = frame_bgr[region.y : region.y + region.h, region.x : region.x + region.w]
            blue, green, red = cv2.split(self._resize(crop))
            for channel, plane in enumerate((red, green, blue)):  # RGB, as open_clip feeds the model
                cv2.LUT(plane, self._lut[channel], dst=batch[index, channel])
        return batch
