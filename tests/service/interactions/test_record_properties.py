"""Property tests over the record schema, on both transports and both backends: whatever is
accepted can be trained on (its derived values are usable), whatever is refused is a named 4xx
(INVALID with a reason on gRPC) with nothing stored."""

import json
from datetime import datetime, timedelta, timezone
from types import SimpleNamespace

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from curiosity.workers.data.usable import unusable
from tests.support import ACK_STATUS, ADMIN_KEY, grpc_stream, record, rest_post, to_proto

AUTH = {"Authorization": f"Bearer {ADMIN_KEY}"}
EXAMPLES = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

floats = st.one_of(
    st.floats(),
    st.floats(-1e3, 1e3),
    st.sampled_from([0.0, 5e-324, -0.0, 1e292, 65535.5, 10.0, -10.0]),
)
json_numbers = st.one_of(
    floats, st.integers(-(10**30), 10**30), st.booleans(), st.just("12"), st.none()
)
offsets = st.integers(-23 * 60 - 59, 23 * 60 + 59).map(lambda m: timezone(timedelta(minutes=m)))
times = st.one_of(
    st.datetimes(timezones=offsets).map(datetime.isoformat),
    st.datetimes(
        min_value=datetime(1960, 1, 1), max_value=datetime(2300, 1, 1), timezones=offsets
    ).map(datetime.isoformat),
    st.sampled_from(
        ["0001-01-01T00:00:00+01:00", "9999-12-31T23:59:59-01:00", "2026-12-12T10:00:00", "soon"]
    ),
)
meta = st.recursive(
    st.none() | st.booleans() | st.floats(-1e6, 1e6) | st.text(max_size=4),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner, max_size=3)
    ),
    max_leaves=30,
)
series_points = st.lists(st.tuples(floats, floats), max_size=8)


@st.composite
def rest_records(draw):
    kind = draw(st.sampled_from(["grasp", "push", "poke", "views"]))
    rec, images = record(kind, seed=draw(st.integers(0, 10**6)))
    rec["captured_at"] = draw(st.one_of(st.just(rec["captured_at"]), times))
    rec["meta"] = draw(
        st.one_of(st.just({}), st.dictionaries(st.text(max_size=4), meta, max_size=4))
    )
    if kind == "grasp":
        rec["grasp"] = {
            k: draw(st.one_of(st.just(v), json_numbers)) for k, v in rec["grasp"].items()
        }
    elif kind == "push":
        rec["push"] = {k: draw(st.one_of(st.just(v), json_numbers)) for k, v in rec["push"].items()}
    elif kind == "poke":
        series = series_points.map(lambda s: [list(p) for p in s])
        rec["poke"] = {"series": draw(st.one_of(st.just(rec["poke"]["series"]), series))}
    return rec, images


@st.composite
def grpc_records(draw):
    kind = draw(st.sampled_from(["grasp", "push", "poke", "views"]))
    rec, images = record(kind, seed=draw(st.integers(0, 10**6)))
    msg = to_proto(rec, images)
    if draw(st.booleans()):
        msg.captured_at.seconds = draw(st.integers(-(2**63), 2**63 - 1))
        msg.captured_at.nanos = draw(st.integers(-(2**31), 2**31 - 1))
    msg.meta_json = json.dumps(draw(st.dictionaries(st.text(max_size=4), meta, max_size=4)))
    body = getattr(msg, kind) if kind != "views" else None
    if body is not None and kind != "poke":
        for name in rec[kind]:
            if name != "success":
                setattr(body, name, draw(st.one_of(st.just(float(rec[kind][name])), floats)))
    elif kind == "poke" and draw(st.booleans()):
        del body.series[:]
        for t, reading in draw(series_points):
            body.series.add(t=t, reading=reading)
    return msg


def trainable(stored: dict) -> str | None:
    """Why the stored record could not train (None: it can)."""
    body = stored.get(stored["kind"]) or {}
    row = SimpleNamespace(
        kind=stored["kind"],
        **body,
        images=[SimpleNamespace(blob=SimpleNamespace(**i)) for i in stored["images"]],
    )
    if stored["kind"] == "poke":
        row.poke_slope, row.poke_intercept = body["slope"], body["intercept"]
    return unusable(row)


def check_stored_or_refused(client, rec_id: str, accepted: bool, reason: str, seen: dict) -> None:
    seen[accepted] = seen.get(accepted, 0) + 1
    got = client.get(f"/interactions/{rec_id}", headers=AUTH)
    if accepted:
        assert got.status_code == 200
        assert trainable(got.json()) is None, got.json()
    else:
        assert ":" in reason, reason  # names the field: "grasp.u: ..."
        assert got.status_code in (404, 422)  # nothing stored (422: the id itself was bad)


@pytest.mark.timeout(900)
def test_rest_records(server):
    seen: dict[bool, int] = {}
    with server.client() as client:

        @EXAMPLES
        @given(rest_records())
        def check(case):
            rec, images = case
            r = rest_post(client, json.dumps(rec, allow_nan=True), images)
            assert r.status_code < 500, r.text
            if r.status_code >= 400:
                assert r.headers["content-type"] == "application/problem+json"
            body = rec.get(rec["kind"], {})
            if any(
                (type(v) is not bool) if k == "success" else isinstance(v, (bool, str))
                for k, v in body.items()
            ):
                assert r.status_code == 422, (
                    r.text
                )  # a boolean is no number, a number or a string no boolean
            check_stored_or_refused(
                client, rec["id"], r.status_code == 201, r.json().get("detail", ""), seen
            )

        check()
    assert seen.get(True) and seen.get(False), seen  # both outcomes were reached


@pytest.mark.timeout(900)
def test_grpc_records(server):
    seen: dict[bool, int] = {}
    with server.client() as client:

        @EXAMPLES
        @given(grpc_records())
        def check(msg):
            (ack,) = grpc_stream(server.grpc_target, [msg])
            status = ACK_STATUS[ack.status]
            assert status in ("created", "invalid"), ack
            check_stored_or_refused(client, msg.id, status == "created", ack.reason, seen)
            if status == "invalid":
                assert "internal error" not in ack.reason

        check()
    assert seen.get(True) and seen.get(False), seen  # both outcomes were reached
