"""The `curiosity` command line: serve, worker, robot, demo, train, study, jobs, models, keys, db,
blobs, records, export and import.

An error is one line on stderr and an exit status, never a traceback: 1 when the server (or the
local database) refused, 2 for a bad command line, 3 when the server cannot be reached
(CURIOSITY_LOG_LEVEL=DEBUG shows the traceback of an unexpected error)."""

import atexit
import gc
import json
import os
import sys
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from typer.core import TyperGroup
from typer.exceptions import TyperException

from curiosity.cli.api import SERVER, Api, ApiError, Key, Server, Unreachable
from curiosity.service.config import Settings, get_settings
from curiosity.service.errors import ProblemError
from curiosity.service.storage.db import Database
from curiosity.service.version import __version__

EXIT_REFUSED, EXIT_USAGE, EXIT_UNREACHABLE = 1, 2, 3

# gRPC's C core logs at INFO, among others a line each time `curiosity serve` starts its worker
# process while gRPC's threads run; its errors still show (and a GRPC_VERBOSITY set
# by the person wins). Before anything imports grpc: the core reads it once.
os.environ.setdefault("GRPC_VERBOSITY", "ERROR")

# Every command's objects are left to the OS at exit: the interpreter's teardown would otherwise
# walk the whole heap the imports made, most of a second for `serve` and `worker` before the port
# is free again. What must be flushed or closed is, before: explicitly, and by the exit handlers,
# which still run
atexit.register(gc.freeze)


class OneLineErrors(TyperGroup):
    """Every command's errors as `curiosity: <what>` and an exit status."""

    def invoke(self, ctx: typer.Context):  # type: ignore[override]  # Typer passes its own Context
        from curiosity.service.serve import PortInUse

        try:
            return super().invoke(ctx)
        except (typer.Exit, typer.Abort, TyperException):  # typer's own: usage errors print as such
            raise
        except (ApiError, ProblemError, PortInUse) as e:
            fail(
                str(e) if not isinstance(e, ProblemError) else f"{e.title}: {e.detail}",
                EXIT_REFUSED,
            )
        except Unreachable as e:
            fail(str(e), EXIT_UNREACHABLE)
        except KeyboardInterrupt:
            fail("interrupted", 130)
        except Exception as e:
            if get_settings().log_level.upper() == "DEBUG":
                raise
            fail(
                f"unexpected error: {type(e).__name__}: {e} (CURIOSITY_LOG_LEVEL=DEBUG "
                "shows where)",
                EXIT_REFUSED,
            )


def fail(message: str, code: int):
    typer.echo(f"curiosity: {message}", err=True)
    raise typer.Exit(code)


def typer_app(help: str) -> typer.Typer:
    return typer.Typer(
        help=help, no_args_is_help=True, cls=OneLineErrors, pretty_exceptions_enable=False
    )


app = typer_app("Curiosity: robots' interactions in, a learned visual representation out.")
keys_app = typer_app(
    "Create, list and revoke API keys: on a running server (--server), or in a data directory."
)
jobs_app = typer_app("List, show, watch and cancel jobs on a running server.")
models_app = typer_app("List, show and promote trained models on a running server.")
db_app = typer_app("Database schema migrations.")
blobs_app = typer_app("Blob store maintenance.")
records_app = typer_app("Put stored records right: quarantine or delete one (as an admin).")
transfer_app = typer_app(
    "The transfer set: household objects from outside the world, for the evaluation "
    "(docs/transfer.md)."
)
app.add_typer(keys_app, name="keys")
app.add_typer(jobs_app, name="jobs")
app.add_typer(models_app, name="models")
app.add_typer(db_app, name="db")
app.add_typer(blobs_app, name="blobs")
app.add_typer(records_app, name="records")
app.add_typer(transfer_app, name="transfer")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"curiosity {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            callback=_version,
            is_eager=True,
            metavar="",
            help="Print the version and exit",
        ),
    ] = False,
):
    """Curiosity: robots' interactions in, a learned visual representation out."""


@app.command(
    context_settings={
        "allow_extra_args": True,
        "ignore_unknown_options": True,
        "help_option_names": [],
    },
    add_help_option=False,
)
def robot(ctx: typer.Context):
    """The simulated robot: collect grasps, pushes, pokes and views in PyBullet and send them
    (`curiosity robot --help`). A client of the service: it talks to it over the wire only."""
    try:
        from curiosity.robot.cli import robot_app  # imported on use: PyBullet is the `robot` extra
    except ImportError as e:
        needs = f"curiosity robot needs the robot extra (pip install 'curiosity[robot]'): {e}"
        # typer.Exit hands a message to sys.exit, which prints it (typed: an exit code)
        raise typer.Exit(needs) from None  # type: ignore[arg-type]
    robot_app(args=ctx.args, prog_name="curiosity robot")


