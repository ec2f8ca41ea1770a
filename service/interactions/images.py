"""Image validation: the header is read for the size before any decoding, then the whole image is
checked, before anything is stored, so that what is accepted is what the one decoder (`decode`,
OpenCV's) decodes to the header's size.

A PNG is checked without being decoded: every chunk's CRC and type, the chunks' order, kinds and
sizes as libpng and OpenCV take them (critical chunks, the palette, the image data together), the
zlib stream inflated to exactly the size the header implies (with its own checksum) and every row's
filter type. That is every way the decoder can fail (unfiltering cannot), at under half the cost
of decoding it (ISA-L's inflate); only a stream that declares a window smaller than its data is
decoded too. Where the decoder only warns, the check refuses: damage (a CRC or checksum that does
not match) and data past the image (after IEND, after the rows, image data after other chunks).
A JPEG has no checksum, so it is walked and decoded. An image whose EXIF orientation turns or
mirrors it is refused: the decoder would turn it away from the pixel grid that the header's size
and a record's coordinates are of. tests/service/interactions/test_image_oracle.py holds the
check to the decoder."""

import os
import struct
from dataclasses import dataclass

from isal import isal_zlib

from curiosity.service.config import get_settings
from curiosity.service.errors import InvalidInput, PayloadTooLarge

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
ADAM7 = [
    (0, 0, 8, 8),
    (4, 0, 8, 8),
    (0, 4, 4, 8),
    (2, 0, 4, 4),
    (0, 2, 2, 4),
    (1, 0, 2, 2),
    (0, 1, 1, 2),
]
# The decoder's rules (libpng as OpenCV drives it). Critical chunks (an upper-case first letter)
# other than these fail; ancillary ones are skipped, but APNG's, from which OpenCV composes a frame
# other than the image checked here, are refused.
PNG_CRITICAL = (b"IHDR", b"PLTE", b"IDAT", b"IEND")
PNG_ANIMATION = (b"acTL", b"fcTL", b"fdAT")
PNG_MAX_SIDE = 1_000_000  # libpng's limit on the width and on the height
# OpenCV reads the chunks before the image data itself: a bKGD of another length, or another chunk
# (but PLTE, tEXt, tRNS) over libpng's allocation limit of 8,000,000 bytes with its framing, fails.
PNG_BKGD_LENGTHS = (1, 2, 6)
PNG_EARLY_UNBOUNDED = (b"PLTE", b"tEXt", b"tRNS")
PNG_EARLY_MAX = 8_000_000 - 12


