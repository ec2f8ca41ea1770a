"""The two ways a record reaches the server: REST (one multipart POST each) and
a gRPC ingest stream.

Both turn the server's answer into an `Ack` with a status: created, duplicate (delivered), conflict,
invalid (refused for good). Faults worth retrying (connection errors, timeouts, 429, 5xx, gRPC
UNAVAILABLE ...) raise `TransientError`; a bad key raises `AuthError`, which no retry can fix.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import grpc
import httpx

import curiosity.v1.ingest_pb2 as pb
import curiosity.v1.ingest_pb2_grpc as pbg
from curiosity.robot.records import Record

_PB_STATUS = {
    pb.Ack.CREATED: "created",
    pb.Ack.DUPLICATE: "duplicate",
    pb.Ack.CONFLICT: "conflict",
    pb.Ack.INVALID: "invalid",
}
_RETRY_CODES = {
    grpc.StatusCode.UNAVAILABLE,
    grpc.StatusCode.DEADLINE_EXCEEDED,
    grpc.StatusCode.RESOURCE_EXHAUSTED,
    grpc.StatusCode.ABORTED,
    grpc.StatusCode.INTERNAL,
    grpc.StatusCode.UNKNOWN,
    grpc.StatusCode.CANCELLED,
}
_AUTH_CODES = {grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED}


@dataclass(frozen=True)
class Ack:
    id: str
    status: str  # created | duplicate | conflict | invalid
    reason: str = ""

    @property
    def delivered(self) -> bool:
        return self.status in ("created", "duplicate")


class TransientError(Exception):
    def __init__(self, message: str, retry_after: float | None = None):
        super().__init__(message)
        self.retry_after = retry_after


class AuthError(Exception):
    """The server refused the key (401/403, UNAUTHENTICATED/PERMISSION_DENIED)."""


def _content_type(data: bytes) -> str:
    return "image/jpeg" if data[:3] == b"\xff\xd8\xff" else "image/png"


class RestTransport:
    def __init__(self, url: str, key: str, timeout: float = 30.0):
        self._http = httpx.Client(
            base_url=url.rstrip("/"), timeout=timeout, headers={"Authorization": f"Bearer {key}"}
        )

    def close(self) -> None:
        self._http.close()

    def send(self, record: Record) -> Ack:
        ext = {"image/png": "png", "image/jpeg": "jpg"}
        files = [("record", ("record.json", record.json_bytes(), "application/json"))]
        for n, im in enumerate(record.images):
            ctype = _content_type(im.data)
            files.append((im.role, (f"{im.role}-{n}.{ext[ctype]}", im.data, ctype)))
        try:
            r = self._http.post("/interactions", files=files)
        except httpx.TransportError as e:  # connect, read, write, timeouts, protocol
            raise TransientError(f"{type(e).__name__}: {e}") from e
        if r.status_code in (200, 201):
            status = r.json().get("status") or ("created" if r.status_code == 201 else "duplicate")
            return Ack(record.id, status)
        if r.status_code in (401, 403):
            raise AuthError(f"{r.status_code}: {_detail(r)}")
        if r.status_code == 429 or r.status_code >= 500:
            raise TransientError(f"{r.status_code}: {_detail(r)}", _retry_after(r))
        if r.status_code == 409:
            return Ack(record.id, "conflict", _detail(r))
        return Ack(record.id, "invalid", f"{r.status_code}: {_detail(r)}")


def _detail(r: httpx.Response) -> str:
    try:
        body = r.json()
        return str(body.get("detail") or body.get("title") or body)[:500]
    except ValueError:
        return r.text[:500]


def _retry_after(r: httpx.Response) -> float | None:
    try:
        return float(r.headers["retry-after"])
    except (KeyError, ValueError):
        return None


class GrpcTransport:
    """One IngestService.Ingest stream per batch: all records written, the send side closed, one ack
    read per record. A stream that breaks leaves the unacked rest to the caller's next attempt."""

    def __init__(
        self,
        target: str,
        key: str,
        timeout: float = 120.0,
        max_message_bytes: int = 16 * 1024 * 1024,
    ):
        self._channel = grpc.insecure_channel(
            target,
            options=[
                ("grpc.max_send_message_length", max_message_bytes),
                ("grpc.max_receive_message_length", max_message_bytes),
            ],
        )
        self._stub = pbg.IngestServiceStub(self._channel)
        self._metadata = (("authorization", f"Bearer {key}"),)
        self._timeout = timeout

    def close(self) -> None:
        self._channel.close()

    def send_batch(self, records: Sequence[Record], on_ack: Callable[[Ack], None]) -> None:
        if not records:
            return
        by_index = [r.id for r in records]
        try:
            stream = self._stub.Ingest(
                (r.to_proto() for r in records), metadata=self._metadata, timeout=self._timeout
            )
            for ack in stream:
                rid = ack.id or (by_index[ack.index] if 0 <= ack.index < len(by_index) else "")
                status = _PB_STATUS.get(ack.status)
                if status is None or rid not in by_index:
                    raise TransientError(f"unexpected ack {ack.status} for {rid!r}")
                on_ack(Ack(rid, status, ack.reason))
        except grpc.RpcError as e:
            if (err := _rpc_error(e)) is None:
                raise
            raise err from e