def _preset_help() -> str:
    from curiosity.service.jobs.presets import PRESETS

    return (
        f"Training preset: {', '.join(PRESETS)} (service/jobs/presets.py; cpu is sized for a "
        "few CPU cores)"
    )


Preset = Annotated[str, typer.Option("--preset", help=_preset_help())]

DataDir = Annotated[
    Optional[Path],
    typer.Option(
        "--data-dir",
        envvar="CURIOSITY_DATA_DIR",
        show_default="./curiosity-data",
        help="Data directory (embedded default)",
    ),
]


def settings_with(data_dir: Path | None = None, **overrides) -> Settings:
    """Put what the command line names into the environment, so that these settings reach every
    module and every child process (workers) alike."""
    import os

    if data_dir is not None:
        overrides["data_dir"] = data_dir
    for name, value in overrides.items():
        if value is not None:
            os.environ[f"CURIOSITY_{name.upper()}"] = str(value)
    get_settings.cache_clear()
    return get_settings()


@app.command()
def serve(
    data_dir: DataDir = None,
    host: Annotated[
        Optional[str],
        typer.Option(envvar="CURIOSITY_HOST", show_default="127.0.0.1", help="Address to bind"),
    ] = None,
    port: Annotated[
        Optional[int], typer.Option(envvar="CURIOSITY_PORT", show_default="8000", help="REST port")
    ] = None,
    grpc_port: Annotated[
        Optional[int],
        typer.Option(
            "--grpc-port", envvar="CURIOSITY_GRPC_PORT", show_default="50051", help="gRPC port"
        ),
    ] = None,
):
    """Serve REST and gRPC together (the embedded default needs no other server); every setting is
    a CURIOSITY_ variable (docs/settings.md)."""
    from curiosity.service.serve import run

    run(settings_with(data_dir, host=host, port=port, grpc_port=grpc_port))


@app.command(
    help=(
        "The whole loop on one machine: serve, robot, train, evaluate, export, promote, index, "
        "query."
    )
)
def demo(
    data_dir: Annotated[
        Path, typer.Option("--data-dir", help="Where the demo keeps everything")
    ] = Path("./curiosity-demo"),
    keep_serving: Annotated[
        bool, typer.Option("--keep-serving", help="Leave the service running afterwards")
    ] = False,
    port: int = 8000,
    grpc_port: Annotated[int, typer.Option("--grpc-port")] = 50051,
    scale: Annotated[
        float, typer.Option(help="Multiply the robot's record counts (1.0: the full demo)")
    ] = 1.0,
    stage1_iters: Annotated[
        Optional[int], typer.Option(help="Override the demo's budget (cli/demo.py DEMO_TRAIN)")
    ] = None,
    stage2_cycles: Annotated[
        Optional[int], typer.Option(help="Override the demo's budget (cli/demo.py DEMO_TRAIN)")
    ] = None,
    grasp_distill_steps: Annotated[
        Optional[int],
        typer.Option(
            help="Override the preset's grasp-map distillation steps (0 serves the turned head)"
        ),
    ] = None,
):
    from curiosity.cli.demo import run_demo

    train = {
        k: v
        for k, v in {
            "stage1_iters": stage1_iters,
            "stage2_cycles": stage2_cycles,
            "grasp_distill_steps": grasp_distill_steps,
        }.items()
        if v is not None
    }
    raise typer.Exit(
        run_demo(
            data_dir,
            keep_serving=keep_serving,
            port=port,
            grpc_port=grpc_port,
            scale=scale,
            train=train,
        )
    )


