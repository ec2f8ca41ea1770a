"""Image checks: a PNG is checked without being decoded, so libpng is the oracle: whatever the check
accepts must decode to the header's size, and damage of every kind is refused with its name."""

import random
import struct
import zlib

import cv2
import numpy as np
import pytest

from curiosity.service.errors import InvalidInput
from curiosity.service.interactions.images import decode, inspect_image
from tests.support import png


def chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def build_png(
    width, height, depth=8, colour=2, interlace=0, rows=None, palette=None, filter_type=0
) -> bytes:
    """A PNG assembled by hand (for the layouts OpenCV cannot write: interlaced, palette), with
    rows of mid-grey unless `rows` gives the raw image data."""
    samples = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}[colour]
    if rows is None:
        passes = [
            (0, 0, 8, 8),
            (4, 0, 8, 8),
            (0, 4, 4, 8),
            (2, 0, 4, 4),
            (0, 2, 2, 4),
            (1, 0, 2, 2),
            (0, 1, 1, 2),
        ]
        raw = bytearray()
        for x0, y0, dx, dy in passes if interlace else [(0, 0, 1, 1)]:
            w, h = (width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy
            if w > 0 and h > 0:
                raw += (bytes([filter_type]) + bytes([0x55]) * ((w * samples * depth + 7) // 8)) * h
        rows = bytes(raw)
    out = b"\x89PNG\r\n\x1a\n" + chunk(
        b"IHDR", struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, interlace)
    )
    if colour == 3:
        out += chunk(b"PLTE", palette if palette is not None else bytes(range(48)))
    return out + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b"")


def decodes(data: bytes) -> tuple[int, int] | None:
    """The size the consumers' decoder (cv2.imdecode, as `decode` calls it) gives, if it decodes."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if image is None else (image.shape[1], image.shape[0])


def refusal(data: bytes) -> str:
    with pytest.raises(InvalidInput) as e:
        inspect_image(data)
    return e.value.detail


VALID = {
    "colour 8-bit": cv2.imencode(
        ".png", np.random.default_rng(1).integers(0, 255, (31, 17, 3), np.uint8)
    )[1].tobytes(),
    "grey 8-bit": cv2.imencode(".png", np.random.default_rng(2).integers(0, 255, (5, 9), np.uint8))[
        1
    ].tobytes(),
    "rgba 8-bit": cv2.imencode(
        ".png", np.random.default_rng(3).integers(0, 255, (8, 8, 4), np.uint8)
    )[1].tobytes(),
    "colour 16-bit": cv2.imencode(
        ".png", np.random.default_rng(4).integers(0, 65535, (6, 7, 3), np.uint16)
    )[1].tobytes(),
    "one pixel": cv2.imencode(".png", np.zeros((1, 1, 3), np.uint8))[1].tobytes(),
    "interlaced": build_png(13, 11, interlace=1),
    "interlaced 1x1": build_png(1, 1, interlace=1),
    "palette 4-bit": build_png(9, 5, depth=4, colour=3),
    "grey 1-bit interlaced": build_png(10, 3, depth=1, colour=0, interlace=1),
    "paeth rows": build_png(4, 4, filter_type=4),
}


@pytest.mark.parametrize("name", VALID)
def test_valid_pngs_are_accepted_with_their_size(name):
    data = VALID[name]
    info = inspect_image(data)
    assert info.content_type == "image/png"
    assert (info.width, info.height) == decodes(data)  # libpng agrees


def test_each_kind_of_damage_is_named():
    good = png(32, 24, seed=5)
    assert "truncated" in refusal(good[:-30])
    assert "truncated" in refusal(good[:40])
    flipped = bytearray(good)
    flipped[60] ^= 0x01
    assert "CRC mismatch in its 'IDAT' chunk" in refusal(bytes(flipped))
    assert "after the IEND" in refusal(good + b"trailing")
    assert "where the header implies" in refusal(
        build_png(8, 8, rows=b"\0" * 10)
    )  # too little data
    assert "more image data than" in refusal(build_png(2, 2, rows=b"\0" * 100))  # too much
    assert "filter type" in refusal(build_png(4, 4, filter_type=5))
    header = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 8, 2, 0, 0, 0))
    assert "does not inflate" in refusal(
        header + chunk(b"IDAT", b"\x78\x9c garbage") + chunk(b"IEND", b"")
    )
    assert "invalid header" in refusal(build_png(4, 4, depth=3))
    assert "PLTE" in refusal(
        build_png(4, 4, depth=8, colour=3).replace(chunk(b"PLTE", bytes(range(48))), b"")
    )
    assert "no image data" in refusal(header + chunk(b"IEND", b""))


def test_whatever_is_accepted_decodes():
    """Random damage (bit flips with and without a repaired CRC, cuts, spliced bytes): the check
    never accepts what libpng cannot decode to the header's size."""
    rng = random.Random(7)
    originals = [png(24, 16, seed=s) for s in range(4)] + [
        VALID["interlaced"],
        VALID["palette 4-bit"],
    ]
    accepted = refused = 0
    for trial in range(600):
        data = bytearray(rng.choice(originals))
        how = trial % 3
        if how == 0:  # flip bytes inside one chunk and repair its CRC, as a careless writer would
            start = 8
            chunks = []
            while start < len(data):
                (n,) = struct.unpack_from(">I", data, start)
                chunks.append((start, n))
                start += 12 + n
            start, n = rng.choice(chunks[:-1])
            for _ in range(rng.randint(1, 3)):
                if n:
                    data[start + 8 + rng.randrange(n)] ^= 1 << rng.randrange(8)
            data[start + 8 + n : start + 12 + n] = struct.pack(
                ">I", zlib.crc32(bytes(data[start + 4 : start + 8 + n]))
            )
        elif how == 1:
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        else:
            data = data[: rng.randrange(8, len(data))]
        try:
            info = inspect_image(bytes(data))
        except InvalidInput:
            refused += 1
            continue
        accepted += 1
        assert decodes(bytes(data)) == (info.width, info.height), (
            f"trial {trial}: accepted but does not decode"
        )
    assert refused > 300 and accepted > 0  # both sides of the property were exercised


@pytest.mark.parametrize("stored", [False, True])
def test_the_one_decoder_gives_rgb_and_refuses_garbage(stored):
    img = np.random.default_rng(0).integers(0, 256, (12, 9, 3), dtype=np.uint8)
    ok, data = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    np.testing.assert_array_equal(decode(data.tobytes(), stored=stored), img)
    for bad in (b"", b"not an image", data.tobytes()[:20]):
        with pytest.raises(InvalidInput):
            decode(bad, stored=stored)


def png_of(
    *chunks: bytes, width=4, height=3, depth=8, colour=2, interlace=0, rows=None, wbits=15
) -> bytes:
    """A PNG of the given chunks around its header and image data: b"IDAT" where the data goes."""
    whole = build_png(width, height, depth, colour, interlace, rows, palette=b"")
    data = whole[whole.index(b"IDAT") - 4 : whole.index(b"IEND") - 4]
    if wbits != 15:
        (length,) = struct.unpack(">I", data[:4])
        raw = zlib.decompress(data[8 : 8 + length])
        compressor = zlib.compressobj(9, zlib.DEFLATED, wbits)
        data = chunk(b"IDAT", compressor.compress(raw) + compressor.flush())
    header = chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, interlace))
    return (
        b"\x89PNG\r\n\x1a\n"
        + header
        + b"".join(data if c == b"IDAT" else c for c in chunks)
        + chunk(b"IEND", b"")
    )


