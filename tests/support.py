"""Test helpers: images, record factories, a live `curiosity serve` process,
and the two transports."""

import json
import socket
import struct
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import cv2
import grpc
import httpx
import numpy as np
from google.protobuf.timestamp_pb2 import Timestamp

from curiosity.cli.local import LocalService, free_port  # noqa: F401  (free_port: for the tests)
from curiosity.cli.polling import ended
from curiosity.cli.polling import wait_job as poll_job
from curiosity.robot.transports import raw_ingest
from curiosity.service.config import Settings
from curiosity.v1 import ingest_pb2 as pb
from curiosity.v1 import ingest_pb2_grpc as pbg

ADMIN_KEY = "test-admin-key"
AUTH = {"Authorization": f"Bearer {ADMIN_KEY}"}
NO_WORKER = {"CURIOSITY_START_WORKER": "false"}  # for servers whose tests run no jobs


def png(width: int = 64, height: int = 48, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    return cv2.imencode(".png", rng.integers(0, 255, (height, width, 3), dtype=np.uint8))[
        1
    ].tobytes()


def jpeg(width: int = 64, height: int = 48, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    return cv2.imencode(".jpg", rng.integers(0, 255, (height, width, 3), dtype=np.uint8))[
        1
    ].tobytes()


def record(kind: str = "grasp", seed: int = 0, **body) -> tuple[dict, list[tuple[str, bytes]]]:
    """A valid record of `kind` and its image parts; `body` overrides the kind's fields."""
    rec = {
        "id": str(uuid.UUID(int=uuid.uuid4().int)),
        "kind": kind,
        "robot_id": "sim-1",
        "object_id": f"obj-{seed % 7:03d}",
        "captured_at": "2026-12-12T10:00:00Z",
        "meta": {"episode": seed},
    }
    if kind == "grasp":
        rec["grasp"] = {"u": 32, "v": 24, "theta_deg": 30.0, "success": True} | body
        images = [("image", png(seed=seed))]
    elif kind == "push":
        rec["push"] = {
            "x_start": 0.1,
            "y_start": -0.05,
            "x_final": 0.0,
            "y_final": 0.0,
            "z_height": 0.02,
        } | body
        images = [("image_before", png(seed=seed)), ("image_after", png(seed=seed + 10_000))]
    elif kind == "poke":
        rec["poke"] = {"series": [[0.0, 0.1], [0.001, 2.1], [0.002, 4.1], [0.003, 6.1]]} | body
        images = [("image", png(seed=seed))]
    else:
        images = [("view", png(seed=seed + k)) for k in range(3)]
    return rec, images


# --- REST ---------------------------------------------------------------------------------------


def multipart(rec: dict | str, images: list[tuple[str, bytes]]):
    body = rec if isinstance(rec, str) else json.dumps(rec)
    return [("record", (None, body, "application/json"))] + [
        (role, (f"{role}.png", data, "image/png")) for role, data in images
    ]


def rest_post(client: httpx.Client, rec, images, key: str = ADMIN_KEY) -> httpx.Response:
    return client.post(
        "/interactions", files=multipart(rec, images), headers={"Authorization": f"Bearer {key}"}
    )


# --- gRPC ---------------------------------------------------------------------------------------


def to_proto(rec: dict, images: list[tuple[str, bytes]]) -> pb.Record:
    msg = pb.Record(
        id=rec["id"], robot_id=rec["robot_id"], meta_json=json.dumps(rec.get("meta", {}))
    )
    if rec.get("object_id") is not None:
        msg.object_id = rec["object_id"]
    ts = Timestamp()
    ts.FromDatetime(
        datetime.fromisoformat(rec["captured_at"].replace("Z", "+00:00")).astimezone(timezone.utc)
    )
    msg.captured_at.CopyFrom(ts)
    kind = rec["kind"]
    if kind == "grasp":
        msg.grasp.CopyFrom(pb.Grasp(**rec["grasp"]))
    elif kind == "push":
        msg.push.CopyFrom(pb.Push(**rec["push"]))
    elif kind == "poke":
        msg.poke.CopyFrom(
            pb.Poke(series=[pb.PokePoint(t=t, reading=r) for t, r in rec["poke"]["series"]])
        )
    elif kind == "views":
        msg.views.CopyFrom(pb.Views())
    msg.images.extend(pb.Image(role=role, data=data) for role, data in images)
    return msg


ACK_STATUS = {
    pb.Ack.CREATED: "created",
    pb.Ack.DUPLICATE: "duplicate",
    pb.Ack.CONFLICT: "conflict",
    pb.Ack.INVALID: "invalid",
}


def grpc_stream(target: str, messages, key: str = ADMIN_KEY) -> list[pb.Ack]:
    with grpc.insecure_channel(
        target, options=[("grpc.max_send_message_length", 64 << 20)]
    ) as channel:
        stub = pbg.IngestServiceStub(channel)
        return list(
            stub.Ingest(iter(messages), metadata=[("authorization", f"Bearer {key}")], timeout=120)
        )


def grpc_raw_stream(
    target: str, messages: list[bytes], key: str = ADMIN_KEY, timeout: float = 300
) -> list[pb.Ack]:
    """One ingest stream of records serialised beforehand (or of bytes that are no record)."""
    return raw_ingest(target, messages, key, timeout)


# --- a live server ------------------------------------------------------------------------------


@dataclass
class Server(LocalService):
    """`curiosity serve` as a real process on loopback ports, with the tests' admin key."""

    admin_key: str | None = ADMIN_KEY


def settings_of(data_dir, env: dict) -> Settings:
    """The settings of a server started on `data_dir` with `env` (CURIOSITY_ variables), for a
    test to open its database or blob store itself."""
    fields = {
        k.removeprefix("CURIOSITY_").lower(): v
        for k, v in env.items()
        if k.startswith("CURIOSITY_")
    }
    return Settings(**{"data_dir": data_dir, **fields})


def store_tiny_model(settings: Settings, seed: int = 0) -> str:
    """A model of the tests' tiny config (random init), exported, verified and stored as a training
    job stores one: what these tests try is what happens to a model after training."""
    import torch

    from curiosity.service.jobs.presets import make_config
    from curiosity.service.models import registry
    from curiosity.service.storage.blobs import make_blob_store, sha256_hex
    from curiosity.service.storage.db import Database
    from curiosity.workers.export import export_models
    from curiosity.workers.network import build_model
    from curiosity.workers.train import make_checkpoint
    from tests.workers.conftest import GRASP_HEADS, TINY

    torch.manual_seed(seed)
    cfg = make_config("cpu", **TINY | GRASP_HEADS["bins"])
    model = build_model(cfg).eval()
    model_id = str(uuid.uuid4())
    files, verification = export_models(model, cfg, {"model_id": model_id, "job_id": "none"})
    checkpoint = make_checkpoint(model, {}, cfg, {}, 2, 0, [], {}, {})
    make_blob_store(settings).put_many(
        {sha256_hex(data): data for data in [*files.values(), checkpoint]}
    )
    db = Database(settings.model_copy(update={"auto_migrate": False}))
    with db.session() as session:
        registry.add_model(
            session,
            id=model_id,
            name=f"tiny-{seed}",
            preset="cpu",
            config=cfg.to_dict(),
            checkpoint=sha256_hex(checkpoint),
            verification=verification,
            artifacts={name: sha256_hex(data) for name, data in files.items()},
        )
    db.dispose()
    return model_id


def pause_at(target: str, marker) -> str:
    """Python source for a process to run before its own code: `target` ("module:attribute")
    becomes a function that touches the file `marker` and sleeps, so that a test can kill -9 the
    process exactly there (`wait_for_file`, then SIGKILL)."""
    module, attribute = target.split(":")
    return (
        f"import pathlib, time, {module} as _module\n"
        f"def _paused(*args, **kwargs):\n    pathlib.Path({str(marker)!r}).touch()\n"
        f"    time.sleep(3600)\n_module.{attribute} = _paused\n"
    )


def wait_for_file(path, proc, timeout: float = 240) -> None:
    """Until `path` exists; AssertionError if the process `proc` (a Popen) exits first
    or it takes too long."""
    deadline = time.monotonic() + timeout
    while not Path(path).exists():
        assert proc.poll() is None, f"the process exited ({proc.returncode}) before reaching {path}"
        assert time.monotonic() < deadline, f"{path} did not appear within {timeout} s"
        time.sleep(0.05)


@dataclass
class HookedServer(Server):
    """A Server whose process first runs `hook` (Python source, e.g. `pause_at`)."""

    hook: str = ""

    def command(self) -> list[str]:
        serve = super().command()[3:]  # after [python, -m, cli]
        return [
            sys.executable,
            "-c",
            self.hook + "from curiosity.cli.main import app\napp()",
            *serve,
        ]


def wait_job(client: httpx.Client, job_id: str, done=ended, timeout: float = 240) -> dict:
    """The job once `done` holds (by default: once it has ended), read with the admin key."""
    return poll_job(client, job_id, done=done, timeout=timeout, interval=0.3, headers=AUTH)


# --- a network fault between the service and its database or blob store -----------------------


class Proxy:
    """A TCP proxy on a loopback port in front of `host:port` (PostgreSQL, the S3 server), so a test
    can take that service away from the server under test without stopping it for anyone else:
    `cut()` drops every connection through it and refuses new ones (reset as they are accepted);
    `cut(silent=True)` drops them too but holds new ones open without a byte (a host that does not
    answer); `restore()` lets connections through again."""

    def __init__(self, host: str, port: int):
        self.target = (host, port)
        self.up = True
        self.silent = False
        self._held: list[socket.socket] = []
        self._open: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:  # closed
                return
            if not self.up and self.silent:
                self._held.append(client)
                continue
            if not self.up:
                client.setsockopt(
                    socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0)
                )  # a reset
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=5)
                upstream.settimeout(None)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._open |= {client, upstream}
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                self._close(s)

    def _close(self, s: socket.socket) -> None:
        with self._lock:
            self._open.discard(s)
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        s.close()

    def cut(self, silent: bool = False) -> None:
        self.up, self.silent = False, silent
        with self._lock:
            now = list(self._open)
        for s in now:
            self._close(s)

    def restore(self) -> None:
        self.up = True
        held, self._held = self._held, []
        for s in held:
            s.close()

    def close(self) -> None:
        self.cut()
        self._listener.close()
