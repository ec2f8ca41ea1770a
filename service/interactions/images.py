"""Image validation: the header is read for the size before any decoding, then the whole image is
checked so that corrupt or truncated data is refused before anything is stored.

A PNG is checked without being decoded: every chunk's CRC, the critical chunks' order, the zlib
stream inflated to exactly the size the header implies (with its own checksum) and every row's
filter type. That is every way a PNG decoder can fail (unfiltering cannot), at a third of the
cost of decoding it (ISA-L's inflate). A JPEG has no checksum, so it is walked and decoded."""

import os
import struct
from dataclasses import dataclass

from isal import isal_zlib

from service.config import get_settings
from service.errors import InvalidInput, PayloadTooLarge

# OpenCV reads its own pixel limit once, at import: a second guard behind the header check below.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(get_settings().max_image_pixels))
import cv2  # noqa: E402
import numpy as np  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
# JPEG start-of-frame markers carry the size: SOF0-SOF15 but DHT (C4), JPG (C8) and DAC (CC)
JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclass(frozen=True)
class ImageInfo:
    content_type: str
    width: int
    height: int


# bit depths allowed for each PNG colour type, and its samples per pixel
PNG_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
PNG_SAMPLES = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
# Adam7: (first column, first row, column step, row step) of each of the seven passes
ADAM7 = [(0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2)]


def _png_size(data: bytes) -> tuple[int, int]:
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise ValueError("PNG header is truncated")
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def _png_rows(width: int, height: int, depth: int, colour: int, interlaced: bool) -> list[tuple[int, int]]:
    """(rows, bytes per row including the filter byte) of each pass of the image data."""
    passes = ADAM7 if interlaced else [(0, 0, 1, 1)]
    out = []
    for x0, y0, dx, dy in passes:
        w, h = (width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy
        if w > 0 and h > 0:
            out.append((h, 1 + (w * PNG_SAMPLES[colour] * depth + 7) // 8))
    return out


def _check_png(data: bytes) -> None:
    """Raise ValueError naming what is wrong unless `data` is a PNG that decodes (size checked)."""
    i, n, idat, seen = 8, len(data), [], []
    view = memoryview(data)  # chunks are checked and joined without copying them first
    while True:
        if i + 12 > n:
            raise ValueError("truncated (no IEND chunk)")
        (length,) = struct.unpack_from(">I", data, i)
        kind = data[i + 4 : i + 8]
        end = i + 8 + length
        if end + 4 > n:
            raise ValueError(f"truncated (in its {kind.decode('latin-1')!r} chunk)")
        if isal_zlib.crc32(view[i + 4 : end]) != struct.unpack_from(">I", data, end)[0]:
            raise ValueError(f"corrupt (CRC mismatch in its {kind.decode('latin-1')!r} chunk)")
        if kind == b"IDAT":
            if seen and seen[-1] != b"IDAT" and b"IDAT" in seen:
                raise ValueError("corrupt (IDAT chunks are not consecutive)")
            idat.append(view[i + 8 : end])
        elif kind == b"IEND":
            break
        seen.append(kind)
        i = end + 4
    if end + 4 != n:
        raise ValueError("corrupt (data after the IEND chunk)")
    if seen[0] != b"IHDR" or len(data) < 33 or struct.unpack_from(">I", data, 8)[0] != 13:
        raise ValueError("corrupt (no IHDR chunk first)")
    width, height, depth, colour, compression, filtering, interlace = struct.unpack_from(">IIBBBBB", data, 16)
    if depth not in PNG_DEPTHS.get(colour, ()) or compression or filtering or interlace > 1:
        raise ValueError(f"corrupt (invalid header: bit depth {depth}, colour type {colour})")
    if colour == 3 and b"PLTE" not in seen:
        raise ValueError("corrupt (a palette image without a PLTE chunk)")
    if not idat:
        raise ValueError("corrupt (no image data)")
    rows = _png_rows(width, height, depth, colour, bool(interlace))
    expected = sum(h * stride for h, stride in rows)
    inflater = isal_zlib.decompressobj()
    try:
        raw = inflater.decompress(b"".join(idat), expected + 1)
    except isal_zlib.error:
        raise ValueError("corrupt (its image data does not inflate)") from None
    if len(raw) != expected or not inflater.eof or inflater.unconsumed_tail or inflater.unused_data:
        raise ValueError(f"corrupt (image data of {len(raw)} bytes where the header implies {expected})")
    offset = 0
    for h, stride in rows:  # each row starts with its filter type, 0-4
        if h and np.frombuffer(raw, np.uint8, h * stride, offset)[::stride].max() > 4:
            raise ValueError("corrupt (an invalid row filter type)")
        offset += h * stride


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


def check_pixels(data: bytes, field: str, max_pixels: int) -> int:
    """The image's pixels, read from its header alone, before anything is decoded (the rest is
    checked by `decode`); PayloadTooLarge (413) if they are more than `max_pixels`."""
    read_size = _png_size if data.startswith(PNG_MAGIC) else _jpeg_size if data.startswith(JPEG_MAGIC) else None
    if read_size is None:
        raise InvalidInput(f"{field}: not a PNG or JPEG image", field=field)
    try:
        width, height = read_size(data)
    except (ValueError, struct.error) as e:
        raise InvalidInput(f"{field}: image is {e}", field=field) from None
    if width * height > max_pixels:
        raise PayloadTooLarge(f"{field}: {width}x{height} = {width * height} pixels, over the limit of {max_pixels} "
                              "for inference", field=field)
    return width * height


def inspect_image(data: bytes, field: str = "image") -> ImageInfo:
    """Check that `data` is a whole PNG or JPEG within the limits; its type and size."""
    settings = get_settings()
    if len(data) > settings.max_image_bytes:
        raise PayloadTooLarge(
            f"{field}: {len(data)} bytes, over the limit of {settings.max_image_bytes}", field=field
        )
    if data.startswith(PNG_MAGIC):
        content_type, read_size = "image/png", _png_size
    elif data.startswith(JPEG_MAGIC):
        content_type, read_size = "image/jpeg", _jpeg_size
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
    if content_type == "image/png":
        try:
            _check_png(data)
        except (ValueError, struct.error) as e:
            raise InvalidInput(f"{field}: {content_type} is {e}", field=field) from None
    else:
        decoded = _imdecode(data, field)
        if decoded.shape[1] != width or decoded.shape[0] != height:
            raise InvalidInput(f"{field}: corrupt image (header and pixels disagree)", field=field)
    return ImageInfo(content_type, width, height)


def _imdecode(data: bytes, field: str) -> np.ndarray:
    """OpenCV's decode, HxWx3 BGR uint8; InvalidInput if the bytes do not decode."""
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as e:
        raise InvalidInput(f"{field}: image cannot be decoded ({str(e).strip().splitlines()[-1]})", field=field) from None
    if image is None:
        raise InvalidInput(f"{field}: corrupt image (it does not decode)", field=field)
    return image


def decode(data: bytes, field: str = "image", *, stored: bool = False) -> np.ndarray:
    """The one image decoder of training, serving and the index job: PNG or JPEG bytes -> RGB uint8
    HxWx3 (the order the network sees). Checked first as an ingested image is (type, size, pixel
    limit) unless `stored`: blobs were checked whole when they were ingested."""
    if not stored:
        inspect_image(data, field)
    return cv2.cvtColor(_imdecode(data, field), cv2.COLOR_BGR2RGB)
