"""`curiosity serve`: REST (uvicorn) and gRPC in one process, one event loop, one set of parts;
beside them the reaper, the store processes of gRPC streams
(curiosity.service.interactions.group_commit) and one worker process (torch lives there,
never in this process)."""

import asyncio
import ctypes
import errno
import logging
import os
import signal
import socket
import subprocess
import sys

import uvicorn

from curiosity.service import logs
from curiosity.service.api.app import create_app
from curiosity.service.api.protocol import timed_protocol
from curiosity.service.config import Settings
from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.jobs.broker import send_job
from curiosity.service.rpc.server import build_server, follow_models, mark_serving

log = logging.getLogger("curiosity.serve")


def reap_once(state, settings: Settings) -> list[str]:
    with state.db.session() as session:
        ids = jobs.reap(session, lease_s=settings.job_lease_s, resend_s=settings.job_resend_s)
    for job_id in ids:
        send_job(settings, job_id)
    return ids


async def reaper(state, settings: Settings, workers: "list[Supervised]") -> None:
    """Re-queue jobs whose worker died, and re-send queued jobs the broker may have lost; start
    a worker process again if it died."""
    while True:
        for worker in workers:
            worker.ensure_running()
        try:
            ids = await asyncio.to_thread(reap_once, state, settings)
            if ids:
                log.warning("reaper re-sent jobs %s", sorted(set(ids)))
        except Exception:
            log.exception("reaper failed; trying again")
        await asyncio.sleep(settings.reaper_interval_s)


def _die_with_parent() -> None:
    """In the child: be killed when the API process dies, however it dies (Linux)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (AttributeError, OSError):
        pass


class Supervised:
    """The worker process beside the API: started with it, started again if it dies, and gone
    with it (a job it was running is resumed from its checkpoint by the next worker)."""

    def __init__(self, settings: Settings, n: int = 1):
        # each its own Celery node name: CURIOSITY_LOCAL_WORKERS may start several
        self.args = [
            sys.executable,
            "-m",
            "curiosity.cli",
            "worker",
            "--data-dir",
            str(settings.data_dir),
            "--hostname",
            f"worker-{n}-{os.getpid()}@%h",
            "--quiet",
        ]
        self.proc = self._start()

    def _start(self) -> subprocess.Popen:
        return subprocess.Popen(self.args, preexec_fn=_die_with_parent)

    def ensure_running(self) -> None:
        if self.proc.poll() is not None:
            log.warning("worker exited with %s; starting another", self.proc.returncode)
            self.proc = self._start()

    def terminate(self) -> None:
        """Ask for a warm shutdown (Celery's: its loop notices within ~2 s when idle)."""
        self.proc.terminate()

    def stop(self, grace: float = 5) -> None:
        """Wait `grace` seconds after `terminate`, then kill: a job still running is resumed from
        its checkpoint by the next worker."""
        try:
            self.proc.wait(grace)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class PortInUse(Exception):
    """A port to serve on is taken (the message says which and how to choose another)."""


def bind_rest(host: str, port: int) -> socket.socket:
    """The REST socket, bound before anything starts, so that a taken port is one clear error.
    (TCP by name, so that asyncio treats it as TCP; curiosity.service.api.protocol sets
    TCP_NODELAY.)"""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        if e.errno == errno.EADDRINUSE:
            raise PortInUse(
                f"REST port {host}:{port} is in use (choose another with --port or CURIOSITY_PORT)"
            ) from None
        raise
    sock.set_inheritable(True)
    return sock


def check_free(host: str, port: int) -> None:
    """PortInUse if the gRPC port is taken (looked at first: gRPC's own bind failure also logs a
    line of C++ to stderr)."""
    if port == 0:
        return
    with socket.socket(
        socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM
    ) as probe:
        try:
            probe.bind((host, port))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise PortInUse(
                    f"gRPC port {host}:{port} is in use (choose another with --grpc-port or "
                    "CURIOSITY_GRPC_PORT)"
                ) from None
            raise


async def serve(settings: Settings) -> None:
    logs.configure(settings.log_format, settings.log_level)
    rest_socket = bind_rest(settings.host, settings.port)
    try:
        check_free(settings.host, settings.grpc_port)
    except PortInUse:
        rest_socket.close()
        raise
    app = create_app(settings)
    state = app.state
    try:
        grpc_server, grpc_port, grpc_health = build_server(
            state.db,
            state.store,
            state.models,
            state.keys,
            settings,
            settings.host,
            settings.grpc_port,
        )
    except RuntimeError as e:  # grpc: "Failed to bind to address ..."
        rest_socket.close()
        state.store.close()
        raise PortInUse(
            f"gRPC port {settings.host}:{settings.grpc_port} is in use (choose another with "
            f"--grpc-port or CURIOSITY_GRPC_PORT): {e}"
        ) from None
    config = uvicorn.Config(
        app,
        log_level="warning",
        lifespan="off",
        access_log=False,
        log_config=None,
        http=timed_protocol(settings.header_timeout_s),
    )
    rest = uvicorn.Server(config)
    await grpc_server.start()
    await mark_serving(grpc_health)
    workers = (
        [Supervised(settings, n) for n in range(1, settings.local_workers + 1)]
        if settings.start_worker
        else []
    )
    reaping = asyncio.create_task(reaper(state, settings, workers))
    serving = asyncio.create_task(state.models.run())
    health = asyncio.create_task(
        follow_models(grpc_health, state.models, min(1.0, settings.model_refresh_s))
    )
    # uvicorn answers SIGINT/SIGTERM by finishing the requests in flight, and then raises the
    # signal again under the handler it found: with the default one the process would die there,
    # before the cleanup below (store processes, workers, gRPC's grace). So it finds ours
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: setattr(rest, "should_exit", True))
    rest_task = asyncio.create_task(rest.serve(sockets=[rest_socket]))  # returns on SIGINT/SIGTERM
    try:
        while not rest.started and not rest_task.done():
            await asyncio.sleep(0.02)
        if rest.started:  # both ports bound and answering
            print(
                f"curiosity: REST on http://{settings.host}:{settings.port}  gRPC on "
                f"{settings.host}:{grpc_port}  data in {settings.data_dir.resolve()}"
                + (
                    f"  worker pid {', '.join(str(w.proc.pid) for w in workers)}" if workers else ""
                ),
                flush=True,
            )
        await rest_task
    finally:
        for task in (reaping, serving, health):
            task.cancel()
        for (
            worker
        ) in workers:  # all told at once: their shutdowns overlap gRPC's grace and each other
            worker.terminate()
        await grpc_server.stop(grace=5)
        state.store.close()
        for worker in workers:
            worker.stop()
        state.db.dispose()


def run(settings: Settings) -> None:
    """`serve` on uvloop, the event loop uvicorn itself picks when it is installed: the same
    answers for less CPU a request than asyncio's own loop (docs/benchmarks.md, "Request paths")."""
    import uvloop

    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        runner.run(serve(settings))