@app.command()
def loop(
    data_dir: Annotated[
        Path, typer.Option("--data-dir", help="Where the loop keeps everything")
    ] = Path("./curiosity-loop"),
    rounds: Annotated[Optional[int], typer.Option(min=1, show_default="4 (--small: 2)")] = None,
    grasps_per_round: Annotated[
        Optional[int], typer.Option("--grasps-per-round", min=4, show_default="300 (--small: 12)")
    ] = None,
    policy: Annotated[
        Optional[str],
        typer.Option(
            help="Rounds after the first: greedy, curious (random: a control)",
            show_default="curious (--small: greedy)",
        ),
    ] = None,
    explore: Annotated[
        Optional[float],
        typer.Option(
            min=0.0, max=1.0, show_default="the policy's", help="The policy's exploration share"
        ),
    ] = None,
    heldout_grasps: Annotated[
        Optional[int],
        typer.Option(
            "--heldout-grasps",
            min=4,
            max=5000,
            help="Grasp episodes on the 250 held-out objects, round robin",
            show_default="300 (--small: 8)",
        ),
    ] = None,
    stage1_iters: Annotated[Optional[int], typer.Option(show_default="250 (--small: 8)")] = None,
    stage2_cycles: Annotated[Optional[int], typer.Option(show_default="0")] = None,
    batch_size: Annotated[
        Optional[int], typer.Option(show_default="the preset's (--small: 8)")
    ] = None,
    grasp_angles: Annotated[
        Optional[str],
        typer.Option(help="bins or turned", show_default="the preset's (--small: bins)"),
    ] = None,
    seed: int = 0,
    small: Annotated[
        bool,
        typer.Option(
            "--small", help="The tests' setting: about a minute, says nothing of learning"
        ),
    ] = False,
    candidates: Annotated[
        bool,
        typer.Option(
            "--candidates",
            help="Also measure each round's own model on the held-out objects, promoted or not",
        ),
    ] = False,
    port: int = 8000,
    grpc_port: Annotated[int, typer.Option("--grpc-port")] = 50051,
):
    """Rounds of collect (round 0 random, then the served model's policy via its grasp map),
    fine-tune on everything so far (init_from_model), evaluate, promote only if validation grasp
    AUC did not fall; held-out grasp success per round. A loop job (POST /jobs/loop) on a service
    of its own in --data-dir. A table, then one JSON line."""
    from curiosity.cli.loop import SMALL, run_loop

    body = json.loads(json.dumps(SMALL)) if small else {}
    for name, value in {
        "rounds": rounds,
        "grasps_per_round": grasps_per_round,
        "policy": policy,
        "explore": explore,
        "heldout_grasps": heldout_grasps,
        "seed": seed,
        "candidates": candidates or None,
    }.items():
        if value is not None:
            body[name] = value
    train = {
        k: v
        for k, v in {
            "stage1_iters": stage1_iters,
            "stage2_cycles": stage2_cycles,
            "batch_size": batch_size,
            "grasp_angles": grasp_angles,
        }.items()
        if v is not None
    }
    if train:
        from curiosity.service.jobs.loops import DEFAULT_TRAIN

        body["train"] = {**body.get("train", DEFAULT_TRAIN), **train}
    raise typer.Exit(run_loop(data_dir, body, port=port, grpc_port=grpc_port))


@app.command()
def study(
    server: Server = SERVER,
    key: Key = "",
    preset: Preset = "cpu",
    stage1_iters: Annotated[Optional[int], typer.Option()] = None,
    stage2_cycles: Annotated[Optional[int], typer.Option()] = None,
    batch_size: Annotated[Optional[int], typer.Option()] = None,
    seeds: Annotated[
        str,
        typer.Option(help="Training seeds, comma-separated: every variant trains once per seed"),
    ] = "0,1,2",
    variants: Annotated[
        Optional[str],
        typer.Option(help="Comma-separated; default all (see service/jobs/studies.py)"),
    ] = None,
    out: Annotated[Path, typer.Option(help="Where study.md and study.csv are written")] = Path("."),
):
    """Run the paper's comparison (POST /jobs/study) and write its table as Markdown and CSV."""
    from rich.console import Console
    from rich.progress import Progress

    from curiosity.cli.polling import wait_until

    body: dict[str, Any] = {
        k: v
        for k, v in {
            "preset": preset,
            "stage1_iters": stage1_iters,
            "stage2_cycles": stage2_cycles,
            "batch_size": batch_size,
        }.items()
        if v is not None
    }
    try:
        body["seeds"] = [int(s) for s in seeds.split(",")]
    except ValueError:
        raise typer.BadParameter(
            f"not a list of integers: {seeds!r}", param_hint="--seeds"
        ) from None
    if variants:
        body["variants"] = variants.split(",")
    console = Console(stderr=True)
    with Api(server, key) as c:
        study_id = c.post("/jobs/study", json=body)["study_id"]
        with Progress(console=console) as bars:
            tasks = {}

            def show(state: dict) -> None:
                for variant, job in state["jobs"].items():
                    if variant not in tasks:
                        tasks[variant] = bars.add_task(variant, total=1.0)
                    bars.update(
                        tasks[variant],
                        completed=job["progress"],
                        description=f"{variant} ({job['status']})",
                    )

            wait_until(
                lambda: c.get(f"/studies/{study_id}"),
                lambda state: state["status"] == "done",
                interval=1,
                on_poll=show,
            )
        markdown = c.request("GET", f"/studies/{study_id}/table", params={"format": "md"}).text
        out.mkdir(parents=True, exist_ok=True)
        (out / "study.md").write_text(markdown)
        (out / "study.csv").write_text(
            c.request("GET", f"/studies/{study_id}/table", params={"format": "csv"}).text
        )
    typer.echo(markdown)
    console.print(f"study {study_id}: {out / 'study.md'}, {out / 'study.csv'}")


