"""Image validation: the header is read for the size before any decoding, then the image is
decoded in full so that corrupt or truncated data is refused before anything is stored."""

import os
import struct
from dataclasses import dataclass

from service.config import get_settings
from service.errors import InvalidInput, PayloadTooLarge

# OpenCV reads its own pixel limit once, at import: a second guard behind the header check below.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(get_settings().max_image_pixels))
import cv2  # noqa: E402
import numpy as np  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
JPEG_MAGIC = b"\xff\xd8\xff"
# JPEG start-of-frame markers carry the size: SOF0-SOF15 but DHT (C4), JPG (C8) and DAC (CC)
JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclass(frozen=True)
class ImageInfo:
    content_type: str
    width: int
    height: int


def _png_size(data: bytes) -> tuple[int, int]:
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise ValueError("PNG header is truncated")
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """Walk every marker segment and the entropy-coded data to the end-of-image marker.

    libjpeg decodes a damaged stream with a warning that OpenCV drops, so the structure is checked
    here: truncation and broken markers are refused. (JPEG has no checksum: damage that keeps the
    structure intact cannot be told from a valid image by anyone.)"""
    size = None
    i, n = 2, len(data)
    while True:
        if i + 2 > n:
            raise ValueError("truncated (no end-of-image marker)")
        if data[i] != 0xFF:
            raise ValueError(f"corrupt: marker expected at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0xD9:  # end of image
            if size is None:
                raise ValueError("corrupt: no frame header")
            return size
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        if marker < 0xC0:
            raise ValueError(f"corrupt: invalid marker 0x{marker:02X} at byte {i}")
        if i + 4 > n:
            raise ValueError("truncated")
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in JPEG_SOF:
            if i + 9 > n:
                raise ValueError("truncated")
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            size = (width, height)
        i += 2 + length
        if marker == 0xDA:  # start of scan: entropy-coded data runs to the next real marker
            while True:
                i = data.find(b"\xff", i)
                if i < 0 or i + 1 >= n:
                    raise ValueError("truncated (scan data ends without a marker)")
                following = data[i + 1]
                if following == 0x00 or 0xD0 <= following <= 0xD7:  # stuffed byte, restart marker
                    i += 2
                    continue
                break


def inspect_image(data: bytes, field: str = "image") -> ImageInfo:
    """Check that `data` is a whole PNG or JPEG within the limits; its type and size."""
    settings = get_settings()
    if len(data) > settings.max_image_bytes:
        raise PayloadTooLarge(
            f"{field}: {len(data)} bytes, over the limit of {settings.max_image_bytes}", field=field
        )
    if data.startswith(PNG_MAGIC):
        content_type, read_size, complete = "image/png", _png_size, data.endswith(PNG_IEND)
    elif data.startswith(JPEG_MAGIC):
        content_type, read_size, complete = "image/jpeg", _jpeg_size, True  # the walk checks the end
    else:
        raise InvalidInput(f"{field}: not a PNG or JPEG image", field=field)
    try:
        width, height = read_size(data)
    except (ValueError, struct.error) as e:
        raise InvalidInput(f"{field}: {content_type} is {e}", field=field) from None
    if width == 0 or height == 0:
        raise InvalidInput(f"{field}: image has no pixels", field=field)
    if width * height > settings.max_image_pixels:
        raise InvalidInput(
            f"{field}: {width}x{height} = {width * height} pixels, over the limit of "
            f"{settings.max_image_pixels}",
            field=field,
        )
    if not complete:
        raise InvalidInput(f"{field}: truncated {content_type} (no end marker)", field=field)
    decoded = decode(data, field)
    if decoded.shape[1] != width or decoded.shape[0] != height:
        raise InvalidInput(f"{field}: corrupt image (header and pixels disagree)", field=field)
    return ImageInfo(content_type, width, height)


def decode(data: bytes, field: str = "image") -> np.ndarray:
    """Decode to an HxWx3 BGR uint8 array (OpenCV's order)."""
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as e:
        raise InvalidInput(f"{field}: image cannot be decoded ({str(e).strip().splitlines()[-1]})", field=field) from None
    if image is None:
        raise InvalidInput(f"{field}: corrupt image (it does not decode)", field=field)
    return image
