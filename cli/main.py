"""The `curiosity` command line: serve, worker, robot, demo, study, keys, db, blobs and records."""

from pathlib import Path
from typing import Annotated, Optional

import typer

from service.config import Settings, get_settings
from service.storage.db import Database

app = typer.Typer(help="Curiosity: robots' interactions in, a learned visual representation out.",
                  no_args_is_help=True)
keys_app = typer.Typer(help="Create, list and revoke API keys.", no_args_is_help=True)
db_app = typer.Typer(help="Database schema migrations.", no_args_is_help=True)
blobs_app = typer.Typer(help="Blob store maintenance.", no_args_is_help=True)
records_app = typer.Typer(help="Put stored records right: quarantine or delete one (as an admin).", no_args_is_help=True)
app.add_typer(keys_app, name="keys")
app.add_typer(db_app, name="db")
app.add_typer(blobs_app, name="blobs")
app.add_typer(records_app, name="records")


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True,
                               "help_option_names": []}, add_help_option=False)
def robot(ctx: typer.Context):
    """The simulated robot: collect grasps, pushes, pokes and views in PyBullet and send them
    (`curiosity robot --help`). A client of the service: it talks to it over the wire only."""
    try:
        from robot.cli import robot_app  # imported on use: PyBullet is the `robot` extra
    except ImportError as e:
        raise typer.Exit(f"curiosity robot needs the robot extra (pip install 'curiosity[robot]'): {e}") from None
    robot_app(args=ctx.args, prog_name="curiosity robot")

DataDir = Annotated[Optional[Path], typer.Option("--data-dir", help="Data directory (embedded default)")]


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
    host: Annotated[Optional[str], typer.Option(help="Address to bind")] = None,
    port: Annotated[Optional[int], typer.Option(help="REST port")] = None,
    grpc_port: Annotated[Optional[int], typer.Option("--grpc-port", help="gRPC port")] = None,
):
    """Serve REST and gRPC together (the embedded default needs no other server)."""
    import asyncio

    from service.serve import serve as run

    settings = settings_with(data_dir, host=host, port=port, grpc_port=grpc_port)
    asyncio.run(run(settings))


@app.command()
def demo(
    data_dir: Annotated[Path, typer.Option("--data-dir", help="Where the demo keeps everything")] = Path("./curiosity-demo"),
    keep_serving: Annotated[bool, typer.Option("--keep-serving", help="Leave the service running afterwards")] = False,
    port: int = 8000,
    grpc_port: Annotated[int, typer.Option("--grpc-port")] = 50051,
    scale: Annotated[float, typer.Option(help="Multiply the robot's record counts (1.0: the full demo)")] = 1.0,
    stage1_iters: Annotated[Optional[int], typer.Option(help="Override the cpu preset")] = None,
    stage2_cycles: Annotated[Optional[int], typer.Option(help="Override the cpu preset")] = None,
):
    """The whole loop on one machine: serve, robot, train, evaluate, export, promote, index, query."""
    from cli.demo import run_demo

    train = {k: v for k, v in {"stage1_iters": stage1_iters, "stage2_cycles": stage2_cycles}.items() if v is not None}
    raise typer.Exit(run_demo(data_dir, keep_serving=keep_serving, port=port, grpc_port=grpc_port, scale=scale,
                              train=train))


@app.command()
def study(
    server: Annotated[str, typer.Option(help="API base URL")] = "http://127.0.0.1:8000",
    key: Annotated[str, typer.Option(envvar="CURIOSITY_KEY", help="API key with the train scope")] = "",
    preset: str = "cpu",
    stage1_iters: Annotated[Optional[int], typer.Option()] = None,
    stage2_cycles: Annotated[Optional[int], typer.Option()] = None,
    batch_size: Annotated[Optional[int], typer.Option()] = None,
    seeds: Annotated[str, typer.Option(help="Training seeds, comma-separated: every variant trains once per seed")] = "0,1,2",
    variants: Annotated[Optional[str], typer.Option(help="Comma-separated; default all (see service/jobs/studies.py)")] = None,
    out: Annotated[Path, typer.Option(help="Where study.md and study.csv are written")] = Path("."),
):
    """Run the paper's comparison (POST /jobs/study) and write its table as Markdown and CSV."""
    import httpx
    from rich.console import Console
    from rich.progress import Progress

    from cli.polling import wait_until

    body = {k: v for k, v in {"preset": preset, "stage1_iters": stage1_iters, "stage2_cycles": stage2_cycles,
                              "batch_size": batch_size}.items() if v is not None}
    try:
        body["seeds"] = [int(s) for s in seeds.split(",")]
    except ValueError:
        raise typer.BadParameter(f"not a list of integers: {seeds!r}", param_hint="--seeds") from None
    if variants:
        body["variants"] = variants.split(",")
    console = Console(stderr=True)
    with httpx.Client(base_url=server, headers={"Authorization": f"Bearer {key}"}, timeout=60) as c:
        r = c.post("/jobs/study", json=body)
        if r.status_code != 202:
            raise typer.Exit(f"POST /jobs/study: {r.status_code} {r.text}")
        study_id = r.json()["study_id"]
        with Progress(console=console) as bars:
            tasks = {}

            def show(state: dict) -> None:
                for variant, job in state["jobs"].items():
                    if variant not in tasks:
                        tasks[variant] = bars.add_task(variant, total=1.0)
                    bars.update(tasks[variant], completed=job["progress"], description=f"{variant} ({job['status']})")

            wait_until(lambda: c.get(f"/studies/{study_id}").json(), lambda state: state["status"] == "done",
                       interval=1, on_poll=show)
        markdown = c.get(f"/studies/{study_id}/table", params={"format": "md"}).text
        out.mkdir(parents=True, exist_ok=True)
        (out / "study.md").write_text(markdown)
        (out / "study.csv").write_text(c.get(f"/studies/{study_id}/table", params={"format": "csv"}).text)
    typer.echo(markdown)
    console.print(f"study {study_id}: {out / 'study.md'}, {out / 'study.csv'}")


