"""Benchmark: simulated-robot interactions per minute per core, for each kind.

Three figures per kind, in one run:
- sim: the simulation alone (episode, rendering, PNG encoding) in this process, nothing sent,
  per wall-clock minute; sim_cpu: the same per minute of this process's CPU time, which stays
  meaningful when other work shares the cores;
- rest / grpc: `run_robot` end to end (collect, spool, send, acked) with one simulation process,
  against a live `curiosity serve` (started here in a temporary directory unless --server is given);
- sim_wN: the simulation alone with N worker processes (total rate / N = per core): how it scales.

A "views" interaction is one episode (grasp, lift, turn, 5 views). The server shares the machine's
cores with the robot in the rest/grpc columns, as it does in `curiosity demo`.
Prints a table and, as its last line, one JSON object with every figure.

With `--policies`: seconds per grasp attempt with each grasp policy (curiosity.robot.policy) next
to the random sampler's, in one process, on the same episodes: a map policy's attempt is the
random one's plus a segmentation render, one /graspmap call (REST, or gRPC with --grpc) and the
choice. The served model is one this run trains (random grasps, a short grasp-only job of the
preset, `--grasp-angles` to change its head), unless --server is given (its promoted model).

    python bench/robot.py [--n 40] [--workers 2] [--server URL --key KEY [--grpc HOST:PORT]]
    python bench/robot.py --policies [--n 20] [--grasp-angles bins|turned] [--over-grpc]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from curiosity.robot.records import KINDS  # noqa: E402


def sim_rate(kind: str, n: int, workers: int, seed: int) -> tuple[float, float]:
    """(per wall-clock minute per worker, per CPU minute of this process: only
    meaningful in-process)."""
    from curiosity.robot.sim.collector import Collector, SimConfig, Task

    with Collector(SimConfig(seed=seed), workers) as c:
        warm = list(
            c.run([Task(kind, 10_000 + i) for i in range(workers)])
        )  # process start, imports
        assert warm
        t, cpu = time.perf_counter(), time.process_time()
        got = sum(1 for _ in c.run([Task(kind, i) for i in range(n)]))
        dt, dcpu = time.perf_counter() - t, time.process_time() - cpu
    return 60.0 * got / dt / workers, 60.0 * got / dcpu


def send_rate(kind: str, n: int, server: str, key: str, grpc: str | None, seed: int) -> float:
    from curiosity.robot.cli import run_robot

    counts = {"grasps": 0, "pushes": 0, "pokes": 0, "views": 0}
    counts[{"grasp": "grasps", "push": "pushes", "poke": "pokes", "views": "views"}[kind]] = n
    with tempfile.TemporaryDirectory() as spool:
        s = run_robot(
            server,
            key,
            grpc=grpc,
            seed=seed,
            workers=1,
            spool_dir=spool,
            progress=False,
            robot_id=f"bench-{os.getpid()}-{seed}",
            **counts,
        )
    return 60.0 * s.delivered[kind] / s.seconds


def train_and_serve(url: str, key: str, grasps: int, seed: int, train: dict) -> dict:
    """A model to ask: `grasps` random grasps sent, a grasp-only training job, promoted; its row."""
    import httpx

    from curiosity.cli.polling import wait_job, wait_until
    from curiosity.robot.cli import run_robot

    with tempfile.TemporaryDirectory() as spool:
        run_robot(
            url,
            key,
            grasps=grasps,
            seed=seed,
            spool_dir=spool,
            progress=False,
            robot_id=f"bench-{seed}",
        )
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {key}"}, timeout=120) as c:
        r = c.post(
            "/jobs/train",
            json={"tasks": ["grasp"], "evaluate": False, "name": "bench-robot-policies", **train},
        )
        r.raise_for_status()
        job = wait_job(c, r.json()["job_id"], interval=1.0)
        if job["status"] != "succeeded":
            raise SystemExit(f"training job {job['id']} {job['status']}: {job['error']}")
        answer = c.post(f"/models/{job['model_id']}/promote").json()
        if answer["index_job_id"]:
            wait_job(c, answer["index_job_id"], interval=0.5)
        wait_until(
            lambda: c.get("/readyz").json()["checks"],
            lambda ch: ch.get("model") == f"serving model {job['model_id']}",
            timeout=120,
            interval=0.3,
        )
        return c.get(f"/models/{job['model_id']}").json()


def policy_times(n: int, url: str, key: str, grpc: str | None, seed: int) -> dict:
    """Per policy: seconds per grasp attempt (mean over n, after one warm-up) and
    seconds of it in /graspmap."""
    from curiosity.robot.policy import POLICIES
    from curiosity.robot.sim.collector import Asking, SimConfig, Task, collect
    from curiosity.robot.sim.world import World

    world, out = World(), {}
    try:
        for policy in POLICIES:
            maps, asked = None, [0.0]
            if policy != "random":
                ask = Asking(None if grpc else url, key, grpc).connect()

                def maps(image: bytes, ask=ask, asked=asked) -> dict:
                    t = time.perf_counter()
                    try:
                        return ask(image)
                    finally:
                        asked[0] += time.perf_counter() - t

            cfg = SimConfig(seed=seed, robot_id="bench-policies", policy=policy)
            collect(
                world, cfg, Task("grasp", 10_000), maps
            )  # warm-up: the first render, the server's first map
            asked[0] = 0.0
            t = time.perf_counter()
            successes = sum(
                collect(world, cfg, Task("grasp", i), maps).body.success for i in range(n)
            )
            out[policy] = {
                "attempt_s": (time.perf_counter() - t) / n,
                "ask_s": asked[0] / n,
                "success": successes / n,
            }
            if maps is not None:
                ask.close()
    finally:
        world.close()
    return out


def policies_main(args) -> None:
    srv, model = None, None
    if args.server is None:
        from curiosity.cli.local import LocalService

        args.key = "bench-admin-key"
        srv = LocalService(
            Path(tempfile.mkdtemp(prefix="bench-robot-policies-")), admin_key=args.key
        ).start(ready="/readyz")
        args.server, grpc = srv.url, (srv.grpc_target if args.over_grpc else None)
    else:
        grpc = args.grpc or None
    try:
        if srv is not None:
            train = {"stage1_iters": 30, "stage2_cycles": 0, "batch_size": 8}
            if args.grasp_angles:
                train |= {
                    "grasp_angles": args.grasp_angles,
                    "grasp_symmetric": args.grasp_angles == "turned",
                }
            model = train_and_serve(args.server, args.key, 24, args.seed, train)
        times = policy_times(args.n, args.server, args.key, grpc, args.seed + 1)
    finally:
        if srv is not None:
            srv.stop()
    base = times["random"]["attempt_s"]
    head = (model or {}).get("config", {})
    print(
        f"seconds per grasp attempt (n={args.n} each, the same episodes; {os.cpu_count()} cores; "
        f"/graspmap over {'gRPC' if grpc else 'REST'}; served head: {head.get('grasp_angles', '?')}"
        f"{', asked four ways' if head.get('grasp_symmetric') else ''})"
    )
    print(f"{'policy':>8} {'s/attempt':>10} {'x random':>9} {'in map':>8} {'success':>8}")
    for policy, row in times.items():
        print(
            f"{policy:>8} {row['attempt_s']:10.3f} {row['attempt_s'] / base:9.2f} "
            f"{row['ask_s']:8.3f} {row['success']:8.2f}"
        )
    print(
        json.dumps(
            {
                "per_attempt_s": {p: round(r["attempt_s"], 4) for p, r in times.items()},
                "ratio_vs_random": {p: round(r["attempt_s"] / base, 3) for p, r in times.items()},
                "graspmap_s": {p: round(r["ask_s"], 4) for p, r in times.items()},
                "transport": "grpc" if grpc else "rest",
                "n": args.n,
                "cpu_count": os.cpu_count(),
                "grasp_angles": head.get("grasp_angles"),
                "grasp_symmetric": head.get("grasp_symmetric"),
            }
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=40, help="interactions per kind and column")
    ap.add_argument(
        "--workers",
        type=int,
        default=2,
        help="also measure the simulation with this many processes",
    )
    ap.add_argument("--server")
    ap.add_argument("--key")
    ap.add_argument("--grpc")
    ap.add_argument("--seed", type=int, default=int(time.time()) % 100_000)
    ap.add_argument(
        "--policies",
        action="store_true",
        help="seconds per grasp attempt per policy, against random's",
    )
    ap.add_argument(
        "--over-grpc",
        action="store_true",
        help="with --policies and no --server: ask GraspMap over gRPC",
    )
    ap.add_argument(
        "--grasp-angles",
        choices=["bins", "turned"],
        help="with --policies: the served head (default: the preset's)",
    )
    args = ap.parse_args()
    if args.policies:
        return policies_main(args)

    srv = None
    if args.server is None:
        from curiosity.cli.local import LocalService

        key = "bench-admin-key"
        srv = LocalService(Path(tempfile.mkdtemp(prefix="bench-robot-")), admin_key=key).start()
        args.server, args.key, args.grpc = srv.url, key, srv.grpc_target
    try:
        rows = {}
        for kind in KINDS:
            wall, cpu = sim_rate(kind, args.n, 1, args.seed)
            row = {"sim": wall, "sim_cpu": cpu}
            row["rest"] = send_rate(kind, args.n, args.server, args.key, None, args.seed + 1)
            if args.grpc:
                row["grpc"] = send_rate(
                    kind, args.n, args.server, args.key, args.grpc, args.seed + 2
                )
            if args.workers > 1:
                row[f"sim_w{args.workers}"] = sim_rate(kind, args.n, args.workers, args.seed + 3)[0]
            rows[kind] = row
    finally:
        if srv is not None:
            srv.stop()

    cols = list(next(iter(rows.values())))
    print(f"interactions per minute per core (n={args.n} per cell, {os.cpu_count()} cores)")
    print(f"{'kind':>6} " + " ".join(f"{c:>9}" for c in cols))
    for kind, row in rows.items():
        print(f"{kind:>6} " + " ".join(f"{row[c]:9.0f}" for c in cols))
    print(
        json.dumps(
            {
                "per_minute_per_core": {
                    k: {c: round(v, 1) for c, v in r.items()} for k, r in rows.items()
                },
                "n": args.n,
                "workers": args.workers,
                "cpu_count": os.cpu_count(),
            }
        )
    )


if __name__ == "__main__":
    main()
