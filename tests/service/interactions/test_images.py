"""Image checks: a PNG is checked without being decoded, so libpng is the oracle: whatever the check
accepts must decode to the header's size, and damage of every kind is refused with its name."""

import random
import struct
import zlib

import cv2
import numpy as np
import pytest

from service.errors import InvalidInput
from service.interactions.images import decode, inspect_image

from tests.support import png


def chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def build_png(width, height, depth=8, colour=2, interlace=0, rows=None, palette=None, filter_type=0) -> bytes:
    """A PNG assembled by hand (for the layouts OpenCV cannot write: interlaced, palette), with
    rows of mid-grey unless `rows` gives the raw image data."""
    samples = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}[colour]
    if rows is None:
        passes = [(0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2)]
        raw = bytearray()
        for x0, y0, dx, dy in passes if interlace else [(0, 0, 1, 1)]:
            w, h = (width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy
            if w > 0 and h > 0:
                raw += (bytes([filter_type]) + bytes([0x55]) * ((w * samples * depth + 7) // 8)) * h
        rows = bytes(raw)
    out = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, interlace))
    if colour == 3:
        out += chunk(b"PLTE", palette if palette is not None else bytes(range(48)))
    return out + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b"")


def decodes(data: bytes) -> tuple[int, int] | None:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return None if image is None else (image.shape[1], image.shape[0])


def refusal(data: bytes) -> str:
    with pytest.raises(InvalidInput) as e:
        inspect_image(data)
    return e.value.detail


VALID = {
    "colour 8-bit": cv2.imencode(".png", np.random.default_rng(1).integers(0, 255, (31, 17, 3), np.uint8))[1].tobytes(),
    "grey 8-bit": cv2.imencode(".png", np.random.default_rng(2).integers(0, 255, (5, 9), np.uint8))[1].tobytes(),
    "rgba 8-bit": cv2.imencode(".png", np.random.default_rng(3).integers(0, 255, (8, 8, 4), np.uint8))[1].tobytes(),
    "colour 16-bit": cv2.imencode(".png", np.random.default_rng(4).integers(0, 65535, (6, 7, 3), np.uint16))[1].tobytes(),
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
    assert "where the header implies" in refusal(build_png(8, 8, rows=b"\0" * 10))  # too little data
    assert "where the header implies" in refusal(build_png(2, 2, rows=b"\0" * 100))  # too much
    assert "filter type" in refusal(build_png(4, 4, filter_type=5))
    header = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 8, 2, 0, 0, 0))
    assert "does not inflate" in refusal(header + chunk(b"IDAT", b"\x78\x9c garbage") + chunk(b"IEND", b""))
    assert "invalid header" in refusal(build_png(4, 4, depth=3))
    assert "PLTE" in refusal(build_png(4, 4, depth=8, colour=3).replace(chunk(b"PLTE", bytes(range(48))), b""))
    assert "no image data" in refusal(header + chunk(b"IEND", b""))


def test_whatever_is_accepted_decodes():
    """Random damage (bit flips with and without a repaired CRC, cuts, spliced bytes): the check
    never accepts what libpng cannot decode to the header's size."""
    rng = random.Random(7)
    originals = [png(24, 16, seed=s) for s in range(4)] + [VALID["interlaced"], VALID["palette 4-bit"]]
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
            data[start + 8 + n : start + 12 + n] = struct.pack(">I", zlib.crc32(bytes(data[start + 4 : start + 8 + n])))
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
        assert decodes(bytes(data)) == (info.width, info.height), f"trial {trial}: accepted but does not decode"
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