def raw_ingest(
    target: str, messages: Sequence[bytes], key: str, timeout: float = 300
) -> list[pb.Ack]:
    """One ingest stream of records serialised beforehand (or of bytes that are no record), the
    server's acks as they came: for load tests and protocol tests, which must
    send bytes as given."""
    with grpc.insecure_channel(
        target, options=[("grpc.max_send_message_length", 64 << 20)]
    ) as channel:
        ingest: grpc.StreamStreamMultiCallable[bytes, pb.Ack] = channel.stream_stream(
            "/curiosity.v1.IngestService/Ingest",
            request_serializer=None,
            response_deserializer=pb.Ack.FromString,
        )
        return list(
            ingest(iter(messages), metadata=(("authorization", f"Bearer {key}"),), timeout=timeout)
        )


class GraspMaps:
    """Asks the server's grasp map for an image (`/graspmap` over REST, or InferenceService.GraspMap
    over gRPC when `grpc_target` is given): the answer as REST gives it (a dict with `model_id`,
    `angles_deg`, `stride`, `offset`, `shape`, flat `probabilities`, `best`, `top`). The key needs
    the `infer` scope. Faults worth retrying raise TransientError (503 while no model is served),
    a refused key AuthError, a refused image ValueError with the server's reason."""

    def __init__(
        self, url: str | None, key: str, grpc_target: str | None = None, timeout: float = 120.0
    ):
        if url is None and grpc_target is None:
            raise ValueError("GraspMaps: a server URL or a gRPC target is needed")
        self._http: httpx.Client | None = None
        if not grpc_target:
            assert url is not None  # refused above, unless grpc_target is ""
            self._http = httpx.Client(
                base_url=url.rstrip("/"),
                timeout=timeout,
                headers={"Authorization": f"Bearer {key}"},
            )
        self._channel = (
            grpc.insecure_channel(
                grpc_target,
                options=[
                    ("grpc.max_send_message_length", 16 << 20),
                    ("grpc.max_receive_message_length", 64 << 20),
                ],
            )
            if grpc_target
            else None
        )
        self._metadata = (("authorization", f"Bearer {key}"),)
        self._timeout = timeout

    def close(self) -> None:
        if self._http is not None:
            self._http.close()
        if self._channel is not None:
            self._channel.close()

    def __enter__(self) -> GraspMaps:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def ask(self, image: bytes) -> dict:
        return self._ask_grpc(image) if self._channel is not None else self._ask_rest(image)

    def _ask_rest(self, image: bytes) -> dict:
        ctype = _content_type(image)
        assert self._http is not None  # no gRPC channel: REST
        try:
            r = self._http.post("/graspmap", files=[("image", ("image", image, ctype))])
        except httpx.TransportError as e:
            raise TransientError(f"{type(e).__name__}: {e}") from e
        if r.status_code == 200:
            return r.json()
        if r.status_code in (401, 403):
            raise AuthError(f"{r.status_code}: {_detail(r)}")
        if r.status_code == 429 or r.status_code >= 500:
            raise TransientError(f"/graspmap {r.status_code}: {_detail(r)}", _retry_after(r))
        raise ValueError(f"/graspmap {r.status_code}: {_detail(r)}")

    def _ask_grpc(self, image: bytes) -> dict:
        import curiosity.v1.inference_pb2 as ipb
        import curiosity.v1.inference_pb2_grpc as ipbg

        try:
            m = ipbg.InferenceServiceStub(self._channel).GraspMap(
                ipb.GraspMapRequest(image=image), metadata=self._metadata, timeout=self._timeout
            )
        except grpc.RpcError as e:
            raise _rpc_error(e, "GraspMap ") or ValueError(
                f"GraspMap {e.code().name}: {e.details()}"
            ) from e

        def grasp(g) -> dict:
            return {"u": g.u, "v": g.v, "theta_deg": g.theta_deg, "p": g.p}

        return {
            "model_id": m.model_id,
            "angles_deg": list(m.angles_deg),
            "stride": m.stride,
            "offset": m.offset,
            "shape": list(m.shape),
            "probabilities": list(m.probabilities),
            "best": grasp(m.best),
            "top": [grasp(g) for g in m.top],
        }


def _rpc_error(e: grpc.RpcError, what: str = "") -> Exception | None:
    """The robot's error for a failed call: AuthError (a refused key), TransientError (worth a
    retry), or None (the caller's own)."""
    code = e.code() if hasattr(e, "code") else None
    if code in _AUTH_CODES:
        return AuthError(f"{code.name}: {e.details()}")
    if code in _RETRY_CODES or code is None:
        return TransientError(
            f"{what}{code.name if code else 'RpcError'}: {e.details() if code else e}"
        )
    return None
