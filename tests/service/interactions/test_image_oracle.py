"""The ingest image check against the decoder every consumer uses (cv2.imdecode, IMREAD_COLOR, as
`curiosity.service.interactions.images.decode` calls it), over structural mutations of PNGs and
JPEGs: chunk and marker order, repeats, unknown and invalid chunks, palettes, bit depths, colour
types, interlace, zlib headers and windows, truncation, trailing data, EXIF orientation.

- Whatever the check accepts, the decoder decodes to the header's size, not turned.
- Whatever the decoder decodes, the check accepts, but for damage the decoder only tolerates,
  which the check refuses on purpose, each kind verified here independently of the check:
  PNG: a CRC that does not match (libpng warns about an ancillary chunk's and IEND's), data past
  the image (bytes after IEND; zlib data past the rows, or damaged there, or a bad Adler-32 after
  the last row, which libpng warns about or ignores; image data after other chunks), animation
  chunks (OpenCV composes a frame from them, not the image checked), and an EXIF orientation that
  turns or mirrors the image. JPEG: whatever libjpeg warns about while decoding it (truncation,
  bytes between markers: JPEG has no checksum, so a warning is all that shows damage), and EXIF
  orientation."""

import os
import re
import struct
import tempfile
import zlib
from contextlib import contextmanager

import cv2
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from curiosity.service.errors import InvalidInput
from curiosity.service.interactions.images import inspect_image

EXAMPLES = settings(
    max_examples=300,
    deadline=1000,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
SIGNATURE = b"\x89PNG\r\n\x1a\n"
DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
SAMPLES = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
ADAM7 = [
    (0, 0, 8, 8),
    (4, 0, 8, 8),
    (0, 4, 4, 8),
    (2, 0, 4, 4),
    (0, 2, 2, 4),
    (1, 0, 2, 2),
    (0, 1, 1, 2),
]


def decoded(data: bytes, flags: int = cv2.IMREAD_COLOR) -> np.ndarray | None:
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def turned(data: bytes) -> bool:
    """Whether the decoder turns or mirrors the image by its EXIF orientation."""
    image, as_stored = (
        decoded(data),
        decoded(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION),
    )
    return image is not None and (
        image.shape != as_stored.shape or not np.array_equal(image, as_stored)
    )


@contextmanager
def c_stderr():
    """What C code (libjpeg's warnings) writes to stderr inside the block: a
    list, filled at exit."""
    out: list[str] = []
    with tempfile.TemporaryFile() as f:
        saved = os.dup(2)
        os.dup2(f.fileno(), 2)
        try:
            yield out
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            f.seek(0)
            out.append(f.read().decode("latin-1"))


def check(data: bytes) -> tuple[tuple[int, int] | None, str]:
    """(width, height) if the check accepts `data`, else (None, why it refuses)."""
    try:
        info = inspect_image(data)
    except InvalidInput as e:
        return None, e.detail
    return (info.width, info.height), ""


def assert_accepted_decodes(data: bytes, size: tuple[int, int]) -> None:
    image = decoded(data)
    assert image is not None and (image.shape[1], image.shape[0]) == size, (
        "accepted, but it does not decode so"
    )
    assert not turned(data), "accepted, but the decoder turns it"


# --- PNG ----------------------------------------------------------------------------------------


def chunk(kind: bytes, body: bytes, crc_ok: bool = True) -> bytes:
    crc = zlib.crc32(kind + body) ^ (0 if crc_ok else 1)
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)


def walk(data: bytes) -> tuple[list[tuple[bytes, bytes, bool]], bytes]:
    """The chunks (type, data, CRC matches) to the first IEND, and whatever follows it."""
    i, chunks = 8, []
    while i + 12 <= len(data):
        (length,) = struct.unpack_from(">I", data, i)
        kind, body = data[i + 4 : i + 8], data[i + 8 : i + 8 + length]
        crc = data[i + 8 + length : i + 12 + length]
        chunks.append(
            (kind, body, len(crc) == 4 and zlib.crc32(kind + body) == struct.unpack(">I", crc)[0])
        )
        i += 12 + length
        if kind == b"IEND":
            break
    return chunks, data[i:]


