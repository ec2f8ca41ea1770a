"""The rank rendezvous of a data-parallel training job: rank 0 opens a store and writes its
address into the job row; the others find it there (docs/design.md, "Data-parallel training")."""

import socket
import time

from curiosity.service.jobs import lifecycle as jobs
from curiosity.workers.lease import LeaseLost


def join_ranks(run, world: int, settings) -> None:
    """The job's torch.distributed process group: rank 0 opens a TCPStore and writes its address
    into the job row; the others wait for it there, connect, and read from the store which
    checkpoint rank 0 resumes (so that every rank resumes the same one). Gloo: the loop runs on
    the CPU. A rank missing after rank_wait_s fails the job saying so."""
    from datetime import timedelta

    import torch.distributed as dist

    timeout = timedelta(seconds=settings.rank_wait_s)
    if run.rank == 0:
        host = settings.rank_address or host_address()
        store = dist.TCPStore(host, 0, world, True, timeout=timeout, wait_for_workers=False)
        store.set("checkpoint", run.checkpoint or "")
        with run.db.session() as session:
            jobs.set_rendezvous(session, run.job_id, run.lease.worker, f"{host}:{store.port}")
        run.event(
            "log", {"message": f"rank 0 waits for {world - 1} more ranks at {host}:{store.port}"}
        )
    else:
        deadline = time.monotonic() + settings.rank_wait_s
        while True:
            if run.lease.lost:
                raise LeaseLost()
            with run.db.read() as session:
                address = jobs.get_job(session, run.job_id).rendezvous
            if address:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"rank {run.rank}: rank 0 gave no address within {settings.rank_wait_s:.0f} s"
                )
            time.sleep(0.2)
        host, port = address.rsplit(":", 1)
        store = dist.TCPStore(host, int(port), world, False, timeout=timeout)
        run.checkpoint = store.get("checkpoint").decode() or None
    try:
        dist.init_process_group(
            "gloo", store=store, rank=run.rank, world_size=world, timeout=timeout
        )
    except RuntimeError as e:  # the store's barrier timed out
        raise RuntimeError(
            f"workers: not all {world} ranks joined within {settings.rank_wait_s:.0f} s (a job of "
            f"{world} workers needs {world} worker processes free at once): {e}"
        ) from None


def host_address() -> str:
    try:
        return socket.gethostbyname(socket.gethostname())
    except OSError:
        return "127.0.0.1"
