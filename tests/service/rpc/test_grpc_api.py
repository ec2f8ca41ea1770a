"""gRPC beyond the shared contract: keys, message and stream limits, health and reflection."""

import time
import uuid

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from curiosity.service.config import Settings
from curiosity.service.errors import Unauthorized
from curiosity.service.keys import KeyCache, create_key, revoke_key
from curiosity.service.storage.db import Database
from curiosity.service.storage.tables import ApiKey
from curiosity.v1 import ingest_pb2 as pb
from curiosity.v1 import ingest_pb2_grpc as pbg
from tests.support import (
    ACK_STATUS,
    ADMIN_KEY,
    NO_WORKER,
    Server,
    grpc_raw_stream,
    grpc_stream,
    png,
    record,
    to_proto,
)


def test_keys(server):
    msg = to_proto(*record("grasp", seed=11))
    with pytest.raises(grpc.RpcError) as e:
        grpc_stream(server.grpc_target, [msg], key="wrong")
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    with grpc.insecure_channel(server.grpc_target) as channel:
        from curiosity.v1 import ingest_pb2_grpc

        with pytest.raises(grpc.RpcError) as e:
            list(ingest_pb2_grpc.IngestServiceStub(channel).Ingest(iter([msg]), timeout=10))
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED and "Bearer" in e.value.details()


def test_two_authorization_entries_are_refused_not_guessed(server):
    # as REST refuses two Authorization headers: one good key beside a bad one stores nothing
    msg = to_proto(*record("grasp", seed=12))
    metadata = [("authorization", f"Bearer {ADMIN_KEY}"), ("authorization", "Bearer wrong")]
    with grpc.insecure_channel(server.grpc_target) as channel:
        with pytest.raises(grpc.RpcError) as e:
            list(pbg.IngestServiceStub(channel).Ingest(iter([msg]), metadata=metadata, timeout=10))
    assert (
        e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        and "more than one authorization" in e.value.details()
    )
    stored = httpx.get(
        f"{server.url}/interactions/{msg.id}", headers={"Authorization": f"Bearer {ADMIN_KEY}"}
    )
    assert stored.status_code == 404


def test_a_key_revoked_while_its_stream_is_open_is_refused_within_the_bound(server):
    """Records keep flowing on an open stream while its key is revoked: no record sent more than
    CURIOSITY_KEY_CACHE_S after the revocation is stored, the stream is aborted UNAUTHENTICATED
    (once what it read before is acked), and a record is stored exactly when it was acked."""
    bound = Settings.model_fields["key_cache_s"].default  # the server runs with the default
    admin = httpx.Client(
        base_url=server.url, headers={"Authorization": f"Bearer {ADMIN_KEY}"}, timeout=30
    )
    key = admin.post("/keys", json={"scopes": ["ingest"], "name": "robot on a stream"}).json()
    robot = f"robot-{uuid.uuid4().hex[:8]}"
    records = []
    for k in range(int(50 * (bound + 4))):  # 50 a second, for longer than the bound and then some
        rec, images = record("grasp", seed=20_000 + k)
        records.append(to_proto(rec | {"robot_id": robot}, images))
    revoked_at, sent_at = None, {}

    def send():
        nonlocal revoked_at
        for k, msg in enumerate(records):
            if k == 10:
                admin.delete(f"/keys/{key['id']}").raise_for_status()
                revoked_at = time.monotonic()
            sent_at[msg.id] = time.monotonic()
            yield msg
            time.sleep(0.02)

    acks = []
    with grpc.insecure_channel(server.grpc_target) as channel:
        stream = pbg.IngestServiceStub(channel).Ingest(
            send(), metadata=[("authorization", f"Bearer {key['secret']}")], timeout=60
        )
        with pytest.raises(grpc.RpcError) as e:
            for ack in stream:
                acks.append(ack)
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED and "revoked" in e.value.details()
    assert len(acks) >= 10 and all(ACK_STATUS[a.status] == "created" for a in acks)
    last = max(sent_at[a.id] for a in acks) - revoked_at
    assert last < bound + 0.5, last  # half a second for a loaded machine
    assert len(sent_at) < len(records)  # the refusal ended the stream while records still came
    stored = {
        r["id"]
        for r in admin.get("/interactions", params={"robot_id": robot, "limit": 500}).json()[
            "items"
        ]
    }
    assert stored == {a.id for a in acks}  # nothing the stream read after the refusal was stored
    with pytest.raises(grpc.RpcError) as e:  # and a new stream is refused at once
        grpc_stream(server.grpc_target, records[-1:], key=key["secret"])
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    admin.close()