def raw_size(width: int, height: int, depth: int, colour: int, interlace: int) -> int:
    size = 0
    for x0, y0, dx, dy in ADAM7 if interlace else [(0, 0, 1, 1)]:
        w, h = (width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy
        if w > 0 and h > 0:
            size += h * (1 + (w * SAMPLES[colour] * depth + 7) // 8)
    return size


def zlib_tolerated(chunks: list[tuple[bytes, bytes, bool]]) -> bool:
    """The image data holds every row, by zlib's own inflate, and then goes wrong or on: damage,
    a bad checksum, a stream cut short, more data, bytes past the stream's end. libpng decodes
    the rows and then warns about or ignores the rest (depending on where its chunks end)."""
    width, height, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    expected = raw_size(width, height, depth, colour, interlace)
    stream = b"".join(body for kind, body, _ in chunks if kind == b"IDAT")
    inflater, produced = zlib.decompressobj(), 0
    for i in range(len(stream)):  # a byte at a time: what inflated before any error is known
        try:
            produced += len(inflater.decompress(stream[i : i + 1]))
        except zlib.error:
            return produced >= expected
        if inflater.eof:
            return produced > expected or i + 1 < len(stream)
    return produced >= expected


def idat_scattered(chunks) -> bool:
    kinds = [kind for kind, _, _ in chunks]
    at = [i for i, kind in enumerate(kinds) if kind == b"IDAT"]
    return bool(at) and at[-1] - at[0] + 1 != len(at)


# Each kind of refusal of a PNG that the decoder decodes, and what shows the damage is there.
PNG_TOLERATED = {
    "CRC mismatch": lambda data, chunks, after: not all(ok for _, _, ok in chunks),
    "data after the IEND chunk": lambda data, chunks, after: bool(after),
    "IDAT chunks are not consecutive": lambda data, chunks, after: idat_scattered(chunks),
    "animated": lambda data, chunks, after: any(
        k in (b"acTL", b"fcTL", b"fdAT") for k, _, _ in chunks
    ),
    "EXIF orientation": lambda data, chunks, after: turned(data),
    "more image data than": lambda data, chunks, after: zlib_tolerated(chunks),
    "does not inflate": lambda data, chunks, after: zlib_tolerated(chunks),
    "after the end of its image data's zlib stream": lambda data, chunks, after: zlib_tolerated(
        chunks
    ),
    "zlib stream does not end": lambda data, chunks, after: zlib_tolerated(chunks),
}


def rarely(draw) -> bool:
    return draw(st.integers(0, 7)) == 5  # not 0 or 7: Hypothesis draws bounds often


def cut_or_extended(draw, data: bytes, keep: int) -> bytes:
    """Rarely cut short, rarely with bytes after its end."""
    if rarely(draw):
        data = data[: draw(st.integers(keep, len(data)))]
    return data + draw(st.sampled_from([b"\0", b"trailing"])) if rarely(draw) else data


def exif(orientation: int) -> bytes:
    """A little-endian TIFF block whose first directory holds only the orientation (tag 274)."""
    return b"II*\0" + struct.pack("<IHHHIHHI", 8, 1, 0x112, 3, 1, orientation, 0, 0)


lengths = st.one_of(
    st.integers(0, 8), st.sampled_from([13, 26, 48, 255, 256, 257, 300, 765, 768, 771, 900])
)
# a chunk of each kind to insert, its data's strategy (Hypothesis favours the first)
EXTRA_CHUNKS = {
    b"tEXt": st.sampled_from([b"Comment\0robot", b"", b"no separator"]),
    b"eXIf": st.one_of(st.integers(0, 9).map(exif), st.binary(max_size=12)),
    b"PLTE": lengths.map(lambda n: (bytes(range(256)) * 4)[:n]),
    b"tRNS": lengths.map(bytes),
    b"bKGD": lengths.map(bytes),
    b"gAMA": lengths.map(bytes),
    b"sBIT": lengths.map(bytes),
    b"hIST": lengths.map(bytes),
    b"sRGB": lengths.map(bytes),
    b"unknown": st.binary(max_size=8),  # a critical, ancillary or reserved chunk type: see below
    b"acTL": lengths.map(bytes),
    b"fcTL": lengths.map(bytes),
    b"fdAT": lengths.map(bytes),
    b"invalid": st.just(b"x"),
    b"IDAT": st.sampled_from([b"", b"junk", zlib.compress(b"\0" * 9)]),
    b"IHDR": st.just(None),
    b"IEND": st.just(b""),
}


@st.composite
def extra_chunks(draw) -> tuple[bytes, bytes | None]:
    kind = draw(st.sampled_from(list(EXTRA_CHUNKS)))
    body = draw(EXTRA_CHUNKS[kind])
    if kind == b"unknown":
        kind = bytes(draw(st.tuples(*[st.sampled_from(b"abcdXYZQ")] * 4)))
    elif kind == b"invalid":  # not four letters
        kind = draw(st.sampled_from([b"ab1d", b"a\0cd", b"ABC\xff"]))
    return kind, body


header_fields = st.sampled_from(["depth", "colour", "compression", "filter", "interlace"])
CHUNK_MUTATIONS = {  # what each takes; inserting weighs most, so that most examples keep decoding
    "insert": st.tuples(st.integers(0, 20), extra_chunks()),
    "remove": st.tuples(st.integers(0, 20)),
    "repeat": st.tuples(st.integers(0, 20), st.integers(0, 20)),
    "move": st.tuples(st.integers(0, 20), st.integers(0, 20)),
    "header": st.tuples(header_fields, st.integers(0, 17)),
    "bad crc": st.tuples(st.integers(0, 20)),
    "flip": st.tuples(st.integers(0, 20), st.integers(0, 10**6), st.integers(0, 7)),
}
chunk_mutations = st.sampled_from(["insert"] * 6 + sorted(CHUNK_MUTATIONS)).flatmap(
    lambda how: CHUNK_MUTATIONS[how].map(lambda args: (how, *args))
)
stream_mutations = st.one_of(
    st.tuples(st.just("zlib header"), st.integers(0, 255), st.integers(0, 255)),
    st.tuples(st.just("zlib window"), st.integers(0, 8)),  # the declared window, FCHECK kept valid
    st.tuples(st.just("cut"), st.integers(1, 8)),
    st.tuples(st.just("append"), st.binary(min_size=1, max_size=8)),
    st.tuples(
        st.just("checksum"),
    ),
)


@st.composite
def pngs(draw) -> bytes:
    colour = draw(st.sampled_from(sorted(DEPTHS)))
    depth = draw(st.sampled_from(DEPTHS[colour]))
    width, height, interlace = (
        draw(st.integers(1, 24)),
        draw(st.integers(1, 24)),
        draw(st.integers(0, 1)),
    )
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    raw = bytearray()
    for x0, y0, dx, dy in ADAM7 if interlace else [(0, 0, 1, 1)]:
        w, h = (width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy
        stride = (w * SAMPLES[colour] * depth + 7) // 8
        for _ in range(
            h if w > 0 else 0
        ):  # a filter type, then few distinct bytes: deflate reaches far back
            raw += (
                bytes([rng.integers(0, 5)])
                + rng.choice([0, 7, 255], stride).astype(np.uint8).tobytes()
            )
    if rarely(draw):
        raw += b"\0" * draw(st.integers(1, 9))  # more rows than the header implies
    wbits, level = draw(st.integers(9, 15)), draw(st.integers(0, 9))
    compressor = zlib.compressobj(level, zlib.DEFLATED, wbits)
    stream = bytearray(compressor.compress(bytes(raw)) + compressor.flush())
    for how, *args in draw(st.lists(stream_mutations, max_size=1)) if rarely(draw) else []:
        if how == "zlib header":
            stream[0:2] = bytes(args)
        elif how == "zlib window":
            stream[0] = args[0] << 4 | 8
            stream[1] = (stream[1] & 0xE0) + (
                31 - ((stream[0] << 8) | (stream[1] & 0xE0)) % 31
            ) % 31
        elif how == "cut":
            del stream[-args[0] :]
        elif how == "append":
            stream += args[0]
        else:
            stream[-1] ^= 1
    pieces = draw(st.integers(1, 4))
    cuts = sorted(
        draw(st.lists(st.integers(0, len(stream)), min_size=pieces - 1, max_size=pieces - 1))
    )
    idat = [bytes(stream[a:b]) for a, b in zip([0, *cuts], [*cuts, len(stream)])]
    entries = draw(st.sampled_from([1, 2, 16, 255, 256])) if colour == 3 else 0
    header = [width, height, depth, colour, 0, 0, interlace]
    chunks = [[b"IHDR", None, True]] + (
        [[b"PLTE", bytes(range(256))[:entries] * 3, True]] if entries else []
    )
    chunks += [[b"IDAT", piece, True] for piece in idat] + [[b"IEND", b"", True]]
    for how, *args in draw(st.lists(chunk_mutations, min_size=draw(st.integers(0, 1)), max_size=3)):
        first = 0 if rarely(draw) or len(chunks) == 1 else 1  # rarely IHDR's place
        at = first + args[0] % max(1, len(chunks) - first) if how != "header" else 0
        if how == "insert":
            chunks.insert(first + args[0] % (len(chunks) + 1 - first), [*args[1], True])
        elif how == "remove":
            del chunks[at]
        elif how == "repeat":
            chunks.insert(args[1] % (len(chunks) + 1), list(chunks[at]))
        elif how == "move":
            chunks.insert(args[1] % len(chunks), chunks.pop(at))
        elif how == "header":
            header[
                ["_", "_", "depth", "colour", "compression", "filter", "interlace"].index(args[0])
            ] = args[1]
        elif how == "bad crc":
            chunks[at][2] = False
        elif chunks[at][1]:  # a byte of a chunk changed, its CRC repaired
            body = bytearray(chunks[at][1])
            body[args[1] % len(body)] ^= 1 << args[2]
            chunks[at][1] = bytes(body)
        if not chunks:
            chunks = [[b"IEND", b"", True]]
    ihdr = struct.pack(">IIBBBBB", *header)
    data = SIGNATURE + b"".join(
        chunk(kind, ihdr if body is None else body, ok) for kind, body, ok in chunks
    )
    return cut_or_extended(draw, data, 8)


@EXAMPLES
@given(pngs())
def test_png_check_is_the_decoders_rule(data):
    size, why = check(data)
    if size is not None:
        assert_accepted_decodes(data, size)
    elif decoded(data) is not None:
        chunks, after = walk(data)
        reason = next((r for r in PNG_TOLERATED if r in why), None)
        assert reason is not None, f"the decoder decodes it, but the check refuses: {why}"
        assert PNG_TOLERATED[reason](data, chunks, after), (
            f"refused for {reason!r}, which is not there: {why}"
        )


# --- JPEG ---------------------------------------------------------------------------------------


def segments(data: bytes) -> list[bytes]:
    """A baseline or progressive JPEG as cv2 writes it, cut into its marker segments, each scan
    with its entropy-coded data (SOI and EOI included)."""
    out, i = [data[:2]], 2
    while data[i + 1] != 0xD9:
        length = struct.unpack_from(">H", data, i + 2)[0]
        end = i + 2 + length
        if data[i + 1] == 0xDA:
            while not (data[end] == 0xFF and data[end + 1] not in (0x00, *range(0xD0, 0xD8))):
                end += 1
        out.append(data[i:end])
        i = end
    return out + [data[i:]]


def segment(marker: int, payload: bytes) -> bytes:
    return bytes([0xFF, marker]) + struct.pack(">H", len(payload) + 2) + payload


EXTRA_SEGMENTS = {  # segments and bytes to insert (Hypothesis favours the first)
    "APPn": st.tuples(st.integers(0xE0, 0xEF), st.binary(max_size=16)).map(lambda m: segment(*m)),
    "EXIF": st.integers(0, 9).map(lambda o: segment(0xE1, b"Exif\0\0" + exif(o))),
    "COM": st.binary(max_size=16).map(lambda b: segment(0xFE, b)),
    "DRI": st.sampled_from([0, 1, 4]).map(lambda n: segment(0xDD, struct.pack(">H", n))),
    "reserved": st.integers(0x02, 0xBF).map(lambda m: segment(m, b"")),
    "frames and others": st.sampled_from(
        [0xC1, 0xC2, 0xC3, 0xC5, 0xC8, 0xCC, 0xDC, 0xDE, 0xF0]
    ).map(lambda m: segment(m, b"\0\0\0\0")),
    "bytes": st.sampled_from(
        [b"\xff\xff", b"\xff\xd0", b"\xff\x01", b"junk", b"\xff\xd8", b"\xff\xd9"]
    ),
}
MARKER_MUTATIONS = {
    "insert": st.tuples(
        st.integers(0, 30), st.sampled_from(list(EXTRA_SEGMENTS)).flatmap(EXTRA_SEGMENTS.get)
    ),
    "remove": st.tuples(st.integers(0, 30)),
    "repeat": st.tuples(st.integers(0, 30), st.integers(0, 30)),
    "move": st.tuples(st.integers(0, 30), st.integers(0, 30)),
    "frame size": st.tuples(st.integers(0, 80), st.integers(0, 80)),
    "flip": st.tuples(st.integers(0, 30), st.integers(0, 10**6), st.integers(0, 7)),
}
marker_mutations = st.sampled_from(["insert"] * 4 + list(MARKER_MUTATIONS)).flatmap(
    lambda how: MARKER_MUTATIONS[how].map(lambda args: (how, *args))
)


@st.composite
def jpegs(draw) -> bytes:
    width, height = draw(st.integers(1, 40)), draw(st.integers(1, 40))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    image = rng.integers(0, 256, (height, width, 3), np.uint8)
    if draw(st.booleans()):
        image = image[:, :, 0]
    params = [
        cv2.IMWRITE_JPEG_QUALITY,
        draw(st.integers(5, 100)),
        cv2.IMWRITE_JPEG_PROGRESSIVE,
        draw(st.integers(0, 1)),
        cv2.IMWRITE_JPEG_RST_INTERVAL,
        draw(st.sampled_from([0, 1, 3])),
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
        draw(st.sampled_from([0x411111, 0x221111, 0x111111])),
    ]
    parts = segments(cv2.imencode(".jpg", image, params)[1].tobytes())
    for how, *args in draw(st.lists(marker_mutations, max_size=3)):
        first = 0 if rarely(draw) or len(parts) == 1 else 1  # rarely SOI's place
        at = first + args[0] % (len(parts) - first)
        if how == "insert":
            parts.insert(first + args[0] % (len(parts) + 1 - first), args[1])
        elif how == "remove":
            del parts[at]
        elif how == "repeat":
            parts.insert(args[1] % (len(parts) + 1), parts[at])
        elif how == "move":
            parts.insert(args[1] % len(parts), parts.pop(at))
        elif how == "frame size":
            frames = [i for i, p in enumerate(parts) if p[1:2] in (b"\xc0", b"\xc2")]
            if frames:
                p = frames[0]
                parts[p] = (
                    parts[p][:5]
                    + struct.pack(">HH", args[0] % 65536, args[1] % 65536)
                    + parts[p][9:]
                )
        elif len(parts[at]) > 4:  # a byte changed past the marker and its length
            body = bytearray(parts[at])
            body[4 + args[1] % (len(body) - 4)] ^= 1 << args[2]
            parts[at] = bytes(body)
    return cut_or_extended(draw, b"".join(parts), 3)


def ignored_from(data: bytes, why: str) -> bool:
    """Whether the decoder reads no further than where the check stopped (the byte it names, or
    the end when it finds the data truncated): the same image from the bytes
    before it, ended there."""
    at = re.search(r"at byte (\d+)", why)
    stop = int(at.group(1)) if at else len(data) if "truncated" in why else None
    if stop is None:
        return False
    whole, cut = decoded(data), decoded(data[:stop] + b"\xff\xd9")
    return cut is not None and whole.shape == cut.shape and np.array_equal(whole, cut)


@EXAMPLES
@given(jpegs())
def test_jpeg_check_is_the_decoders_rule(data):
    if not data.startswith(b"\xff\xd8\xff"):
        return  # not a JPEG any more (the check refuses it by its magic)
    size, why = check(data)
    if size is not None:
        assert_accepted_decodes(data, size)
        return
    with c_stderr() as warnings:
        image = decoded(data)
    if image is not None:
        assert (
            warnings[0] or "EXIF orientation" in why and turned(data) or ignored_from(data, why)
        ), f"the decoder decodes it without a warning, but the check refuses: {why}"
