"""Images entering the service: format by magic bytes, size and pixels from the header, then a
bounded decode. Nothing is decoded before its header has been checked.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

from app.services.errors import Invalid, TooLarge, UnsupportedMedia

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
# JPEG start-of-frame markers (baseline, progressive, lossless...), not DHT/DAC/JPG.
# Smallest side accepted: the lamp finder compares each pixel with its neighbours below and to
# the right (a 1-pixel-wide image made it fail with an IndexError, a 500).
MIN_SIDE = 2
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclass(frozen=True)
class ImageHeader:
    format: str
    width: int
    height: int
    bit_depth: int


def read_header(data: bytes) -> ImageHeader:
    if not data:
        raise Invalid("empty image")
    if data.startswith(PNG_MAGIC):
        return _png_header(data)
    if data.startswith(JPEG_MAGIC):
        return _jpeg_header(data)
    raise UnsupportedMedia("images must be PNG or JPEG (checked by their first bytes)")


def _png_header(data: bytes) -> ImageHeader:
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise Invalid("truncated PNG: no IHDR chunk")
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    # An animated PNG declares acTL before its first IDAT.
    idat = data.find(b"IDAT")
    actl = data.find(b"acTL")
    if actl != -1 and (idat == -1 or actl < idat):
        raise Invalid("animated PNG (APNG) is not accepted: send one still frame")
    if depth not in (1, 2, 4, 8):
        raise Invalid(f"PNG bit depth {depth} is not accepted: send 8-bit images")
    if idat == -1:
        raise Invalid("truncated PNG: no image data")
    return ImageHeader("png", width, height, depth)


def _jpeg_header(data: bytes) -> ImageHeader:
    i = 2
    n = len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise Invalid("corrupt JPEG: bad marker")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _SOF:
            if i + 9 > n:
                break
            depth, height, width = struct.unpack(">BHH", data[i + 4 : i + 9])
            if depth != 8:
                raise Invalid(f"JPEG sample precision {depth} is not accepted: send 8-bit")
            return ImageHeader("jpeg", width, height, depth)
        if marker == 0xDA:  # start of scan before any frame header
            break
        i += 2 + length
    raise Invalid("truncated or corrupt JPEG: no frame header")


def decode_checked(data: bytes, *, max_bytes: int, max_pixels: int) -> np.ndarray:
    """Grey uint8 (H, W) image, or a 4xx error: 413 over the limits, 415 wrong format, 422
    unreadable."""
    if len(data) > max_bytes:
        raise TooLarge(f"image of {len(data)} bytes exceeds {max_bytes} bytes")
    header = read_header(data)
    if header.width == 0 or header.height == 0:
        raise Invalid("image has zero width or height")
    if header.width < MIN_SIDE or header.height < MIN_SIDE:
        raise Invalid(
            f"image {header.width} x {header.height} is smaller than {MIN_SIDE} x {MIN_SIDE}"
        )
    if header.width * header.height > max_pixels:
        raise TooLarge(f"image {header.width} x {header.height} exceeds {max_pixels} pixels")
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    if image is None or image.shape != (header.height, header.width):
        raise Invalid(f"{header.format.upper()} could not be decoded (truncated or corrupt)")
    return image
