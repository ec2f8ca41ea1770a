"""`curiosity robot`: the simulated robot collects interactions and delivers them through the SDK.

Collection and delivery overlap: the simulation (in this process, or in worker processes) puts each
finished record into the spool, and a sender thread drains the spool to the server. A record counts
as delivered when the server acked it created or duplicate. With a spool directory, a run that is
killed and started again with the same arguments delivers what was left and collects only what was
never spooled.
"""

from __future__ import annotations

import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from curiosity.robot.client import Client, DeliveryError
from curiosity.robot.policy import MAP_POLICIES, POLICIES
from curiosity.robot.records import KINDS
from curiosity.robot.sim import objects as sim_objects
from curiosity.robot.sim.collector import Asking, Collector, SimConfig, Task, record_id
from curiosity.robot.transports import AuthError

SAMPLES_PER_KIND = 3


@dataclass
class RobotSummary:
    requested: dict[str, int]
    delivered: dict[str, int] = field(
        default_factory=dict
    )  # this run's tasks acked created/duplicate
    created: int = 0
    duplicate: int = 0
    rejected: list[tuple[str, str, str]] = field(default_factory=list)
    undelivered: int = 0
    collected: dict[str, int] = field(default_factory=dict)
    collect_seconds: float = 0.0
    seconds: float = 0.0
    retries: int = 0
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.undelivered == 0 and not self.rejected and self.error is None

    @property
    def exit_code(self) -> int:
        return 0 if self.ok else 1

    def rates_per_minute(self) -> dict[str, float]:
        return {k: 60.0 * n / self.seconds for k, n in self.delivered.items() if self.seconds > 0}


class RobotDeliveryError(RuntimeError):
    def __init__(self, summary: RobotSummary):
        super().__init__(
            f"{summary.undelivered} record(s) not delivered, {len(summary.rejected)} rejected"
            + (f": {summary.error}" if summary.error else "")
        )
        self.summary = summary


def _tasks(counts: dict[str, int], eval_n: int) -> list[Task]:
    """Interleaved by kind, so a short run or an interrupted one has some of every kind."""
    tasks, longest = [], max([*counts.values(), eval_n, 0])
    for i in range(longest):
        tasks += [Task(k, i) for k in KINDS if i < counts.get(k, 0)]
        if i < eval_n:
            tasks.append(Task("eval", i))
    return tasks


def run_robot(
    server: str | None,
    key: str,
    grpc: str | None = None,
    grasps: int = 0,
    pushes: int = 0,
    pokes: int = 0,
    views: int = 0,
    seed: int = 0,
    workers: int = 1,
    eval_objects: int = 0,
    spool_dir: str | Path | None = None,
    samples_dir: str | Path | None = None,
    *,
    robot_id: str | None = None,
    image_size: int = 224,
    retry_for: float = 60.0,
    check: bool = True,
    console: Console | None = None,
    progress: bool = True,
    policy: str = "random",
    explore: float | None = None,
    policy_server: str | None = None,
    policy_grpc: str | None = None,
) -> RobotSummary:
    """Collects and delivers `grasps` grasp records, ... and the views of
    `eval_objects` held-out objects.

    `policy` (curiosity.robot.policy): how grasps are chosen. `greedy` and `curious` ask the grasp
    map of `policy_server` (default `server`; over gRPC at `policy_grpc` when given) for each grasp
    image, with this key (it needs the `infer` scope besides `ingest`); `explore` is their
    exploration share (default: the policy's).

    Returns the summary; with `check` (default) raises RobotDeliveryError when anything was not
    delivered. Without `spool_dir` the spool lives in a temporary directory for this run only.
    """
    eval_n = eval_objects
    if eval_n > len(sim_objects.eval_objects()):
        raise ValueError(
            f"eval_objects: at most {len(sim_objects.eval_objects())} held-out objects"
        )
    console = console or Console(stderr=True)
    counts = {"grasp": grasps, "push": pushes, "poke": pokes, "views": views}
    cfg = SimConfig(
        seed=seed,
        robot_id=robot_id or f"sim-{seed}",
        width=image_size,
        height=image_size,
        policy=policy,
        explore=explore,
    )
    asking = (
        Asking(policy_server or server, key, policy_grpc, retry_for)
        if policy in MAP_POLICIES
        else None
    )
    summary = RobotSummary(requested={**counts, "eval": eval_n})
    tmp = None
    if spool_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="curiosity-spool-")
        spool_dir = tmp.name
    spool_path = Path(spool_dir)
    samples = Path(samples_dir) if samples_dir else None
    start = time.perf_counter()
    try:
        with Client(
            server, key, grpc_target=grpc, spool_dir=spool_path, retry_for=retry_for
        ) as client:
            _run(client, cfg, counts, eval_n, workers, samples, summary, console, progress, asking)
    finally:
        if tmp:
            tmp.cleanup()
    summary.seconds = time.perf_counter() - start
    if progress:
        _print_summary(console, summary)
    if check and not summary.ok:
        raise RobotDeliveryError(summary)
    return summary