@app.command()
def worker(
    data_dir: DataDir = None,
    concurrency: Annotated[
        int, typer.Option(help="Jobs run at once (each uses every core it is given)")
    ] = 1,
    hostname: Annotated[
        Optional[str],
        typer.Option(
            help="Celery node name (default celery@<host>): give each worker on one machine its own"
        ),
    ] = None,
    quiet: Annotated[
        bool,
        typer.Option(
            "--quiet",
            help="No start-up banner and no warning about running as "
            "root (the worker `serve` starts beside it)",
        ),
    ] = False,
):
    """Start one Celery worker that runs training and evaluation jobs (CURIOSITY_WORKER_PROBE_FILE:
    touched every CURIOSITY_WORKER_PROBE_S, for health checks)."""
    settings = settings_with(data_dir)
    from curiosity.service import logs

    logs.configure(settings.log_format, settings.log_level)
    if settings.worker_probe_file is not None:
        from curiosity.workers.probe import start_probe

        start_probe(settings.worker_probe_file, settings.worker_probe_s)
    from curiosity.workers.app import app as celery

    # keep this process's format (CURIOSITY_LOG_FORMAT)
    celery.conf.worker_hijack_root_logger = False

    if quiet:
        import warnings

        from celery.exceptions import SecurityWarning

        warnings.filterwarnings("ignore", category=SecurityWarning)
    pool = "--pool=solo" if concurrency == 1 else "--pool=prefork"
    celery.worker_main(
        [
            *(["--quiet"] if quiet else []),
            "worker",
            "--loglevel=INFO",
            f"--concurrency={concurrency}",
            pool,
            "-Q",
            get_settings().worker_queue,
            "--without-gossip",
            "--without-mingle",
            *(["--hostname", hostname] if hostname else []),
        ]
    )


@app.command("export")
def export_(
    format: Annotated[
        str,
        typer.Option(
            "--format", help="hf (parquet files `datasets` loads) or webdataset (tar shards)"
        ),
    ],
    out: Annotated[
        str,
        typer.Option(
            "--out", help="A folder, or s3://bucket/prefix (on CURIOSITY_S3_ENDPOINT_URL)"
        ),
    ],
    kind: Annotated[
        Optional[list[str]],
        typer.Option(
            "--kind", help="grasp, push, poke or views; repeat for several (default: every kind)"
        ),
    ] = None,
    robot: Annotated[
        Optional[str], typer.Option("--robot", help="Only this robot's records")
    ] = None,
    since: Annotated[
        Optional[str],
        typer.Option(
            "--since", help="Only records captured at or after this time (ISO 8601 with its offset)"
        ),
    ] = None,
    split: Annotated[
        Optional[str], typer.Option("--split", help="train, validation or eval")
    ] = None,
    snapshot: Annotated[
        Optional[str],
        typer.Option(
            "--snapshot",
            help="A training job's id: exactly the records its "
            "dataset snapshot holds (the same bytes every time)",
        ),
    ] = None,
    shard_mb: Annotated[
        Optional[float],
        typer.Option(
            "--shard-mb",
            min=0.01,
            show_default="CURIOSITY_EXPORT_SHARD_MB, 64",
            help="A file ends once it passes this size (MB)",
        ),
    ] = None,
    license: Annotated[
        str, typer.Option("--license", help="The licence field of the dataset card")
    ] = "other",
    data_dir: DataDir = None,
):
    """Write the stored interactions in a standard format, with a dataset card: a table, then one
    line of JSON (counts per kind and split, the files, the location)."""
    from curiosity.cli.exchange import last_line, parse_since, run_export
    from curiosity.service.exchange.records import KINDS, Selection

    try:
        sel = Selection(
            kinds=tuple(kind or KINDS),
            robot=robot,
            since=parse_since(since),
            split=split,
            snapshot=snapshot,
        )
    except ValueError as e:
        fail(str(e), EXIT_USAGE)
    settings = settings_with(data_dir)
    summary = run_export(
        settings,
        sel,
        format,
        out,
        shard_bytes=int((shard_mb or settings.export_shard_mb) * 1e6),
        license=license,
        console=_stderr(),
    )
    typer.echo(last_line(summary))


@app.command("import")
def import_(
    src: Annotated[str, typer.Argument(help="A folder an export wrote, or s3://bucket/prefix")],
    format: Annotated[str, typer.Option("--format", help="hf or webdataset")],
    server: Server = SERVER,
    key: Key = "",
    grpc: Annotated[
        Optional[str],
        typer.Option("--grpc", help="Send over the gRPC stream at host:port instead of REST"),
    ] = None,
):
    """Send an exported dataset's records to a server through the robots' ingest path (the same
    checks, exactly once: a rerun imports nothing new); bad rows are named and the rest goes in.
    A table, then one line of JSON. Exit status 1 when a row was not imported."""
    from curiosity.cli.exchange import last_line, run_import

    summary = run_import(
        src, format, get_settings(), server=server, key=key, grpc=grpc, console=_stderr()
    )
    typer.echo(last_line(summary))
    if summary["bad"]:
        raise typer.Exit(EXIT_REFUSED)


