"""The ingest contract, run against both backends and over both transports (REST and gRPC):
what a robot may send, what it gets back, and that bad input leaves nothing stored."""

import hashlib
import json
import struct
import uuid
import zlib

import pytest

from tests.support import ACK_STATUS, ADMIN_KEY, grpc_stream, jpeg, png, record, rest_post, to_proto

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(params=["rest", "grpc"])
def transport(request, server):
    """send(rec, images) -> (status, detail): status is created / duplicate / conflict / invalid."""
    if request.param == "rest":
        client = server.client()

        def send(rec, images, key=ADMIN_KEY):
            r = rest_post(client, rec, images, key)
            if r.status_code >= 400 and r.status_code != 409:
                assert r.headers["content-type"] == "application/problem+json"
                assert 400 <= r.status_code < 500, r.text
            status = {201: "created", 200: "duplicate", 409: "conflict"}.get(
                r.status_code, "invalid"
            )
            return status, r.json().get("detail", "")

        send.name = "rest"
        yield send
        client.close()
    else:

        def send(rec, images, key=ADMIN_KEY):
            (ack,) = grpc_stream(server.grpc_target, [to_proto(rec, images)], key)
            assert ack.id == rec["id"]
            return ACK_STATUS[ack.status], ack.reason

        send.name = "grpc"
        yield send


def stats(server) -> dict:
    with server.client() as c:
        return c.get("/stats", headers={"Authorization": f"Bearer {ADMIN_KEY}"}).json()


def get(server, path: str):
    with server.client() as c:
        return c.get(path, headers={"Authorization": f"Bearer {ADMIN_KEY}"})


@pytest.mark.parametrize("kind", ["grasp", "push", "poke", "views"])
def test_new_replay_conflict(server, transport, kind):
    rec, images = record(kind, seed=hash((kind, transport.name)) % 1000)
    assert transport(rec, images)[0] == "created"
    assert transport(rec, images)[0] == "duplicate"
    other = dict(rec, meta={"changed": True})
    status, detail = transport(other, images)
    assert status == "conflict" and "id" in detail

    stored = get(server, f"/interactions/{rec['id']}").json()
    assert stored["kind"] == kind and stored["meta"] == rec["meta"]
    assert [(i["role"], i["sha256"]) for i in stored["images"]] == [
        (role, hashlib.sha256(data).hexdigest()) for role, data in images
    ]
    assert all(i["width"] == 64 and i["height"] == 48 for i in stored["images"])
    blob = get(server, f"/blobs/{stored['images'][0]['sha256']}")
    assert (
        blob.status_code == 200
        and blob.content == images[0][1]
        and blob.headers["content-type"] == "image/png"
    )


def test_derived_fields(server, transport):
    rec, images = record("grasp", seed=501, theta_deg=176.0)
    transport(rec, images)
    assert (
        get(server, f"/interactions/{rec['id']}").json()["grasp"]["angle_bin"] == 0
    )  # round(17.6) mod 18

    series = [[d / 1000, 3.0 + 250.0 * d / 1000] for d in range(10)]  # reading = 3 + 250 depth
    rec, images = record("poke", seed=502, series=series)
    transport(rec, images)
    poke = get(server, f"/interactions/{rec['id']}").json()["poke"]
    assert poke["slope"] == pytest.approx(250.0) and poke["intercept"] == pytest.approx(3.0)
    assert poke["series"] == series