def _run(
    client: Client,
    cfg: SimConfig,
    counts,
    eval_n,
    workers,
    samples,
    summary,
    console,
    show,
    asking: Asking | None = None,
) -> None:
    all_tasks = _tasks(counts, eval_n)
    ids = {record_id(cfg, t): t for t in all_tasks}
    known = client.spool.known(ids)  # spooled or acked by an earlier run: not collected again
    todo = [t for t in all_tasks if record_id(cfg, t) not in known]
    kind_of = {i: ("views" if t.kind == "eval" else t.kind) for i, t in ids.items()}
    mine = set(ids)
    delivered = {k: 0 for k in KINDS}
    for rid in known:
        if client.spool.status(rid) in ("created", "duplicate"):
            delivered[kind_of[rid]] += 1
    lock = threading.Lock()
    collecting_done = threading.Event()
    stop = threading.Event()
    sender_error: list[BaseException] = []

    totals = {k: n for k, n in counts.items()}
    totals["views"] += eval_n
    progress = Progress(
        TextColumn("{task.description:>14}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=not show,
        transient=False,
    )
    bars = {
        k: progress.add_task(f"deliver {k}", total=totals[k], completed=delivered[k])
        for k in totals
        if totals[k]
    }
    collect_bar = progress.add_task(
        "collect", total=len(all_tasks), completed=len(all_tasks) - len(todo)
    )

    def on_ack(ack) -> None:
        if ack.id in mine and ack.delivered:
            with lock:
                delivered[kind_of[ack.id]] += 1
            progress.advance(bars[kind_of[ack.id]])
        if ack.status == "created":
            summary.created += 1
        elif ack.status == "duplicate":
            summary.duplicate += 1

    def sender() -> None:
        try:
            while not stop.is_set():
                finished = collecting_done.is_set()
                client.flush(on_ack=on_ack, stop=stop.is_set)
                if finished:
                    return
                collecting_done.wait(0.05)
        except (DeliveryError, AuthError) as e:
            sender_error.append(e)
        except Exception as e:  # noqa: BLE001 - reported in the summary, never lost silently
            sender_error.append(e)

    thread = threading.Thread(target=sender, name="robot-sender", daemon=True)
    saved: dict[str, int] = {}
    t0 = time.perf_counter()
    with progress:
        thread.start()
        try:
            with Collector(cfg, workers, asking) as collector:
                for record in collector.run(todo):
                    client.submit(record)
                    summary.collected[record.kind] = summary.collected.get(record.kind, 0) + 1
                    progress.advance(collect_bar)
                    if samples is not None:
                        _save_sample(samples, record, saved)
                    if sender_error:
                        break
        except BaseException:
            stop.set()  # interrupted: what is spooled stays for the next run
            raise
        finally:
            summary.collect_seconds = time.perf_counter() - t0
            collecting_done.set()
            thread.join(None if not stop.is_set() else 10)
    summary.delivered = delivered
    summary.undelivered = sum(1 for rid in ids if client.spool.status(rid) in (None, "pending"))
    summary.rejected = [r for r in client.spool.rejected() if r[0] in mine]
    summary.retries = client.retries
    if sender_error:
        summary.error = f"{type(sender_error[0]).__name__}: {sender_error[0]}"


def _save_sample(directory: Path, record, saved: dict[str, int]) -> None:
    kind = "eval" if record.meta.get("split") == "eval" else record.kind
    if saved.get(kind, 0) >= SAMPLES_PER_KIND:
        return
    saved[kind] = saved.get(kind, 0) + 1
    directory.mkdir(parents=True, exist_ok=True)
    label = (
        f"-{'ok' if record.body.success else 'fail'}-{record.body.theta_deg:.0f}deg"
        if kind == "grasp"
        else ""
    )
    for n, im in enumerate(record.images):
        (directory / f"{kind}-{saved[kind]}{label}-{im.role}{n}.png").write_bytes(im.data)


def _print_summary(console: Console, s: RobotSummary) -> None:
    table = Table(title=f"robot: {s.seconds:.1f} s ({s.collect_seconds:.1f} s collecting)")
    for col in ("kind", "requested", "delivered", "per minute"):
        table.add_column(col, justify="right")
    req = dict(s.requested)
    req["views"] = req.get("views", 0) + req.pop("eval", 0)
    rates = s.rates_per_minute()
    for k in KINDS:
        if req.get(k):
            table.add_row(k, str(req[k]), str(s.delivered.get(k, 0)), f"{rates.get(k, 0.0):.0f}")
    console.print(table)
    console.print(
        f"created {s.created}, duplicate {s.duplicate}, retries {s.retries}, "
        f"rejected {len(s.rejected)}, undelivered {s.undelivered}"
    )
    for rid, status, reason in s.rejected[:5]:
        console.print(f"[red]{status}[/red] {rid}: {reason}")
    if s.error:
        console.print(f"[red]error[/red]: {s.error}")


robot_app = typer.Typer(help="The simulated robot: collect interactions in PyBullet and send them.")


# a callback, not a command: mounted with add_typer(robot_app, name="robot") it runs as
# `curiosity robot ...`
@robot_app.callback(invoke_without_command=True)
def robot_command(
    key: Annotated[
        str, typer.Option("--key", envvar="CURIOSITY_KEY", help="API key with the ingest scope")
    ],
    server: Annotated[
        Optional[str],
        typer.Option(
            "--server",
            envvar="CURIOSITY_SERVER",
            show_default=False,
            help="API base URL, e.g. http://127.0.0.1:8000 (not needed with "
            "--grpc, unless a map policy asks it)",
        ),
    ] = None,
    grpc: Annotated[
        Optional[str], typer.Option("--grpc", help="HOST:PORT: send over the gRPC stream, not REST")
    ] = None,
    grasps: Annotated[int, typer.Option("--grasps", min=0)] = 0,
    pushes: Annotated[int, typer.Option("--pushes", min=0)] = 0,
    pokes: Annotated[int, typer.Option("--pokes", min=0)] = 0,
    views: Annotated[int, typer.Option("--views", min=0)] = 0,
    seed: Annotated[int, typer.Option("--seed", min=0)] = 0,
    workers: Annotated[int, typer.Option("--workers", min=1, help="simulation processes")] = 1,
    eval_objects: Annotated[
        int, typer.Option("--eval-objects", min=0, help="also send views of N held-out objects")
    ] = 0,
    spool: Annotated[
        Optional[Path], typer.Option("--spool", help="spool directory (durable across restarts)")
    ] = None,
    samples: Annotated[
        Optional[Path], typer.Option("--samples", help="save a few sample images here")
    ] = None,
    robot_id: Annotated[
        Optional[str], typer.Option("--robot-id", help="default sim-<seed>")
    ] = None,
    image_size: Annotated[int, typer.Option("--image-size", min=64, max=1024)] = 224,
    policy: Annotated[
        str,
        typer.Option(
            "--policy",
            help="How grasps are chosen: random (the sampler), greedy (the served "
            "map's best, exploring a share), curious (where the map is least sure)",
        ),
    ] = "random",
    explore: Annotated[
        Optional[float],
        typer.Option(
            "--explore",
            min=0.0,
            max=1.0,
            show_default="greedy 0.1, curious 0",
            help="Share of a map policy's grasps drawn at random",
        ),
    ] = None,
    policy_server: Annotated[
        Optional[str],
        typer.Option(
            "--policy-server",
            show_default="--server",
            help="Whose /graspmap a map policy asks (the key needs infer)",
        ),
    ] = None,
    policy_grpc: Annotated[
        Optional[str], typer.Option("--policy-grpc", help="HOST:PORT: ask GraspMap over gRPC")
    ] = None,
) -> None:
    """Collect and deliver N records of each kind (N = delivered records;
    discarded pokes are retried)."""
    if policy not in POLICIES:
        raise typer.BadParameter(
            f"{policy!r} is not one of {', '.join(POLICIES)}", param_hint="--policy"
        )
    if not any((grasps, pushes, pokes, views, eval_objects)):
        raise typer.BadParameter(
            "nothing to collect: give --grasps, --pushes, --pokes, --views or --eval-objects",
            param_hint="counts",
        )
    if server is None and grpc is None:
        raise typer.BadParameter(
            "where to send: --server URL (or CURIOSITY_SERVER), or --grpc HOST:PORT",
            param_hint="--server",
        )
    if policy in MAP_POLICIES and (policy_server or server) is None and policy_grpc is None:
        raise typer.BadParameter(
            f"--policy {policy} asks a grasp map: --policy-server URL, --server URL or "
            "--policy-grpc HOST:PORT",
            param_hint="--policy-server",
        )
    summary = run_robot(
        server,
        key,
        grpc=grpc,
        grasps=grasps,
        pushes=pushes,
        pokes=pokes,
        views=views,
        seed=seed,
        workers=workers,
        eval_objects=eval_objects,
        spool_dir=spool,
        samples_dir=samples,
        robot_id=robot_id,
        image_size=image_size,
        check=False,
        policy=policy,
        explore=explore,
        policy_server=policy_server,
        policy_grpc=policy_grpc,
    )
    raise typer.Exit(summary.exit_code)