@db_app.command("upgrade")
def db_upgrade(data_dir: DataDir = None, revision: str = "head"):
    """Apply migrations up to REVISION (production runs this once per release)."""
    from curiosity.service.storage.db import upgrade

    settings = settings_with(data_dir)
    upgrade(settings.resolved_database_url(), revision)
    typer.echo(f"database at {revision}")


def _database(data_dir) -> Database:
    return Database(settings_with(data_dir))


def _where(settings: Settings) -> str:
    """The database a local key command wrote to, in words (no password)."""
    from sqlalchemy.engine import make_url

    url = settings.resolved_database_url()
    if url.startswith("sqlite"):
        return (
            f"the data directory {settings.data_dir.resolve()} (its database "
            f"{url.removeprefix('sqlite:///')})"
        )
    return f"the database {make_url(url).render_as_string(hide_password=True)}"


AdminKey = Annotated[
    str,
    typer.Option(
        "--key",
        envvar=["CURIOSITY_KEY", "CURIOSITY_ADMIN_KEY"],
        show_default=False,
        help="An admin key of that server (with --server)",
    ),
]
KeyServer = Annotated[
    Optional[str],
    typer.Option(
        "--server",
        envvar="CURIOSITY_SERVER",
        show_default=False,
        help="A running server's URL: the key is made there (POST /keys); "
        "--data-dir instead: in that data directory's database "
        "(bootstrapping)",
    ),
]


def _key_server(ctx: typer.Context, server: str | None, data_dir: Path | None) -> str | None:
    """The server a key command goes to, or None for the data directory's database. The command
    line comes before the environment: `--data-dir` goes local even with CURIOSITY_SERVER set,
    `--server` with `--data-dir` is bad usage. A key written to a data directory that does not
    exist yet goes nowhere a server reads, so the default one is never made here."""
    # by name: typer carries its own copy of click, whose ParameterSource is not click's
    given = {
        name: getattr(ctx.get_parameter_source(name), "name", None) == "COMMANDLINE"
        for name in ("server", "data_dir")
    }
    if given["server"] and given["data_dir"]:
        raise typer.BadParameter(
            "--server and --data-dir name two places for the key: give one", param_hint="--data-dir"
        )
    if server and not given["data_dir"]:
        return server
    settings = settings_with(data_dir)
    if (
        data_dir is None
        and settings.resolved_database_url().startswith("sqlite")
        and not settings.data_dir.exists()
    ):
        fail(
            f"no data directory at {settings.data_dir.resolve()}: give --server URL (or "
            "CURIOSITY_SERVER) for a running server, or --data-dir DIR for the server's data "
            "directory (a new one is made there)",
            EXIT_USAGE,
        )
    return None


def _key_line(row: dict) -> str:
    return (
        f"{row['id']}\t{row['prefix']}\t{','.join(row['scopes'])}\t{row['name']}\t"
        f"{row['created_at']}\t{row['revoked_at'] or '-'}"
    )


@keys_app.command("create")
def keys_create(
    ctx: typer.Context,
    scopes: Annotated[str, typer.Option(help="Comma-separated: ingest, train, infer, admin")],
    name: Annotated[str, typer.Option(help="Who or what the key is for")] = "",
    server: KeyServer = None,
    key: AdminKey = "",
    data_dir: DataDir = None,
):
    """Create a key; the secret is printed once, as the last line."""
    from curiosity.service import keys
    from curiosity.service.errors import InvalidInput

    try:
        wanted = keys.parse_scopes(
            scopes
        )  # a bad scope is refused here, before anything is written
    except InvalidInput as e:
        raise typer.BadParameter(e.detail, param_hint="--scopes") from None
    if server := _key_server(ctx, server, data_dir):
        with Api(server, key) as api:
            row = api.post("/keys", json={"scopes": wanted, "name": name})
        typer.echo(
            f"key {row['id']} ({row['prefix']}) "
            f"scopes={','.join(row['scopes'])} name={row['name']!r} on {server}",
            err=True,
        )
        typer.echo(row["secret"])
        return
    settings = settings_with(data_dir)
    existed = settings.data_dir.exists()
    with _database(data_dir).session() as session:
        row, secret = keys.create_key(session, scopes=wanted, name=name)
        typer.echo(
            f"key {row.id} ({row.prefix}) scopes={row.scopes} name={row.name!r} written to "
            f"{_where(settings)}"
            + ("" if existed else " (created now)")
            + (
                "; only a server using this database accepts it (--server URL makes it on a "
                "running one)"
            ),
            err=True,
        )
    typer.echo(secret)


