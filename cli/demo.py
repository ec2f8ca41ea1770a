"""`curiosity demo`: the whole loop on one machine, on the embedded default, as a user would run it.

Start the service; the simulated robot collects on training objects and on held-out evaluation
objects and sends everything over the wire; train the `cpu` preset (at the demo's budget,
DEMO_TRAIN) with evaluation against the random-init and colour-histogram baselines; promote (the
worker exports, verifies and indexes); then call /retrieve and /graspmap as any client would. A
results table at the end and an HTML report in the data directory. Every step goes
through the public API.

The robot's records are a function of their seed, not of the order its parallel workers send them
in, and the model a function of the records (docs/design.md, "Reproducibility"); the demo's own
choices (the query image, the grasp image) are the records of lowest id, so two runs print the
same table and the same answers, and the dataset fingerprint that says so."""

import secrets
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from curiosity.cli.local import LocalService
from curiosity.cli.polling import wait_job
from curiosity.cli.report import (
    FIGURES,
    METHODS,
    MISSING,
    NAMES,
    head_figure,
    provenance_lines,
    sig,
    with_interval,
    write_report,
)
from curiosity.cli.watch import phase_text
from curiosity.robot.sim.trials import compare, heldout_success, verdict_line
from curiosity.service.jobs.lifecycle import SUCCEEDED
from curiosity.service.models.verdicts import NOT_COMPUTED, figure_text, marked, said

# a log file is as wide as a wide terminal: tables and verdicts are not cut at 80 columns
console = Console(stderr=True, width=None if sys.stderr.isatty() else 200)


class DemoFailed(Exception):
    pass


# The demo must finish within 10 minutes on 2 cores (a ~2.5x slower machine than the one the cpu
# preset was sized on): 0.6 of the preset's records and 0.4-0.5 of its steps; the preset's own
# figures are measured at its full budget (docs/benchmarks.md, "The demo").
DEMO_TRAIN = {"stage1_iters": 100, "stage2_cycles": 60}