def palette(entries: int) -> bytes:
    return chunk(b"PLTE", (bytes(range(256)) * 4)[: 3 * entries])


def exif_orientation(orientation: int) -> bytes:
    return chunk(b"eXIf", b"II*\0" + struct.pack("<IHHHIHHI", 8, 1, 0x112, 3, 1, orientation, 0, 0))


def far_back(window_bits: int) -> bytes:
    """A zlib stream of rows that repeat ten rows (3,010 bytes) back, its header declaring the
    window of `window_bits`."""
    rows = [
        b"\0" + bytes(np.random.default_rng(i).integers(0, 256, 100 * 3, np.uint8))
        for i in range(10)
    ]
    stream = bytearray(zlib.compress(b"".join(rows) * 4, 9))
    stream[0] = (window_bits - 8) << 4 | 8
    stream[1] = (31 - (stream[0] << 8) % 31) % 31
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", 100, 40, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", bytes(stream))
        + chunk(b"IEND", b"")
    )


# What libpng (as OpenCV drives it) refuses, and the check with it, by name.
DECODER_REFUSES = {
    "unknown critical chunk 'ABCD'": png_of(chunk(b"ABCD", b"x"), b"IDAT"),
    "a second IHDR": png_of(chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 3, 8, 2, 0, 0, 0)), b"IDAT"),
    "a palette of 4 bytes": png_of(chunk(b"PLTE", b"abcd"), b"IDAT", colour=3),
    "a palette of 0 bytes": png_of(chunk(b"PLTE", b""), b"IDAT", colour=3),
    "a palette of 900 bytes": png_of(palette(300), b"IDAT", colour=3),
    "a second PLTE": png_of(palette(16), palette(16), b"IDAT", colour=3),
    "PLTE chunk comes after the image data": png_of(b"IDAT", palette(16), colour=3),
    "an empty PLTE": png_of(chunk(b"PLTE", b""), b"IDAT"),  # a colour image's suggested palette
    "invalid chunk type 'abcd'": png_of(chunk(b"abcd", b"x"), b"IDAT"),  # the reserved bit set
    "invalid chunk type 'ab1d'": png_of(chunk(b"ab1d", b"x"), b"IDAT"),
    "a bKGD chunk of 3 bytes": png_of(chunk(b"bKGD", b"\0" * 3), b"IDAT"),
    "over the decoder's limit of 7999988": png_of(chunk(b"zzZz", bytes(7_999_989)), b"IDAT"),
    "over the decoder's limit of 1000000 pixels a side": png_of(
        b"IDAT", width=1_000_001, height=1, depth=1, colour=0
    ),
    "reaches back past the window": far_back(10),
    "animated (its 'fcTL' chunk)": png_of(chunk(b"fcTL", bytes(24) + b"\3\0"), b"IDAT"),
}
# What libpng decodes with a warning or silently, and the check refuses as damage, data past the
# image, animation or a turned image (test_image_oracle.py: each kind).
CHECK_REFUSES = {
    "CRC mismatch in its 'tEXt' chunk": png_of(chunk(b"tEXt", b"k\0v")[:-1] + b"\0", b"IDAT"),
    "data after the IEND chunk": png_of(b"IDAT") + b"\0",
    "data after the end of its image data's zlib stream": png_of(b"IDAT", chunk(b"IDAT", b"junk")),
    "IDAT chunks are not consecutive": png_of(
        b"IDAT", chunk(b"tEXt", b"k\0v"), chunk(b"IDAT", b"")
    ),
    "animated (its 'acTL' chunk)": png_of(chunk(b"acTL", struct.pack(">II", 1, 0)), b"IDAT"),
    "EXIF orientation turns or mirrors it": png_of(exif_orientation(6), b"IDAT"),
}
# What libpng decodes, and the check accepts: it is no stricter than the decoder here.
BOTH_ACCEPT = {
    "a palette longer than the bit depth indexes": png_of(palette(17), b"IDAT", depth=4, colour=3),
    "256 palette entries": png_of(palette(256), b"IDAT", colour=3),
    "a palette in a grey image (ignored)": png_of(chunk(b"PLTE", b"abcd"), b"IDAT", colour=0),
    "an invalid suggested palette (ignored)": png_of(chunk(b"PLTE", b"abcd"), b"IDAT"),
    "an empty suggested palette after the image data": png_of(b"IDAT", chunk(b"PLTE", b"")),
    "an empty suggested palette after a tRNS (dropped)": png_of(
        chunk(b"tRNS", bytes(6)), chunk(b"PLTE", b""), b"IDAT"
    ),
    "a tRNS of another size": png_of(chunk(b"tRNS", b"\0" * 5), b"IDAT"),
    "a bKGD of 3 bytes after the image data": png_of(b"IDAT", chunk(b"bKGD", b"\0" * 3)),
    "unknown ancillary chunks": png_of(chunk(b"zzZz", b"x"), b"IDAT", chunk(b"abCd", b"")),
    "a large tEXt before the image data": png_of(
        chunk(b"tEXt", b"k\0" + bytes(7_999_990)), b"IDAT"
    ),
    "an EXIF orientation that keeps it upright": png_of(exif_orientation(1), b"IDAT"),
    "a small window, kept to": png_of(b"IDAT", width=40, height=30, wbits=9),
    "a stream reaching 3,010 bytes back in a window of 4 KiB": far_back(12),
}


def test_the_decoders_refusals_are_the_checks():
    for name, data in DECODER_REFUSES.items():
        assert decodes(data) is None, f"{name}: libpng decodes it"
        assert name in refusal(data), name


def test_what_the_check_refuses_beyond_the_decoder_is_named():
    for name, data in CHECK_REFUSES.items():
        assert decodes(data) is not None, f"{name}: libpng refuses it too"
        assert name in refusal(data), name


def test_what_the_decoder_decodes_is_accepted():
    for name, data in BOTH_ACCEPT.items():
        info = inspect_image(data)
        assert (info.width, info.height) == decodes(data), name