@keys_app.command("list")
def keys_list(
    ctx: typer.Context, server: KeyServer = None, key: AdminKey = "", data_dir: DataDir = None
):
    """Every key: id, prefix, scopes, name, created, revoked (tab-separated)."""
    from curiosity.service import keys

    if server := _key_server(ctx, server, data_dir):
        with Api(server, key) as api:
            rows = api.get("/keys")["items"]
    else:
        with _database(data_dir).session() as session:
            rows = [keys.to_dict(row) for row in keys.list_keys(session)]
    for row in rows:
        typer.echo(_key_line(row))


@keys_app.command("revoke")
def keys_revoke(
    ctx: typer.Context,
    key_id: int,
    server: KeyServer = None,
    key: AdminKey = "",
    data_dir: DataDir = None,
):
    """Revoke a key by id: it is refused from the next request on."""
    from curiosity.service import keys

    if server := _key_server(ctx, server, data_dir):
        with Api(server, key) as api:
            api.delete(f"/keys/{key_id}")
    else:
        with _database(data_dir).session() as session:
            keys.revoke_key(session, key_id=key_id)
    typer.echo(f"key {key_id} revoked")


# --- jobs, training and models on a running server ------------------------------------------------

Json = Annotated[bool, typer.Option("--json", help="Print the server's JSON")]


def _print_json(data) -> None:
    typer.echo(json.dumps(data, indent=2))