@dataclass
class Demo:
    data_dir: Path
    port: int = 8000
    grpc_port: int = 50051
    grasps: int = 360
    pushes: int = 180
    pokes: int = 180
    views: int = 120
    eval_objects: int = 250  # every held-out object: fewer cannot tell a model from a baseline
    workers: int = 2
    train: dict = field(default_factory=dict)  # overrides of the cpu preset, on top of DEMO_TRAIN
    key: str = field(default_factory=lambda: "demo-" + secrets.token_urlsafe(16))
    timings: list[tuple[str, float]] = field(default_factory=list)
    service: LocalService | None = None
    transfer_objects: int | None = None  # objects of the transfer set rendered (None: all of them)
    # views an object: 8 keep the demo within its 10 minutes (16, the set's own, add ~2.5 minutes of
    # rendering and measuring); the objects are the intervals' unit, and all 52 are kept
    transfer_views: int = 8

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def step(self, name: str):
        demo = self

        class _Step:
            def __enter__(self):
                console.rule(f"[bold]{name}")
                self.start = time.perf_counter()

            def __exit__(self, exc_type, exc, tb):
                elapsed = time.perf_counter() - self.start
                demo.timings.append((name + ("" if exc_type is None else " (failed)"), elapsed))
                console.print(f"[dim]{name}: {elapsed:.1f} s[/dim]")

        return _Step()

    # --- the steps --------------------------------------------------------------------------------

    def transfer_set(self) -> Path | None:
        """The transfer set (household objects from outside the world, docs/transfer.md), rendered
        into the data directory once, for the training job to measure the model on; None, and
        why, where the `transfer` extra's object models are not installed."""
        from curiosity.robot.sim.transfer import OBJECTS, AssetsMissing, build

        path = self.data_dir / "transfer.npz"
        if path.exists():
            return path
        names = list(OBJECTS)[: self.transfer_objects] if self.transfer_objects else None
        try:
            info = build(path, names, views=self.transfer_views, log=lambda line: None)
        except (AssetsMissing, ImportError) as e:
            console.print(
                f"no transfer figure: the transfer set cannot be rendered here ({e})",
                highlight=False,
            )
            return None
        console.print(
            f"transfer set: {info['objects']} household objects x {info['views']} views "
            f"({info['seconds']:.0f} s)"
        )
        return path

    def start_service(self, transfer: Path | None = None) -> None:
        env = {"CURIOSITY_TRANSFER_SET": str(transfer)} if transfer else {}
        self.service = LocalService(
            self.data_dir,
            env,
            port=self.port,
            grpc_port=self.grpc_port,
            admin_key=self.key,
            log_name="serve.log",
        )
        try:
            self.service.start(timeout=90, ready="/readyz")
        except (RuntimeError, TimeoutError) as e:
            raise DemoFailed(str(e)) from None
        console.print(
            f"service up at {self.url} (gRPC 127.0.0.1:{self.grpc_port}), data in {self.data_dir}"
        )

    def client(self) -> httpx.Client:
        return httpx.Client(
            base_url=self.url, headers={"Authorization": f"Bearer {self.key}"}, timeout=120
        )

    def collect(self) -> dict:
        from curiosity.robot.cli import run_robot

        summary = run_robot(
            self.url,
            self.key,
            grasps=self.grasps,
            pushes=self.pushes,
            pokes=self.pokes,
            views=self.views,
            eval_objects=self.eval_objects,
            workers=self.workers,
            seed=0,
            spool_dir=self.data_dir / "robot-spool",
            samples_dir=self.data_dir / "samples",
            console=console,
            check=False,
        )
        if not summary.ok:
            raise DemoFailed(
                f"the robot did not deliver everything: {summary.error or summary.undelivered}"
            )
        with self.client() as c:
            return c.get("/stats").json()

    def wait_job(self, c: httpx.Client, job_id: str, label: str) -> dict:
        columns = [
            TextColumn(f"{label:12}"),
            BarColumn(),
            TextColumn("{task.percentage:>5.1f}%"),
            TextColumn("{task.fields[where]}"),
            TextColumn("{task.fields[losses]}"),
            TimeElapsedColumn(),
        ]
        with Progress(*columns, console=console) as bar:
            task = bar.add_task(label, total=1.0, losses="", where="")

            last_line: list[Any] = [0.0, None]  # when the last plain line was, and its phase

            def show(job: dict) -> None:
                losses = " ".join(f"{k} {v:.3f}" for k, v in (job.get("losses") or {}).items())
                where = phase_text(job)
                bar.update(task, completed=job["progress"], losses=losses, where=where)
                # a log file sees no bar: a plain progress line every 15 s, and at
                # each new phase, instead
                if not console.is_terminal and (
                    time.monotonic() - last_line[0] >= 15 or job.get("phase") != last_line[1]
                ):
                    last_line[:] = [time.monotonic(), job.get("phase")]
                    console.print(
                        f"{label}: {job['status']} {100 * job['progress']:.0f}% {where} {losses}",
                        soft_wrap=True,
                    )

            job = wait_job(c, job_id, on_poll=show)
        if job["status"] != SUCCEEDED:
            raise DemoFailed(f"{label} job {job_id} {job['status']}: {job['error']}")
        return job

    def train_model(self, c: httpx.Client) -> tuple[dict, dict]:
        r = c.post(
            "/jobs/train",
            json={"preset": "cpu", "evaluate": True, "name": "demo", **DEMO_TRAIN, **self.train},
        )
        if r.status_code != 202:
            raise DemoFailed(f"POST /jobs/train: {r.status_code} {r.text}")
        job = self.wait_job(c, r.json()["job_id"], "training")
        model = c.get(f"/models/{job['model_id']}").json()
        return job, model

    def promote(self, c: httpx.Client, model_id: str) -> None:
        r = c.post(f"/models/{model_id}/promote")
        if r.status_code != 200:
            raise DemoFailed(f"promote: {r.status_code} {r.text}")
        if r.json()["index_job_id"]:
            self.wait_job(c, r.json()["index_job_id"], "indexing")
        deadline = time.monotonic() + 60
        while True:
            checks = c.get("/readyz").json()["checks"]
            if checks["model"] == f"serving model {model_id}" and checks["retrieval"].startswith(
                "ready"
            ):
                console.print(f"serving model {model_id}; retrieval {checks['retrieval']}")
                return
            if time.monotonic() > deadline:
                raise DemoFailed(f"the API did not start serving the promoted model: {checks}")
            time.sleep(0.3)

    @staticmethod
    def first(c: httpx.Client, kind: str, where=lambda record: True) -> dict | None:
        """The record of `kind` of lowest id that `where` takes: not the first to arrive, which
        depends on how the robot's workers raced."""
        records: list[dict] = []
        params: dict[str, str | int] = {"kind": kind, "limit": 500}
        while True:
            page = c.get("/interactions", params=params).json()
            records += [r for r in page["items"] if where(r)]
            if not page.get("next_cursor"):
                return min(records, key=lambda r: r["id"], default=None)
            params["cursor"] = page["next_cursor"]

    def query(self, c: httpx.Client) -> dict:
        """What a client does: retrieve with a held-out view, a grasp map of a grasp image."""
        query = self.first(c, "views", lambda r: r["meta"].get("split") == "eval")
        if query is None:
            raise DemoFailed("no held-out views were stored")
        query_sha = query["images"][0]["sha256"]
        image = c.get(f"/blobs/{query_sha}").content
        r = c.post(
            "/retrieve", params={"k": 10}, files=[("image", ("query.png", image, "image/png"))]
        )
        if r.status_code != 200:
            raise DemoFailed(f"/retrieve: {r.status_code} {r.text}")
        # the query is a stored image too: show what else the gallery holds
        neighbors = [n for n in r.json()["neighbors"] if n["sha256"] != query_sha][:9]
        grasp = self.first(c, "grasp")
        if grasp is None:
            raise DemoFailed("no grasp records were stored")
        grasp_image = c.get(f"/blobs/{grasp['images'][0]['sha256']}").content
        files = [("image", ("grasp.png", grasp_image, "image/png"))]
        gmap = c.post("/graspmap", files=files)
        overlay = c.post("/graspmap", params={"format": "png"}, files=files)
        if gmap.status_code != 200 or overlay.status_code != 200:
            raise DemoFailed(f"/graspmap: {gmap.status_code} {gmap.text[:300]}")
        thumbs = {n["sha256"]: c.get(f"/blobs/{n['sha256']}").content for n in neighbors}
        return {
            "query": query,
            "query_image": image,
            "neighbors": neighbors,
            "thumbs": thumbs,
            "grasp": grasp,
            "graspmap": {k: v for k, v in gmap.json().items() if k != "probabilities"},
            "overlay": overlay.content,
        }

    def act_on_map(self) -> dict:
        """The robot grasps each held-out object once with the served map's best grasp (no
        exploration) and once with the random sampler, on the same episodes (cli/grasping.py)."""
        ours = heldout_success("greedy", self.eval_objects, self.workers, self.url, self.key)
        random = heldout_success("random", self.eval_objects, self.workers)
        return compare(ours, random)

    def stop(self) -> None:
        if self.service is not None:
            self.service.stop(grace=30)