def test_the_key_cache_reads_a_key_again_once_its_time_is_up(tmp_path):
    """What an open stream checks its key against: within `ttl_s` of a read the principal comes from
    memory; after it, from the database, so a changed scope or a revocation
    shows; `fresh` reads now."""
    db = Database(Settings(data_dir=tmp_path))
    with db.session() as session:
        row, secret = create_key(session, scopes=["ingest"])
    cache, header = KeyCache(db, None, ttl_s=1.0), f"Bearer {secret}"
    principal, until = cache.lookup(header)
    assert principal.scopes == {"ingest"} and until <= time.monotonic() + 1.0
    with db.session() as session:  # an operator takes the scope away in the database
        session.get(ApiKey, row.id).scopes = "infer"
        session.commit()
    assert cache.lookup(header)[0].scopes == {"ingest"}  # no read within the time
    assert cache.lookup(header, fresh=True)[0].scopes == {"infer"}
    with db.session() as session:
        revoke_key(session, key_id=row.id)
    time.sleep(max(0.0, cache.lookup(header)[1] - time.monotonic()))
    with pytest.raises(Unauthorized):
        cache.lookup(header)
    db.dispose()


def test_message_over_the_limit_is_resource_exhausted(server):
    rec, _ = record("views", seed=12)
    big = [
        ("view", png(1024, 1024, seed=s)) for s in range(3)
    ]  # ~9 MB, over the 4 MB message limit
    with pytest.raises(grpc.RpcError) as e:
        grpc_stream(server.grpc_target, [to_proto(rec, big)])
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_stream_over_its_byte_budget(tmp_path):
    srv = Server(tmp_path, {"CURIOSITY_GRPC_MAX_STREAM_BYTES": str(200_000), **NO_WORKER}).start()
    try:
        messages = [to_proto(*record("grasp", seed=100 + k)) for k in range(40)]  # ~10 KB each
        acks = []
        with grpc.insecure_channel(srv.grpc_target) as channel:
            from curiosity.v1 import ingest_pb2_grpc

            stream = ingest_pb2_grpc.IngestServiceStub(channel).Ingest(
                iter(messages), metadata=[("authorization", "Bearer test-admin-key")], timeout=60
            )
            with pytest.raises(grpc.RpcError) as e:
                for ack in stream:
                    acks.append(ack)
        assert (
            e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "budget" in e.value.details()
        )
        assert 0 < len(acks) < 40 and all(ACK_STATUS[a.status] == "created" for a in acks)
        # what was acked is stored; a new stream takes the rest
        rest = grpc_stream(srv.grpc_target, messages[len(acks) : len(acks) + 10])
        assert all(ACK_STATUS[a.status] == "created" for a in rest)
    finally:
        srv.stop()


def test_bytes_that_are_no_record_are_acked_invalid(server):
    """The API process hands records on unparsed: one that is not a Record is refused alone."""
    good = to_proto(*record("grasp", seed=13))
    acks = grpc_raw_stream(
        server.grpc_target, [b"\xff\xffnot a record", good.SerializeToString()], timeout=30
    )
    assert [ACK_STATUS[a.status] for a in acks] == ["invalid", "created"]
    assert "not a curiosity.v1.Record" in acks[0].reason and acks[1].id == good.id


@pytest.mark.parametrize("processes", ["0", "2"])
def test_stream_outcomes_and_metrics_with_and_without_store_processes(tmp_path, processes):
    srv = Server(tmp_path, {"CURIOSITY_INGEST_PROCESSES": processes, **NO_WORKER}).start()
    try:
        messages = [to_proto(*record("push", seed=300 + k)) for k in range(150)]
        twin = pb.Record()
        twin.CopyFrom(messages[3])
        twin.push.z_height = 0.5  # the same id with other content
        bad = to_proto(*record("grasp", seed=299, theta_deg=200.0))
        acks = grpc_stream(srv.grpc_target, messages + [messages[0], twin, bad])
        assert [a.index for a in acks] == list(range(153)) and [a.id for a in acks[:150]] == [
            m.id for m in messages
        ]
        assert [ACK_STATUS[a.status] for a in acks[-4:]] == [
            "created",
            "duplicate",
            "conflict",
            "invalid",
        ]
        assert "theta_deg" in acks[-1].reason
        with httpx.Client(
            base_url=srv.url, headers={"Authorization": f"Bearer {ADMIN_KEY}"}
        ) as http:
            assert http.get("/stats").json()["counts"]["push"] == 150
            metrics = http.get("/metrics").text
        assert 'curiosity_records_total{kind="push",status="created"} 150.0' in metrics
        assert 'curiosity_records_total{kind="push",status="conflict"} 1.0' in metrics
    finally:
        srv.stop()


def test_health_and_reflection(server):
    with grpc.insecure_channel(server.grpc_target) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        for name in ["", "curiosity.v1.IngestService"]:
            reply = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
            assert reply.status == health_pb2.HealthCheckResponse.SERVING
        reflect = reflection_pb2_grpc.ServerReflectionStub(channel)
        (reply,) = reflect.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(list_services="")])
        )
        names = {s.name for s in reply.list_services_response.service}
    assert {"curiosity.v1.IngestService", "grpc.health.v1.Health"} <= names