def _table(columns: list[str], rows: list[list]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(*columns, box=None, pad_edge=False)
    for row in rows:
        table.add_row(*["-" if v is None else str(v) for v in row])
    Console(width=None if sys.stdout.isatty() else 200).print(table)


def _stderr():
    from rich.console import Console

    return Console(stderr=True)


def _watch(api: Api, job_id: str) -> dict:
    from curiosity.cli.watch import watch

    job = watch(api, job_id, _stderr())
    if job["status"] != "succeeded":
        fail(
            f"job {job_id} {job['status']}" + (f": {job['error']}" if job.get("error") else ""),
            EXIT_REFUSED,
        )
    return job


@jobs_app.command("list")
def jobs_list(
    server: Server = SERVER,
    key: Key = "",
    status: Annotated[
        Optional[str], typer.Option(help="queued, running, succeeded, failed or canceled")
    ] = None,
    limit: int = 50,
    as_json: Json = False,
):
    """Jobs, newest first."""
    with Api(server, key) as api:
        items = api.get("/jobs", params={"limit": limit, **({"status": status} if status else {})})[
            "items"
        ]
    if as_json:
        return _print_json(items)
    from curiosity.cli.watch import phase_text

    _table(
        ["id", "kind", "status", "progress", "where", "model", "created"],
        [
            [
                j["id"],
                j["kind"],
                j["status"],
                f"{100 * j['progress']:.0f}%",
                phase_text(j) or None,
                j["model_id"],
                j["created_at"],
            ]
            for j in items
        ],
    )


@jobs_app.command("show")
def jobs_show(job_id: str, server: Server = SERVER, key: Key = ""):
    """One job as JSON: config, status, progress, per-task losses, its model."""
    with Api(server, key) as api:
        _print_json(api.get(f"/jobs/{job_id}"))


@jobs_app.command("watch")
def jobs_watch(job_id: str, server: Server = SERVER, key: Key = ""):
    """Follow a job until it ends (exit status 0 only if it succeeded)."""
    with Api(server, key, timeout=None) as api:
        job = _watch(api, job_id)
    typer.echo(job.get("model_id") or job["id"])


@jobs_app.command("cancel")
def jobs_cancel(job_id: str, server: Server = SERVER, key: Key = ""):
    """Cancel a job: a queued one ends now, a running one at its next step."""
    with Api(server, key) as api:
        job = api.post(f"/jobs/{job_id}/cancel")
    typer.echo(
        f"job {job_id} {job['status']}"
        + (" (cancel requested)" if job["status"] == "running" else "")
    )


@app.command()
def train(
    server: Server = SERVER,
    key: Key = "",
    preset: Preset = "cpu",
    tasks: Annotated[
        Optional[str],
        typer.Option(
            help="Comma-separated: grasp, push, poke, identity, autoencoder (default: the preset's)"
        ),
    ] = None,
    stage1_iters: Annotated[
        Optional[int], typer.Option(help="Stage 1 steps (default: the preset's)")
    ] = None,
    stage2_cycles: Annotated[
        Optional[int], typer.Option(help="Stage 2 cycles (default: the preset's)")
    ] = None,
    batch_size: Annotated[Optional[int], typer.Option(help="Default: the preset's")] = None,
    grasp_distill_steps: Annotated[
        Optional[int],
        typer.Option(
            help="Steps distilling a turned grasp head into the served one-pass map; 0 serves the "
            "turned head (default: the preset's)"
        ),
    ] = None,
    seed: Annotated[Optional[int], typer.Option(help="Default: the preset's")] = None,
    workers: Annotated[
        Optional[int],
        typer.Option(
            min=1,
            help="Data-parallel ranks, one worker process each; the "
            "global batch is this times --batch-size (default: 1)",
        ),
    ] = None,
    name: str = "",
    evaluate: Annotated[
        bool, typer.Option(help="Evaluate on the held-out objects afterwards")
    ] = True,
    wait: Annotated[bool, typer.Option(help="Watch the job until it ends")] = True,
):
    """Train a model (POST /jobs/train) and watch it: progress and per-task losses. Prints the
    model id (or, with --no-wait, the job id) as the last line."""
    body: dict[str, Any] = {
        k: v
        for k, v in {
            "preset": preset,
            "stage1_iters": stage1_iters,
            "stage2_cycles": stage2_cycles,
            "batch_size": batch_size,
            "grasp_distill_steps": grasp_distill_steps,
            "seed": seed,
            "workers": workers,
            "name": name or None,
        }.items()
        if v is not None
    }
    if tasks:
        body["tasks"] = [t.strip() for t in tasks.split(",") if t.strip()]
    body["evaluate"] = evaluate
    with Api(server, key, timeout=None) as api:
        job_id = api.post("/jobs/train", json=body)["job_id"]
        _stderr().print(f"job {job_id} queued", highlight=False)
        if not wait:
            return typer.echo(job_id)
        job = _watch(api, job_id)
    typer.echo(job["model_id"])


@models_app.command("list")
def models_list(server: Server = SERVER, key: Key = "", as_json: Json = False):
    """Trained models, newest first; `*` marks the served one."""
    with Api(server, key) as api:
        listing = api.get("/models")
    if as_json:
        return _print_json(listing)
    _table(
        ["", "id", "name", "preset", "created", "job"],
        [
            [
                "*" if m["promoted"] else "",
                m["id"],
                m["name"],
                m["preset"],
                m["created_at"],
                m["job_id"],
            ]
            for m in listing["items"]
        ],
    )


@models_app.command("show")
def models_show(model_id: str, server: Server = SERVER, key: Key = "", as_json: Json = False):
    """One model for a person: its figures against the baselines on the held-out objects (a table),
    the verdicts in words, its heads, the export's verification, its provenance and reproducibility
    check. --json: the server's JSON instead (the provenance still said on stderr)."""
    from rich.console import Console

    from curiosity.cli.demo import print_model
    from curiosity.cli.report import provenance_lines

    with Api(server, key) as api:
        model = api.get(f"/models/{model_id}")
    if as_json:
        _print_json(model)
        for line in provenance_lines(model):
            _stderr().print(
                line,
                style="bold red" if line.startswith("NOT") else None,
                highlight=False,
                soft_wrap=True,
            )
        return
    out = Console(width=None if sys.stdout.isatty() else 200)
    out.print(
        " · ".join(
            filter(
                None,
                [
                    f"model {model['id']}",
                    model.get("name") and f"name {model['name']}",
                    f"preset {model.get('preset')}",
                    f"created {model.get('created_at')}",
                    model.get("job_id") and f"job {model['job_id']}",
                    model.get("promoted") and "served",
                ],
            )
        ),
        highlight=False,
        soft_wrap=True,
    )
    print_model(out, model, heads=True)


@models_app.command("promote")
def models_promote(
    model_id: str,
    server: Server = SERVER,
    key: Key = "",
    wait: Annotated[bool, typer.Option(help="Wait for its retrieval index to be built")] = True,
):
    """Serve this model from every API process (and build its retrieval index if it has none)."""
    with Api(server, key, timeout=None) as api:
        answer = api.post(f"/models/{model_id}/promote")
        if answer["index_job_id"] and wait:
            _watch(api, answer["index_job_id"])
        # and until this API process serves it, its retrieval index loaded (/readyz says so)
        if wait:
            from curiosity.cli.polling import wait_until

            def serving(checks: dict) -> bool:
                return checks.get("model") == f"serving model {model_id}" and str(
                    checks.get("retrieval")
                ).startswith("ready")

            wait_until(
                lambda: api.http.get("/readyz").json().get("checks", {}),
                serving,
                timeout=300,
                interval=0.5,
            )
    typer.echo(
        f"model {model_id} promoted"
        + (f" (index job {answer['index_job_id']})" if answer["index_job_id"] else "")
    )


@records_app.command("quarantine")
def records_quarantine(
    interaction_id: str,
    reason: Annotated[str, typer.Option(help="Why, for the record")] = "",
    data_dir: DataDir = None,
):
    """Keep a record out of every later training snapshot."""
    from curiosity.service.errors import NotFound
    from curiosity.service.interactions.curation import quarantine

    try:
        with _database(data_dir).session() as session:
            out = quarantine(session, interaction_id, reason=reason)
    except NotFound as e:
        # typer.Exit hands a message to sys.exit, which prints it (typed: an exit code)
        raise typer.Exit(f"curiosity: {e.detail}") from None  # type: ignore[arg-type]
    typer.echo(f"quarantined {out['id']} at {out['quarantined_at']}")


@records_app.command(
    "delete",
    help=(
        "Delete a record and its image links; `curiosity blobs sweep` then removes images nothing "
        "else uses."
    ),
)
def records_delete(interaction_id: str, data_dir: DataDir = None):
    from curiosity.service.errors import NotFound
    from curiosity.service.interactions.curation import delete_record

    try:
        with _database(data_dir).session() as session:
            out = delete_record(session, interaction_id)
    except NotFound as e:
        # typer.Exit hands a message to sys.exit, which prints it (typed: an exit code)
        raise typer.Exit(f"curiosity: {e.detail}") from None  # type: ignore[arg-type]
    typer.echo(
        f"deleted {out['id']} ({len(out['images'])} image links; run `curiosity blobs sweep` to "
        "reclaim them)"
    )


@blobs_app.command("sweep")
def blobs_sweep(
    data_dir: DataDir = None,
    grace_s: Annotated[
        float, typer.Option(help="Leave blobs younger than this: their record may be committing")
    ] = 3600,
    dry_run: bool = False,
):
    """Delete blobs that nothing stored refers to (left by a crash between blob and commit, or by a
    deleted record). Safe beside ingest: a blob that a record commits with is never removed."""
    from curiosity.service.storage.blobs import make_blob_store
    from curiosity.service.storage.sweep import sweep_orphans

    settings = settings_with(data_dir)
    with _database(data_dir).session() as session:
        removed = sweep_orphans(
            session, make_blob_store(settings), grace_s=grace_s, dry_run=dry_run
        )
    typer.echo(f"{'would remove' if dry_run else 'removed'} {len(removed)} orphan blob(s)")


@blobs_app.command("verify")
def blobs_verify(
    data_dir: DataDir = None,
    sample: Annotated[
        Optional[int],
        typer.Option(
            min=1, show_default=False, help="Read this many blobs, drawn at random (default: all)"
        ),
    ] = None,
):
    """Read the blobs the database names (every one, or a sample) and check each against its sha256:
    a table of the missing and corrupt ones with the records and models naming them, the counts,
    and last a line of JSON. Exit status 1 when one is missing or corrupt."""
    from rich.progress import Progress

    from curiosity.service.storage import verify
    from curiosity.service.storage.blobs import make_blob_store

    settings = settings_with(data_dir)
    db, blobs = _database(data_dir), make_blob_store(settings)
    with db.read() as session:
        keys, stored = verify.keys_to_check(session, sample)
    with Progress(console=_stderr(), transient=True) as progress:
        task = progress.add_task("verifying blobs", total=len(keys))
        problems = verify.check(blobs, keys, on_checked=lambda: progress.advance(task))
    with db.read() as session:
        found = verify.findings(session, problems)

    def named(f: verify.Finding) -> str:
        names = [f"record {r}" for r in f.records[:3]] + f.others[:3]
        more = len(f.records) + len(f.others) - len(names)
        return ", ".join(names) + (f" and {more} more" if more else "") if names else "nothing"

    if found:
        _table(["blob", "problem", "named by"], [[f.key, f.problem, named(f)] for f in found])
    summary = verify.counts(len(keys), stored, found)
    _table(list(summary), [list(summary.values())])
    typer.echo(json.dumps(summary))
    if found:
        raise typer.Exit(EXIT_REFUSED)


@transfer_app.command("build")
def transfer_build(
    out: Annotated[
        Path,
        typer.Option(help="The .npz file to write (CURIOSITY_TRANSFER_SET names it to the jobs)"),
    ],
    views: Annotated[int, typer.Option(min=2, help="Views of each object")] = 16,
    size: Annotated[int, typer.Option(min=32, help="Image side, pixels")] = 128,
    seed: int = 0,
    objects: Annotated[
        Optional[str], typer.Option(help="Comma-separated object names (default: all)")
    ] = None,
):
    """Render the transfer set from the installed object models (the `transfer` extra): every object
    from `views` viewpoints under varied light, scale and floor, each view also on a plain floor."""
    from curiosity.robot.sim.transfer import AssetsMissing, build

    try:
        info = build(
            out,
            objects.split(",") if objects else None,
            views=views,
            size=size,
            seed=seed,
            log=lambda line: typer.echo(line, err=True),
        )
    except AssetsMissing as e:
        fail(str(e), EXIT_USAGE)
    typer.echo(json.dumps(info, sort_keys=True))


if __name__ == "__main__":
    app()