def run_demo(
    data_dir: Path,
    *,
    keep_serving: bool = False,
    port: int = 8000,
    grpc_port: int = 50051,
    scale: float = 1.0,
    train: dict | None = None,
) -> int:
    demo = Demo(Path(data_dir).resolve(), port=port, grpc_port=grpc_port, train=train or {})
    for name in ("grasps", "pushes", "pokes", "views", "eval_objects"):
        setattr(demo, name, max(2, int(getattr(demo, name) * scale)))
    if scale < 1:  # a small demo renders a few objects from a few viewpoints
        demo.transfer_objects, demo.transfer_views = 6, 4
    started = time.perf_counter()
    ok = False
    try:
        with demo.step("render the transfer set"):
            transfer = demo.transfer_set()
        with demo.step("start the service"):
            demo.start_service(transfer)
        with demo.step("robot: collect and send"):
            stats = demo.collect()
            console.print(f"stored: {stats['counts']}")
        with demo.client() as c:
            with demo.step("train (cpu preset, the demo's budget) and evaluate"):
                job, model = demo.train_model(c)
            with demo.step("promote, export check, index"):
                demo.promote(c, model["id"])
            with demo.step("retrieve and graspmap as a client"):
                result = demo.query(c)
            with demo.step("grasp held-out objects with the map's best and at random"):
                result["acted"] = demo.act_on_map()
            events = c.get(f"/jobs/{job['id']}/events", timeout=60).text
        with demo.step("report"):
            report = write_report(
                demo.data_dir / "report.html",
                stats,
                job,
                model,
                result,
                events,
                demo.timings,
                verdicts=[
                    *verdict_lines(model["metrics"]),
                    *transfer_lines(model["metrics"]),
                    verdict_line(result["acted"]),
                ],
                grasp=grasp_line(model["metrics"]),
            )
        print_results(model, result, demo.timings, time.perf_counter() - started, report)
        ok = True
    except DemoFailed as e:
        console.print(f"[red bold]demo failed:[/] {e}")
    except Exception as e:  # the demo reports any failure and exits non-zero
        console.print_exception()
        console.print(f"[red bold]demo failed:[/] {type(e).__name__}: {e}")
    if keep_serving and ok:
        console.print(
            f"\nserving at {demo.url} (dashboard at {demo.url}/), admin key: [bold]{demo.key}[/]; "
            "Ctrl-C stops"
        )
        assert demo.service is not None and demo.service.proc is not None  # it served the demo
        try:
            demo.service.proc.wait()
        except KeyboardInterrupt:
            pass
    demo.stop()
    return 0 if ok else 1