def _bomb_png(width=100_000, height=100_000) -> bytes:
    """A PNG whose header claims 10^10 pixels (a decompression bomb's shape), refused unread."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 1000))
        + chunk(b"IEND", b"")
    )


def _corrupt(data: bytes) -> bytes:
    middle = len(data) // 2
    return data[:middle] + bytes(b ^ 0xFF for b in data[middle : middle + 64]) + data[middle + 64 :]


def _replace_image(images, data):
    return [(images[0][0], data)] + images[1:]


# (name, kind, mutate(rec, images) -> (rec, images), a word the error must name)
BAD_INPUT = [
    ("truncated png", "grasp", lambda r, i: (r, _replace_image(i, i[0][1][:-30])), "truncated"),
    ("corrupt png", "grasp", lambda r, i: (r, _replace_image(i, _corrupt(i[0][1]))), "image"),
    (
        "truncated jpeg",
        "poke",
        lambda r, i: (r, _replace_image(i, jpeg(seed=9)[:400])),
        "truncated",
    ),
    ("corrupt jpeg", "poke", lambda r, i: (r, _replace_image(i, _corrupt(jpeg(seed=8)))), "image"),
    (
        "not an image",
        "grasp",
        lambda r, i: (r, _replace_image(i, b"GIF89a not really" * 20)),
        "not a PNG or JPEG",
    ),
    ("decompression bomb", "grasp", lambda r, i: (r, _replace_image(i, _bomb_png())), "pixels"),
    (
        "theta 180",
        "grasp",
        lambda r, i: ({**r, "grasp": {**r["grasp"], "theta_deg": 180.0}}, i),
        "theta_deg",
    ),
    (
        "theta negative",
        "grasp",
        lambda r, i: ({**r, "grasp": {**r["grasp"], "theta_deg": -1.0}}, i),
        "theta_deg",
    ),
    ("missing image", "grasp", lambda r, i: (r, []), "image"),
    ("one view", "views", lambda r, i: (r, i[:1]), "view"),
    (
        "extra image part",
        "grasp",
        lambda r, i: (r, i + [("image_after", png(seed=uuid.uuid4().int % 2**32))]),
        "image_after",
    ),
    ("push without after", "push", lambda r, i: (r, i[:1]), "image_after"),
    ("bad uuid", "grasp", lambda r, i: ({**r, "id": "not-a-uuid"}, i), "id"),
    (
        "series too short",
        "poke",
        lambda r, i: ({**r, "poke": {"series": [[0, 1], [1, 2]]}}, i),
        "poke.series",
    ),
    (
        "series too long",
        "poke",
        lambda r, i: ({**r, "poke": {"series": [[t, t] for t in range(10_001)]}}, i),
        "poke.series",
    ),
    (
        "series unordered",
        "poke",
        lambda r, i: ({**r, "poke": {"series": [[0, 1], [2, 2], [1, 3]]}}, i),
        "poke.series",
    ),
    ("oversize meta", "grasp", lambda r, i: ({**r, "meta": {"notes": "x" * 9000}}, i), "meta"),
    ("bad robot id", "grasp", lambda r, i: ({**r, "robot_id": "../etc/passwd"}, i), "robot_id"),
    ("meta not json object", "views", lambda r, i: ({**r, "meta": [1, 2]}, i), "meta"),
    # finite but extreme, and nested, input has a named bound on both transports
    ("meta nested 40 deep", "grasp", lambda r, i: ({**r, "meta": _nested(40)}, i), "meta"),
    (
        "captured before 1970",
        "grasp",
        lambda r, i: ({**r, "captured_at": "1969-12-31T23:59:59Z"}, i),
        "captured_at",
    ),
    (
        "push 1e200 m",
        "push",
        lambda r, i: ({**r, "push": {**r["push"], "x_start": 1e200}}, i),
        "push.x_start",
    ),
    (
        "push 11 m",
        "push",
        lambda r, i: ({**r, "push": {**r["push"], "z_height": -11.0}}, i),
        "push.z_height",
    ),
    (
        "grasp u 1e300",
        "grasp",
        lambda r, i: ({**r, "grasp": {**r["grasp"], "u": 1e300}}, i),
        "grasp.u",
    ),
    (
        "grasp outside image",
        "grasp",
        lambda r, i: ({**r, "grasp": {**r["grasp"], "u": 64.0}}, i),
        "outside",
    ),
    (
        "poke reading 1e300",
        "poke",
        lambda r, i: ({**r, "poke": {"series": [[0, 1], [1, 1e300], [2, 3]]}}, i),
        "poke.series",
    ),
    (
        "poke line 1e18",
        "poke",
        lambda r, i: (
            {
                **r,
                "poke": {
                    "series": [[999_999.0, -1e6], [999_999.000001, 0.0], [999_999.000002, 1e6]]
                },
            },
            i,
        ),
        "fitted line",
    ),
    (
        "poke denormal times",
        "poke",
        lambda r, i: ({**r, "poke": {"series": [[0, 1], [5e-324, 2], [1e-323, 3]]}}, i),
        "poke.series",
    ),
]


def _nested(depth: int) -> dict:
    meta: dict = {}
    for _ in range(depth):
        meta = {"a": meta}
    return meta


@pytest.mark.parametrize("name,kind,mutate,word", BAD_INPUT, ids=[c[0] for c in BAD_INPUT])
def test_bad_input_is_named_and_nothing_is_stored(
    server, transport, blob_store, name, kind, mutate, word
):
    seed = 2000 + abs(hash((name, transport.name))) % 100_000
    rec, images = mutate(*record(kind, seed=seed))
    before = stats(server)
    status, detail = transport(rec, images)
    assert status == "invalid" and word in detail, detail
    assert stats(server) == before
    for _, data in images:
        assert not blob_store.exists(hashlib.sha256(data).hexdigest())


# What only a JSON body can carry: the record part's raw text.
RAW_JSON = [
    ("NaN", lambda text: text.replace('"u": 32', '"u": NaN'), "finite"),
    ("Infinity", lambda text: text.replace('"v": 24', '"v": Infinity'), "finite"),
    ("1e400", lambda text: text.replace('"theta_deg": 30.0', '"theta_deg": 1e400'), "finite"),
    ("NaN in meta", lambda text: text.replace('"episode": 1', '"episode": -Infinity'), "finite"),
    ("unknown field", lambda text: text.replace('"kind"', '"colour": "red", "kind"'), "colour"),
    ("unknown kind", lambda text: text.replace('"kind": "grasp"', '"kind": "lick"'), "kind"),
    ("not json", lambda text: text[:-3], "JSON"),
    ("naive time", lambda text: text.replace("10:00:00Z", "10:00:00"), "captured_at"),
    ("boolean as a number", lambda text: text.replace('"u": 32', '"u": true'), "grasp.u"),
    ("string as a number", lambda text: text.replace('"v": 24', '"v": "24"'), "grasp.v"),
    (
        "number as a boolean",
        lambda text: text.replace('"success": true', '"success": 1'),
        "grasp.success",
    ),
    (
        "number as a time",
        lambda text: text.replace('"2026-12-12T10:00:00Z"', "1e300"),
        "captured_at",
    ),
    (
        "time overflows at year 1",
        lambda text: text.replace("2026-12-12T10:00:00Z", "0001-01-01T00:00:00+01:00"),
        "captured_at",
    ),
    (
        "time overflows at year 9999",
        lambda text: text.replace("2026-12-12T10:00:00Z", "9999-12-31T23:59:59-01:00"),
        "captured_at",
    ),
    (
        "JSON nested 5000 deep",
        lambda text: text.replace('{"episode": 1}', '{"x": ' + "[" * 5000 + "]" * 5000 + "}"),
        "nested too deeply",
    ),
    (
        "a key twice",
        lambda text: text.replace('"kind"', '"robot_id": "arm-9", "kind"'),
        "'robot_id' appears twice",
    ),
    (
        "a key twice in grasp",
        lambda text: text.replace('"u": 32', '"u": 32, "u": 33'),
        "'u' appears twice",
    ),
    (
        "a key twice in meta",
        lambda text: text.replace('{"episode": 1}', '{"episode": 1, "episode": 1}'),
        "'episode' appears twice",
    ),
]


@pytest.mark.parametrize("name,edit,word", RAW_JSON, ids=[c[0] for c in RAW_JSON])
def test_rest_bad_json(server, blob_store, name, edit, word):
    rec, images = record("grasp", seed=1)
    rec["meta"] = {"episode": 1}
    images = [("image", png(seed=4000 + len(name)))]
    before = stats(server)
    with server.client() as client:
        r = rest_post(client, edit(json.dumps(rec)), images)
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    assert word in r.json()["detail"], r.text
    assert stats(server) == before
    assert not blob_store.exists(hashlib.sha256(images[0][1]).hexdigest())


GRPC_ONLY = [
    ("NaN", lambda m: setattr(m.grasp, "u", float("nan")), "grasp.u"),
    ("Infinity", lambda m: setattr(m.grasp, "theta_deg", float("inf")), "grasp.theta_deg"),
    ("no kind", lambda m: m.ClearField("grasp"), "kind"),
    ("meta NaN", lambda m: setattr(m, "meta_json", '{"x": NaN}'), "meta_json"),
    ("no time", lambda m: m.ClearField("captured_at"), "captured_at"),
    ("seconds past year 9999", lambda m: setattr(m.captured_at, "seconds", 2**62), "captured_at"),
    ("seconds before year 1", lambda m: setattr(m.captured_at, "seconds", -(2**40)), "captured_at"),
    ("nanos out of range", lambda m: setattr(m.captured_at, "nanos", -1), "captured_at"),
    (
        "meta_json nested 5000 deep",
        lambda m: setattr(m, "meta_json", '{"x": ' + "[" * 5000 + "]" * 5000 + "}"),
        "meta_json",
    ),
    (
        "a key twice in meta_json",
        lambda m: setattr(m, "meta_json", '{"a": 1, "a": 2}'),
        "meta_json: the key 'a' appears twice",
    ),
    # fields a newer or another schema has: the parser keeps them aside (a tag and a varint 1 each)
    (
        "an unknown field",
        lambda m: m.MergeFromString(b"\x98\x06\x01"),
        "record: field 99 is not in curiosity.v1",
    ),
    (
        "an unknown field in grasp",
        lambda m: m.grasp.MergeFromString(b"\x48\x01"),
        "record.grasp: field 9",
    ),
    (
        "an unknown field in an image",
        lambda m: m.images[0].MergeFromString(b"\x38\x01"),
        "record.images[0]: field 7",
    ),
    (
        "a field of another type",
        lambda m: m.MergeFromString(b"\x08\x01"),
        "record: field 1",
    ),  # id, a string
]


@pytest.mark.parametrize("name,edit,word", GRPC_ONLY, ids=[c[0] for c in GRPC_ONLY])
def test_grpc_bad_fields(server, name, edit, word):
    rec, images = record("grasp", seed=5000 + len(name))
    msg = to_proto(rec, images)
    edit(msg)
    before = stats(server)
    (ack,) = grpc_stream(server.grpc_target, [msg])
    assert ACK_STATUS[ack.status] == "invalid" and word in ack.reason, ack.reason
    assert stats(server) == before


def test_grpc_poke_series_not_finite(server):
    rec, images = record("poke", seed=5100)
    msg = to_proto(rec, images)
    msg.poke.series[1].reading = float("inf")
    (ack,) = grpc_stream(server.grpc_target, [msg])
    assert ACK_STATUS[ack.status] == "invalid" and "poke.series" in ack.reason


@pytest.mark.parametrize(
    "poison",
    ["theta 200", "seconds past year 9999", "nanos out of range", "an unknown field in grasp"],
)
def test_one_bad_record_does_not_spoil_its_stream(server, poison):
    good = [record("grasp", seed=5200 + k + 10 * len(poison)) for k in range(5)]
    bad = to_proto(*record("grasp", seed=5300 + len(poison), theta_deg=200.0))
    if poison != "theta 200":  # these raised in the store process and aborted the stream (UNKNOWN)
        bad.grasp.theta_deg = 10.0
        dict(GRPC_ONLY_EDITS)[poison](bad)
    messages = [to_proto(*r) for r in good[:2]] + [bad] + [to_proto(*r) for r in good[2:]]
    acks = grpc_stream(server.grpc_target, messages)
    assert [ACK_STATUS[a.status] for a in acks] == ["created"] * 2 + ["invalid"] + ["created"] * 3
    assert [a.index for a in acks] == list(range(6))
    assert [a.id for a in acks] == [m.id for m in messages]


GRPC_ONLY_EDITS = [(name, edit) for name, edit, _ in GRPC_ONLY]
