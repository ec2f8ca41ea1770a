"""The robot SDK: `Client(url, key)` spools records and delivers them exactly once.

    client = Client("http://127.0.0.1:8000", key, spool_dir="spool/")       # REST
    client = Client(url, key, grpc_target="127.0.0.1:50051", spool_dir=...)  # gRPC stream
    client.submit(record)   # durable from here on (when spool_dir is given)
    client.flush()          # sends everything pending, retrying with exponential backoff

Ids are chosen by the client (Record.id), so a record sent twice (a retry after a lost answer, a
restart) is answered "duplicate" and stored once. Retries cover connection errors, timeouts, 429 and
5xx, for up to `retry_for` seconds of failing in a row; records still unsent then stay in the spool
for the next flush or the next run.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from tenacity import (
    RetryCallState,
    Retrying,
    retry_if_exception_type,
    stop_after_delay,
    wait_exponential_jitter,
)

from curiosity.robot.records import Record
from curiosity.robot.spool import Spool
from curiosity.robot.transports import (
    Ack,
    AuthError,
    GraspMaps,
    GrpcTransport,
    RestTransport,
    TransientError,
)

__all__ = ["Ack", "AuthError", "Client", "DeliveryError", "GraspMaps", "TransientError"]


class DeliveryError(Exception):
    """The server stayed unreachable past the retry budget; the records wait in the spool."""


class Client:
    def __init__(
        self,
        url: str | None,
        key: str,
        grpc_target: str | None = None,
        spool_dir=None,
        retry_for: float = 60.0,
        batch_size: int = 32,
        timeout: float = 30.0,
        max_backoff: float = 5.0,
    ):
        self.url, self.grpc_target = url, grpc_target
        self.spool = Spool(spool_dir)
        self.retry_for, self.batch_size, self.max_backoff = retry_for, batch_size, max_backoff
        if url is None and grpc_target is None:
            raise ValueError("Client: a server URL or a gRPC target is needed")
        self._rest = (
            RestTransport(url, key, timeout) if url is not None and grpc_target is None else None
        )
        self._grpc = GrpcTransport(grpc_target, key) if grpc_target is not None else None
        self.retries = 0  # transient failures seen (for reports)
        self._maps: GraspMaps | None = None  # made on first use: most robots only send
        self._key, self._timeout = key, timeout

    @property
    def transport(self) -> str:
        return "grpc" if self._grpc else "rest"

    def close(self) -> None:
        for t in (self._rest, self._grpc, self._maps):
            if t is not None:
                t.close()
        self.spool.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- API ---------------------------------------------------------------------------------------
    def submit(self, record: Record) -> bool:
        """Checks the record and spools it; False when this spool already holds
        or delivered its id."""
        return self.spool.put(record.validate())

    def send(self, record: Record) -> Ack:
        """Submit and deliver one record now; the server's answer for it. An id this spool has seen
        before is not sent again: the answer is the one recorded for it."""
        self.submit(record)
        acks = {a.id: a for a in self.flush()}
        if record.id in acks:
            return acks[record.id]
        status = self.spool.status(record.id)
        return Ack(record.id, status if status not in (None, "pending") else "duplicate")

    def flush(
        self, on_ack: Callable[[Ack], None] | None = None, stop: Callable[[], bool] | None = None
    ) -> list[Ack]:
        """Delivers every pending record, oldest first. Raises DeliveryError when the server stays
        unreachable for `retry_for` seconds, AuthError on a refused key."""
        acks: list[Ack] = []

        def record_ack(ack: Ack) -> None:
            self.spool.ack(ack.id, ack.status, ack.reason)  # durable before anyone counts it
            acks.append(ack)
            if on_ack:
                on_ack(ack)

        while not (stop and stop()):
            batch = [r for _, r in self.spool.pending(self.batch_size)]
            if not batch:
                break
            try:
                for attempt in self._retrying():
                    with attempt:
                        self._send_batch(
                            [r for r in batch if self.spool.status(r.id) == "pending"], record_ack
                        )
            except TransientError as e:
                raise DeliveryError(
                    f"{self.spool.pending_count()} record(s) not delivered: {e}"
                ) from e
        return acks

    def graspmap(self, image: bytes) -> dict:
        """The served grasp map of an image (`/graspmap`, or GraspMap on the client's gRPC target),
        retried like a delivery: what curiosity.robot.policy.choose reads. The key needs `infer`."""
        if self._maps is None:
            self._maps = GraspMaps(self.url, self._key, self.grpc_target, self._timeout)
        for attempt in self._retrying():
            with attempt:
                return self._maps.ask(image)
        raise AssertionError("unreachable")

    # -- internals ---------------------------------------------------------------------------------
    def _send_batch(self, batch: list[Record], record_ack: Callable[[Ack], None]) -> None:
        if self._grpc is not None:
            self._grpc.send_batch(batch, record_ack)
            missing = [r.id for r in batch if self.spool.status(r.id) == "pending"]
            if missing:  # the stream ended early: resend the rest
                raise TransientError(f"stream closed with {len(missing)} record(s) unacked")
        else:
            assert self._rest is not None  # no gRPC target: REST
            for record in batch:
                record_ack(self._rest.send(record))

    def _retrying(self) -> Retrying:
        expo = wait_exponential_jitter(multiplier=0.1, max=self.max_backoff)

        def wait(state: RetryCallState) -> float:
            exc = state.outcome.exception() if state.outcome else None
            hint = getattr(exc, "retry_after", None) or 0.0
            return max(expo(state), min(hint, 30.0))

        def count(state: RetryCallState) -> None:
            self.retries += 1

        return Retrying(
            retry=retry_if_exception_type(TransientError),
            wait=wait,
            stop=stop_after_delay(self.retry_for),
            reraise=True,
            before_sleep=count,
            sleep=time.sleep,
        )