# --- output ---------------------------------------------------------------------------------------


def verdict_lines(metrics: dict) -> list[str]:
    """The comparisons in words: the headline figures against every baseline, whichever way they
    go, then every other figure that loses; a figure that could not be computed says so and why."""
    lines = []
    metrics = marked(metrics)  # as the API answers it: a stored comparison may predate the marking
    for name, c in metrics.get("comparisons", {}).items():
        label = dict(METHODS).get(name, name)
        for level, metric, d in said(c):
            if d["verdict"] == NOT_COMPUTED:
                lines.append(f"ours vs {label} on {level} {metric}: NOT COMPUTED: {d['why']}")
                continue
            word = {
                "beats": "BEATS",
                "loses": "LOSES TO",
                "inside the noise": "is NOT distinguishable from",
            }[d["verdict"]]
            lines.append(f"ours {word} {label} on {level} {metric}: {figure_text(d)} (paired, 95%)")
    return lines


TRANSFER_PROTOCOLS = {
    "as_rendered": "as rendered",
    "far_viewpoints": "from viewpoints far apart",
    "colour_shift_varied": "under a colour shift, varied floors",
    "colour_shift_plain": "under a colour shift, a plain floor",
}


def transfer_lines(metrics: dict) -> list[str]:
    """Ours against the random-init root on the transfer set (objects from outside the world), one
    line a protocol, a loss or a draw said as plainly as a win; or why there is no such figure."""
    t = metrics.get("transfer") or {}
    if not t.get("available"):
        return [
            "no transfer figure: "
            f"{t.get('reason') or 'the model was not measured on a transfer set'}"
        ]
    lines = []
    for protocol, words in TRANSFER_PROTOCOLS.items():
        d = (
            ((t.get("comparisons") or {}).get("random_init") or {})
            .get(protocol, {})
            .get("recall@1")
        )
        if d is None:
            continue
        word = {
            "beats": "BEATS",
            "loses": "LOSES TO",
            "inside the noise": "is NOT distinguishable from",
        }[d["verdict"]]
        lines.append(
            f"ours {word} random-init root on {t['objects']} household objects from outside the "
            f"world, {words}: instance R@1 {figure_text(d)} (paired over objects, 95%)"
        )
    return lines


def grasp_line(metrics: dict) -> str | None:
    h = metrics.get("validation_heads", {})
    if h.get("grasp_balanced_accuracy") is None:
        return None
    word = "above" if h["grasp_balanced_accuracy"] > 0.5 else "NOT above"
    return (
        f"grasp head on validation objects ({h['grasp_n']} grasps, "
        f"{h['grasp_success_rate']:.0%} succeeded): balanced accuracy "
        f"{h['grasp_balanced_accuracy']:.3f} ({word} 0.5, the majority class), AUC "
        f"{h['grasp_auc']:.3f}, accuracy {h['grasp_accuracy']:.3f} vs majority "
        f"{h['grasp_majority_baseline']:.3f}"
    )