def _png_size(data: bytes) -> tuple[int, int]:
    if len(data) < 33:
        raise ValueError("truncated (in its header)")
    if data[12:16] != b"IHDR":
        raise ValueError("corrupt (no IHDR chunk first)")
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def _png_rows(
    width: int, height: int, depth: int, colour: int, interlaced: bool
) -> list[tuple[int, int]]:
    """(rows, bytes per row including the filter byte) of each pass of the image data."""
    passes = ADAM7 if interlaced else [(0, 0, 1, 1)]
    out = []
    for x0, y0, dx, dy in passes:
        w, h = (width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy
        if w > 0 and h > 0:
            out.append((h, 1 + (w * PNG_SAMPLES[colour] * depth + 7) // 8))
    return out


def _png_chunks(data: bytes) -> list[tuple[bytes, memoryview]]:
    """(type, data) of every chunk to IEND, each one's framing, type and CRC checked."""
    i, n, chunks = 8, len(data), []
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
        # four ASCII letters, the third (reserved) upper case
        if not kind.isalpha() or kind[2] & 0x20:
            raise ValueError(f"corrupt (an invalid chunk type {kind.decode('latin-1')!r})")
        chunks.append((kind, view[i + 8 : end]))
        i = end + 4
        if kind == b"IEND":
            break
    if i != n:
        raise ValueError("corrupt (data after the IEND chunk)")
    return chunks


def _check_png_chunks(chunks: list[tuple[bytes, memoryview]], colour: int, depth: int) -> int:
    """The chunks' order, kinds and sizes as the decoder takes them; the index of the first IDAT."""
    kinds = [kind for kind, _ in chunks]
    if b"IDAT" not in kinds:
        raise ValueError("corrupt (no image data)")
    first = kinds.index(b"IDAT")
    count = kinds.count(b"IDAT")
    if kinds[first : first + count] != [b"IDAT"] * count:
        raise ValueError("corrupt (IDAT chunks are not consecutive)")
    for at, (kind, body) in enumerate(chunks[1:], 1):
        name = kind.decode("latin-1")
        if kind == b"IHDR":
            raise ValueError("corrupt (a second IHDR chunk)")
        if not kind[0] & 0x20 and kind not in PNG_CRITICAL:
            raise ValueError(f"corrupt (an unknown critical chunk {name!r})")
        if kind in PNG_ANIMATION:
            raise ValueError(f"animated (its {name!r} chunk): one still image is required")
        if at < first and kind == b"bKGD" and len(body) not in PNG_BKGD_LENGTHS:
            raise ValueError(f"corrupt (a bKGD chunk of {len(body)} bytes)")
        if at < first and len(body) > PNG_EARLY_MAX and kind not in PNG_EARLY_UNBOUNDED:
            raise ValueError(
                f"corrupt (a {name!r} chunk of {len(body)} bytes before the image data, over the "
                f"decoder's limit of {PNG_EARLY_MAX})"
            )
    palettes = [(at, len(body)) for at, (kind, body) in enumerate(chunks) if kind == b"PLTE"]
    if colour == 3:  # the palette: one, before the image data, of 1 to 256 RGB entries
        if not palettes:
            raise ValueError("corrupt (a palette image without a PLTE chunk)")
        if len(palettes) > 1:
            raise ValueError("corrupt (a second PLTE chunk)")
        at, size = palettes[0]
        if at > first:
            raise ValueError("corrupt (its PLTE chunk comes after the image data)")
        if not 0 < size <= 768 or size % 3:
            raise ValueError(
                f"corrupt (a palette of {size} bytes, where 1 to 256 RGB entries are required)"
            )
    elif colour in (2, 6) and _takes_empty_palette(chunks[1:first], colour, depth):
        raise ValueError("corrupt (an empty PLTE chunk)")
    return first


def _takes_empty_palette(early: list[tuple[bytes, memoryview]], colour: int, depth: int) -> bool:
    """Whether libpng takes an empty palette for a colour image's suggested one, and fails: it takes
    the first well-formed PLTE before the image data unless a tRNS or bKGD it took came first."""
    for kind, body in early:
        if kind == b"PLTE" and len(body) <= 768 and len(body) % 3 == 0:
            return len(body) == 0
        if kind == b"tRNS" and colour == 2 and len(body) == 6:
            return False
        if kind == b"bKGD" and len(body) == 6 and (depth == 16 or not body[0] | body[2] | body[4]):
            return False
    return False


def _check_png(data: bytes) -> list[bytes]:
    """Raise ValueError naming what is wrong unless `data` is a PNG that decodes (size checked);
    its chunks' types."""
    chunks = _png_chunks(data)
    kind, header = chunks[0]
    if kind != b"IHDR" or len(header) != 13:
        raise ValueError("corrupt (no IHDR chunk first)")
    width, height, depth, colour, compression, filtering, interlace = struct.unpack(
        ">IIBBBBB", header
    )
    if depth not in PNG_DEPTHS.get(colour, ()) or compression or filtering or interlace > 1:
        raise ValueError(
            f"corrupt (invalid header: bit depth {depth}, colour type {colour}, compression "
            f"{compression}, filter {filtering}, interlace {interlace})"
        )
    if max(width, height) > PNG_MAX_SIDE:
        raise ValueError(
            f"{width}x{height}, over the decoder's limit of {PNG_MAX_SIDE} pixels a side"
        )
    first = _check_png_chunks(chunks, colour, depth)
    stream = b"".join(body for kind, body in chunks[first:] if kind == b"IDAT")
    rows = _png_rows(width, height, depth, colour, bool(interlace))
    _check_png_data(stream, rows)
    # A stream may declare a window smaller than deflate's 32 KiB: libpng then refuses reaching
    # back further than it, but only past its own row buffers, so where that can happen (image
    # data longer than the window) the decoder itself decides
    window = 1 << ((stream[0] >> 4) + 8)
    if (
        window < 32768
        and sum(h * stride for h, stride in rows) > window
        and cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) is None
    ):
        raise ValueError(
            "corrupt (its image data reaches back past the window its zlib stream declares)"
        )
    return [kind for kind, _ in chunks]


def _check_png_data(stream: bytes, rows: list[tuple[int, int]]) -> None:
    """The zlib stream inflates to exactly the rows' bytes, and each row has a valid filter type."""
    expected = sum(h * stride for h, stride in rows)
    if (
        len(stream) < 2
        or (stream[0] << 8 | stream[1]) % 31
        or stream[0] & 0x0F != 8
        or stream[0] >> 4 > 7
        or stream[1] & 0x20
    ):
        raise ValueError("corrupt (its image data has an invalid zlib header)")
    inflater = isal_zlib.decompressobj()
    try:
        raw = inflater.decompress(stream, expected + 1)
    except isal_zlib.error:  # type: ignore[misc]  # isal's stub types the class as an instance
        raise ValueError("corrupt (its image data does not inflate)") from None
    if len(raw) > expected:
        raise ValueError(f"corrupt (more image data than the {expected} bytes its header implies)")
    if len(raw) < expected:
        raise ValueError(
            f"corrupt (image data of {len(raw)} bytes where the header implies {expected})"
        )
    if not inflater.eof:
        raise ValueError("corrupt (its image data's zlib stream does not end)")
    if inflater.unused_data:
        raise ValueError("corrupt (data after the end of its image data's zlib stream)")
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
        if marker in JPEG_SOF and size is None:  # the first frame header is the one decoded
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
    read_size = (
        _png_size
        if data.startswith(PNG_MAGIC)
        else _jpeg_size
        if data.startswith(JPEG_MAGIC)
        else None
    )
    if read_size is None:
        raise InvalidInput(f"{field}: not a PNG or JPEG image", field=field)
    try:
        width, height = read_size(data)
    except (ValueError, struct.error) as e:
        raise InvalidInput(f"{field}: image is {e}", field=field) from None
    if width * height > max_pixels:
        raise PayloadTooLarge(
            f"{field}: {width}x{height} = {width * height} pixels, over the limit of {max_pixels} "
            "for inference",
            field=field,
        )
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
            kinds = _check_png(data)
        except (ValueError, struct.error) as e:
            raise InvalidInput(f"{field}: {content_type} is {e}", field=field) from None
        if b"eXIf" in kinds:
            _check_upright(data, field)
    else:
        decoded = _imdecode(data, field)
        if b"Exif\0\0" in data:
            _check_upright(data, field, decoded)
        if decoded.shape[1] != width or decoded.shape[0] != height:
            raise InvalidInput(f"{field}: corrupt image (header and pixels disagree)", field=field)
    return ImageInfo(content_type, width, height)


def _check_upright(data: bytes, field: str, decoded: np.ndarray | None = None) -> None:
    """Refuse an image that the decoder turns or mirrors by its EXIF orientation (checked only where
    the bytes may hold EXIF: a second decode)."""
    turned = _imdecode(data, field) if decoded is None else decoded
    as_stored = cv2.imdecode(
        np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    )
    if (
        as_stored is None
        or turned.shape != as_stored.shape
        or not np.array_equal(turned, as_stored)
    ):
        raise InvalidInput(
            f"{field}: its EXIF orientation turns or mirrors it: send the image upright "
            "(orientation 1, or none)",
            field=field,
        )


def _imdecode(data: bytes, field: str) -> np.ndarray:
    """OpenCV's decode, HxWx3 BGR uint8; InvalidInput if the bytes do not decode."""
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as e:
        raise InvalidInput(
            f"{field}: image cannot be decoded ({str(e).strip().splitlines()[-1]})", field=field
        ) from None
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
