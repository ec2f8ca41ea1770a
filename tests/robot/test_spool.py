"""The spool and the client's delivery loop, without a server: exactly once, nothing lost."""

import uuid

import pytest

from curiosity.robot.client import Client, DeliveryError
from curiosity.robot.records import Grasp, Image, Poke, Record, RecordError
from curiosity.robot.spool import Spool
from curiosity.robot.transports import Ack, TransientError

PNG = b"\x89PNG\r\n\x1a\n" + b"\0" * 16


def grasp_record(i: int = 0) -> Record:
    return Record(
        "grasp",
        "sim-test",
        [Image("image", PNG + bytes([i]))],
        Grasp(112, 112, 30.0, i % 2 == 0),
        object_id=f"box-{i:03d}",
        meta={"i": i},
    )


def test_a_record_stays_until_acked_and_survives_reopening(tmp_path):
    records = [grasp_record(i) for i in range(5)]
    with Spool(tmp_path) as spool:
        assert all(spool.put(r) for r in records)
        assert not spool.put(records[0])  # the same id twice is one record
        spool.ack(records[1].id, "created")
        spool.ack(records[3].id, "conflict", "other content")
    with Spool(tmp_path) as spool:  # a restarted robot
        left = [r for _, r in spool.pending(10)]
        assert [r.id for r in left] == [records[i].id for i in (0, 2, 4)]
        assert left[0].to_json() == records[0].to_json() and left[0].images == records[0].images
        assert (
            spool.status(records[1].id) == "created" and spool.status(records[3].id) == "conflict"
        )
        assert not spool.put(records[1])  # delivered before: never spooled (or sent) again
        assert spool.known([r.id for r in records] + [str(uuid.uuid4())]) == {r.id for r in records}
        assert spool.rejected() == [(records[3].id, "conflict", "other content")]
        assert spool.done_counts() == {"grasp": {"created": 1, "conflict": 1}}
        spool.ack(records[1].id, "duplicate")  # a late second ack changes nothing
        assert spool.status(records[1].id) == "created" and spool.pending_count() == 3


def test_invalid_records_never_reach_the_spool(tmp_path):
    client = Client("http://127.0.0.1:9", "k", spool_dir=tmp_path)
    bad = [
        Record("grasp", "r", [Image("image", PNG)], Grasp(1, 1, 180.0, True)),
        Record("grasp", "r", [Image("view", PNG)], Grasp(1, 1, 10.0, True)),
        Record("poke", "r", [Image("image", PNG)], Poke(((0.0, 1.0), (0.0, 2.0), (1.0, 3.0)))),
        Record(
            "poke", "r", [Image("image", PNG)], Poke(((0.0, 1.0), (1.0, float("nan")), (2.0, 3.0)))
        ),
        Record("views", "r", [Image("view", PNG)]),
    ]
    for r in bad:
        with pytest.raises(RecordError):
            client.submit(r)
    assert client.spool.pending_count() == 0
    client.close()


class FlakyStream:
    """Acks the first `ack_first` records of each stream, then breaks, `breaks` times."""

    def __init__(self, breaks: int, ack_first: int):
        self.breaks, self.ack_first, self.seen = breaks, ack_first, []

    def send_batch(self, records, on_ack):
        self.seen.append([r.id for r in records])
        for n, r in enumerate(records):
            if self.breaks and n == self.ack_first:
                self.breaks -= 1
                raise TransientError("UNAVAILABLE: connection reset")
            on_ack(Ack(r.id, "created"))

    def close(self):
        pass


def test_a_broken_stream_resends_only_what_was_not_acked(tmp_path):
    client = Client(
        "http://unused",
        "k",
        grpc_target="127.0.0.1:9",
        spool_dir=tmp_path,
        batch_size=10,
        max_backoff=0.01,
    )
    client._grpc.close()
    client._grpc = flaky = FlakyStream(breaks=2, ack_first=3)
    records = [grasp_record(i) for i in range(10)]
    for r in records:
        client.submit(r)
    acks = client.flush()
    ids = [r.id for r in records]
    assert [a.id for a in acks] == ids  # each record acked once, in order
    assert flaky.seen == [ids, ids[3:], ids[6:]] and client.retries == 2
    assert client.spool.pending_count() == 0
    client.close()


def test_an_unreachable_server_leaves_the_records_in_the_spool(tmp_path):
    client = Client("http://127.0.0.1:9", "k", spool_dir=tmp_path, retry_for=0.3, max_backoff=0.05)
    client.submit(grasp_record(1))
    with pytest.raises(DeliveryError):
        client.flush()
    assert client.retries >= 1 and client.spool.pending_count() == 1
    client.close()