def print_model(out: Console, model: dict, heads: bool = False) -> None:
    """A model's figures for a person (the demo's results, `curiosity models show`): the table of
    ours and the baselines on the held-out objects, its provenance, the verdicts in words, the grasp
    head's figures (with `heads`, every head's), and the export's verification."""
    metrics = model.get("metrics") or {}
    ours = metrics.get("ours")
    if ours:
        title = (
            f"held-out objects: {ours.get('n_objects')} objects, {ours.get('n_queries')} queries "
            "(every view); 95% intervals resample objects"
        )
        table = Table(title=title)
        for col in ("method", *(f[2] for f in FIGURES), "probe acc"):
            table.add_column(col, justify="right", no_wrap=True)
        for key, label in METHODS:
            m = metrics.get(key)
            if m:
                table.add_row(
                    label,
                    *(with_interval(m, lv, mt) for lv, mt, _ in FIGURES),
                    sig(m.get("linear_probe_accuracy")),
                )
        out.print(table)
    else:
        out.print(
            "no evaluation on held-out objects (trained with evaluation off, or with no held-out "
            "views: records of meta split=eval)",
            soft_wrap=True,
            highlight=False,
        )
    for line in provenance_lines(model):
        out.print(
            line,
            style="bold red" if line.startswith("NOT") else None,
            soft_wrap=True,
            highlight=False,
        )
    for line in verdict_lines(metrics):
        out.print(line, soft_wrap=True)
    if heads and metrics.get("validation_heads"):
        figures = Table(title="heads on validation objects", show_header=False)
        for key, value in metrics["validation_heads"].items():
            text, why = head_figure(key, value)
            figures.add_row(
                NAMES.get(key, key.replace("_", " ")),
                text + (f" ({why})" if text == MISSING and why else ""),
            )
        out.print(figures)
    elif (grasp := grasp_line(metrics)) is not None:
        out.print(grasp, soft_wrap=True)
    v = model.get("verification") or {}
    if not v:
        out.print("export: no verification figures", highlight=False)
        return
    turned = v.get(
        "grasp_turned_bins_vs_patches_mean"
    )  # a turned head: bin 0 exact, the rest read between cells
    out.print(
        f"export verified: embed ORT vs torch {v.get('embed_ort_vs_torch', 0):.1e}, grasp ORT vs "
        f"torch {v.get('grasp_ort_vs_torch', 0):.1e}, dense map vs patches "
        f"{v.get('grasp_dense_vs_patches', 0):.1e}"
        + ("" if turned is None else f" (bin 0; other bins, read between cells: mean {turned:.3f})")
    )


def print_results(model: dict, result: dict, timings, total: float, report: Path) -> None:
    print_model(console, model)
    acted = result["acted"]
    grasps = Table(
        title=f"grasping {acted['n_objects']} held-out objects once each (the same episodes); "
        "95% intervals resample objects"
    )
    for col in ("grasp chosen by", "success", "95% interval"):
        grasps.add_column(col, justify="right")
    grasps.add_row(
        "the map's best (greedy)",
        f"{acted['success']:.3f}",
        "[{:.3f}, {:.3f}]".format(*acted["success_ci"]),
    )
    grasps.add_row(
        "random (the sampler)",
        f"{acted['random_success']:.3f}",
        "[{:.3f}, {:.3f}]".format(*acted["random_ci"]),
    )
    console.print(grasps)
    console.print(verdict_line(acted), soft_wrap=True, highlight=False)
    best = result["graspmap"]["best"]
    console.print(
        "graspmap best grasp: "
        f"u={best['u']:.0f} v={best['v']:.0f} theta={best['theta_deg']:.0f} p={best['p']:.2f}"
    )
    same = sum(n["object_id"] == result["query"]["object_id"] for n in result["neighbors"])
    r1 = (((model.get("metrics") or {}).get("ours") or {}).get("instance") or {}).get("recall@1")
    console.print(
        f"retrieval (the held-out view of lowest record id): {same} of the top "
        f"{len(result['neighbors'])} are the query's object"
        + (
            f"; the model's held-out R@1 is {r1:.3f} (a query's nearest image is "
            "its object that often)"
            if isinstance(r1, float)
            else ""
        ),
        soft_wrap=True,
        highlight=False,
    )
    times = Table(title=f"wall time: {total:.0f} s")
    times.add_column("step")
    times.add_column("seconds", justify="right")
    for name, seconds in timings:
        times.add_row(name, f"{seconds:.1f}")
    console.print(times)
    for line in transfer_lines(model.get("metrics") or {}):
        console.print(line, soft_wrap=True, highlight=False)
    console.print(f"report: {report}")