@app.command()
def worker(
    data_dir: DataDir = None,
    concurrency: Annotated[int, typer.Option(help="Jobs run at once (each uses every core it is given)")] = 1,
):
    """Start one Celery worker that runs training and evaluation jobs."""
    settings_with(data_dir)
    from workers.app import app as celery

    celery.worker_main(["worker", "--loglevel=INFO", f"--concurrency={concurrency}", "--pool=solo" if concurrency == 1
                        else "--pool=prefork", "-Q", get_settings().worker_queue, "--without-gossip", "--without-mingle"])


@db_app.command("upgrade")
def db_upgrade(data_dir: DataDir = None, revision: str = "head"):
    """Apply migrations up to REVISION (production runs this once per release)."""
    from service.storage.db import upgrade

    settings = settings_with(data_dir)
    upgrade(settings.resolved_database_url(), revision)
    typer.echo(f"database at {revision}")


def _database(data_dir) -> Database:
    return Database(settings_with(data_dir))


@keys_app.command("create")
def keys_create(
    scopes: Annotated[str, typer.Option(help="Comma-separated: ingest, train, infer, admin")],
    name: Annotated[str, typer.Option(help="Who or what the key is for")] = "",
    data_dir: DataDir = None,
):
    """Create a key; the secret is printed once, as the last line."""
    from service import keys

    with _database(data_dir).session() as session:
        row, secret = keys.create_key(session, scopes=scopes.split(","), name=name)
        typer.echo(f"key {row.id} ({row.prefix}) scopes={row.scopes} name={row.name!r}", err=True)
    typer.echo(secret)


@keys_app.command("list")
def keys_list(data_dir: DataDir = None):
    """Every key: id, prefix, scopes, name, created, revoked."""
    from service import keys

    with _database(data_dir).session() as session:
        for row in keys.list_keys(session):
            revoked = row.revoked_at.isoformat() if row.revoked_at else "-"
            typer.echo(f"{row.id}\t{row.prefix}\t{row.scopes}\t{row.name}\t{row.created_at.isoformat()}\t{revoked}")


@keys_app.command("revoke")
def keys_revoke(key_id: int, data_dir: DataDir = None):
    """Revoke a key by id: it is refused from the next request on."""
    from service import keys

    with _database(data_dir).session() as session:
        row = keys.revoke_key(session, key_id=key_id)
        typer.echo(f"key {row.id} revoked")


@records_app.command("quarantine")
def records_quarantine(interaction_id: str, reason: Annotated[str, typer.Option(help="Why, for the record")] = "",
                       data_dir: DataDir = None):
    """Keep a record out of every later training snapshot."""
    from service.errors import NotFound
    from service.interactions.curation import quarantine

    try:
        with _database(data_dir).session() as session:
            out = quarantine(session, interaction_id, reason=reason)
    except NotFound as e:
        raise typer.Exit(f"curiosity: {e.detail}") from None
    typer.echo(f"quarantined {out['id']} at {out['quarantined_at']}")


@records_app.command("delete")
def records_delete(interaction_id: str, data_dir: DataDir = None):
    """Delete a record and its image links; `curiosity blobs sweep` then removes images nothing else uses."""
    from service.errors import NotFound
    from service.interactions.curation import delete_record

    try:
        with _database(data_dir).session() as session:
            out = delete_record(session, interaction_id)
    except NotFound as e:
        raise typer.Exit(f"curiosity: {e.detail}") from None
    typer.echo(f"deleted {out['id']} ({len(out['images'])} image links; run `curiosity blobs sweep` to reclaim them)")


@blobs_app.command("sweep")
def blobs_sweep(
    data_dir: DataDir = None,
    grace_s: Annotated[float, typer.Option(help="Leave blobs younger than this: their record may be committing")] = 3600,
    dry_run: bool = False,
):
    """Delete blobs that no stored record refers to (left by a crash between blob and commit)."""
    from service.storage.blobs import make_blob_store
    from service.storage.sweep import sweep_orphans

    settings = settings_with(data_dir)
    with _database(data_dir).session() as session:
        removed = sweep_orphans(session, make_blob_store(settings), grace_s=grace_s, dry_run=dry_run)
    typer.echo(f"{'would remove' if dry_run else 'removed'} {len(removed)} orphan blob(s)")


if __name__ == "__main__":
    app()
