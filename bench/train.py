"""Training-loop overhead: curiosity.workers.train.train against a bare PyTorch loop over the same
network, batch size and in-memory data, in one run, for stage 1 (grasp) and
stage 2 (all four tasks).

The bare loop is the least a hand-written loop must do: data pre-normalized as float tensors,
random indices, forward, loss, backward, step (stage 2: heads after their backward, the root
once per cycle on the mean). Ours assembles batches from uint8 arrays through the shared
preprocessing each step and does its bookkeeping (history, callbacks). Runs alternate
(ours, bare, ours, bare, ...) so load from other users of the machine hits both; the
median step counts. Last line: one JSON object.

    python bench/train.py [--preset cpu] [--steps 8] [--repeats 3]

With --workers N (N >= 2), data-parallel scaling instead: stage 2 (all four tasks) on 1 rank and
on N ranks (processes, gloo on loopback, `--threads` each, `--batch` per rank), each from three
sources: arrays in memory, the streaming loader (workers/data/store.py: StreamingData, what a job
trains on) reading a local blob directory, and the same reading S3 (moto_server on loopback).
Per run: the median step, scaling efficiency (N-rank images/s over N times the 1-rank images/s
of the same source, measured in the same run), seconds in all_reduce per step (`comm_s`: it
includes waiting for the slower rank) and the share of step time spent waiting for batches
(`data_s`; target <= 5%). The loader's cache is off, so every image is fetched and decoded each
time it is drawn. On a machine with fewer cores than N x threads + loader processes this
measures overhead (communication, contention), not speed-up.

    python bench/train.py --workers 2 [--steps 6] [--batch 8] [--repeats 2] [--threads 1]
        [--examples 256]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from datetime import timedelta
from functools import partial
from pathlib import Path

import numpy as np
import torch

from curiosity.service.jobs.presets import make_config
from curiosity.workers.data import synthetic
from curiosity.workers.data.arrays import poke_target, standardise, target_stats, to_tensor
from curiosity.workers.network import build_model
from curiosity.workers.train import HEADED, rmsprop, stage1_params, task_loss, train

TASKS = ["grasp", "push", "poke", "identity"]
IMAGES = {"grasp": 1, "push": 2, "poke": 1, "identity": 2}  # images per example


def bare_loop(data, cfg, stage: int, steps: int) -> list[float]:
    """perf_counter at the end of each of `steps` iterations (stage 1) or cycles (stage 2)."""
    model = build_model(cfg).train()
    stats = target_stats(data, cfg.poke_target)
    B, g = cfg.batch_size, torch.Generator().manual_seed(0)
    t = {  # everything already a float tensor in memory
        "grasp": (
            to_tensor(data.grasp_patches),
            torch.from_numpy(data.grasp_bins).long(),
            torch.from_numpy(data.grasp_success.astype(np.int64)),
        ),
        "push": (
            to_tensor(data.push_before),
            to_tensor(data.push_after),
            torch.from_numpy(standardise(data.push_actions, stats, "push")),
        ),
        "poke": (
            to_tensor(data.poke_images),
            torch.from_numpy(
                standardise(poke_target(data.poke_targets, cfg.poke_target), stats, "poke")
            ),
        ),
        "identity": (to_tensor(data.identity_images),),
    }
    groups = data.identity_groups

    def batch(task):
        i = torch.randint(0, len(t[task][0]), (B,), generator=g)
        if task == "grasp":
            return {"x": t[task][0][i], "bin": t[task][1][i], "success": t[task][2][i]}
        if task == "push":
            return {"x": t[task][0][i], "x2": t[task][1][i], "y": t[task][2][i]}
        if task == "poke":
            return {"x": t[task][0][i], "y": t[task][1][i]}
        # identity: pairs of the same interaction (images 2k, 2k+1) and random pairs
        k = i[: B // 2] // 2 * 2
        j = torch.randint(0, len(groups), (B - B // 2,), generator=g)
        a, b = torch.cat([k, j]), torch.cat([k + 1, j.roll(1)])
        y = torch.cat([torch.ones(B // 2), -torch.ones(B - B // 2)])
        return {"x": t[task][0][a], "x2": t[task][0][b], "y": y}

    if stage == 1:
        opt = rmsprop(stage1_params(model), cfg)
        ends = []
        for _ in range(steps):
            opt.zero_grad()
            task_loss(model, "grasp", batch("grasp"), cfg).backward()
            opt.step()
            ends.append(time.perf_counter())
        return ends
    opts = {"root": rmsprop(model.root.parameters(), cfg)}
    opts.update({k: rmsprop(model.heads[k].parameters(), cfg) for k in TASKS if k in HEADED})
    ends = []
    for _ in range(steps):
        opts["root"].zero_grad()
        for task in TASKS:
            if task in opts:
                opts[task].zero_grad()
            task_loss(model, task, batch(task), cfg).backward()
            if task in opts:
                opts[task].step()
        for p in model.root.parameters():
            if p.grad is not None:
                p.grad /= len(TASKS)
        opts["root"].step()
        ends.append(time.perf_counter())
    return ends


def our_loop(data, cfg, stage: int, steps: int) -> tuple[list[float], float, float]:
    """(step end times, share of loop time assembling batches, whole call in seconds incl. setup and
    the final checkpoint) for the same work through curiosity.workers.train.train."""
    c = cfg.replace(
        tasks=TASKS if stage == 2 else ["grasp"],
        stage1_iters=steps if stage == 1 else 0,
        stage2_cycles=steps if stage == 2 else 0,
    )
    data_s, ends = [], []

    def progress(info):
        ends.append(time.perf_counter())
        data_s.append(info["data_s"])

    t0 = time.perf_counter()
    train(data, c, on_progress=progress)
    total = time.perf_counter() - t0
    return ends, sum(data_s[1:]) / (ends[-1] - ends[0]), total


# --------------------------------------------------------------- --workers N: data-parallel scaling

# steps left out of each run's figures: the loader's start, the first all_reduces' connections
SKIP = 2


def stored_images(data, px: int, rng: np.random.Generator) -> tuple[dict, dict[str, bytes]]:
    """The examples as a job's stored records would hold them: every image a PNG of `px` px with
    sensor noise (robot-like: PNG of noise costs what a camera image costs to decode), grasps at
    the image centre; (a StreamingData index, {sha256: png})."""
    import cv2

    from curiosity.service.storage.blobs import sha256_hex

    blobs: dict[str, bytes] = {}

    def keys(images) -> np.ndarray:
        out = []
        for img in images:
            big = cv2.resize(img, (px, px), interpolation=cv2.INTER_LINEAR).astype(np.float32)
            big = np.clip(big + rng.normal(0, 4, big.shape), 0, 255).astype(np.uint8)
            png = cv2.imencode(".png", cv2.cvtColor(big, cv2.COLOR_RGB2BGR))[1].tobytes()
            sha = sha256_hex(png)
            blobs[sha] = png
            out.append(sha.encode())
        return np.array(out, "S64")

    index = {}
    for name in ("grasp_patches", "push_before", "push_after", "poke_images", "identity_images"):
        index[name] = keys(getattr(data, name))
        index[f"{name}_seq"] = np.arange(len(index[name]), dtype=np.int64)
    index["grasp_at"] = np.full((len(index["grasp_patches"]), 2), px / 2, np.float32)
    for name in ("grasp_bins", "grasp_success", "push_actions", "poke_targets", "identity_groups"):
        index[name] = getattr(data, name)
    index["push_actions"] = index["push_actions"].astype(np.float32)
    index["poke_targets"] = index["poke_targets"].astype(np.float32)
    return index, blobs


def _rank(
    rank: int, world: int, port: int, cfg_dict: dict, source, loader_workers: int, threads: int, out
) -> None:
    """One rank of a run, a process of its own: (rank, per-step [end time,
    data_s, comm_s]) on `out`."""
    import torch.distributed as dist

    from curiosity.service.jobs.presets import TrainConfig
    from curiosity.workers.data.store import StreamingData

    torch.set_num_threads(threads)
    cfg = TrainConfig.from_dict(cfg_dict)
    if world > 1:
        store = dist.TCPStore("127.0.0.1", port, world, rank == 0, timeout=timedelta(seconds=120))
        dist.init_process_group("gloo", store=store, rank=rank, world_size=world)
    if isinstance(source, tuple):  # (blob store factory, index): streamed, cache off
        data = StreamingData(cfg, source[0], source[1], cache_bytes=0)
    else:
        data = source
    steps = []
    try:
        train(
            data,
            cfg,
            rank=rank,
            loader_workers=loader_workers,
            on_progress=lambda i: steps.append((time.perf_counter(), i["data_s"], i["comm_s"])),
        )
    finally:
        if world > 1:
            dist.destroy_process_group()
    out.put((rank, steps))


def run_ranks(world: int, cfg, source, loader_workers: int, threads: int) -> list[list[tuple]]:
    """One training run on `world` rank processes; each rank's per-step (end, data_s, comm_s)."""
    from curiosity.cli.local import free_port

    ctx = torch.multiprocessing.get_context("fork")  # the data and index go by fork, not by pickle
    out, port = ctx.Queue(), free_port()
    procs = [
        ctx.Process(
            target=_rank,
            args=(
                r,
                world,
                port,
                cfg.replace(workers=world).to_dict(),
                source,
                loader_workers,
                threads,
                out,
            ),
        )
        for r in range(world)
    ]
    for p in procs:
        p.start()
    got = dict(out.get(timeout=1800) for _ in procs)
    for p in procs:
        p.join(60)
    if any(p.exitcode != 0 for p in procs):
        raise RuntimeError(f"a rank failed: exit codes {[p.exitcode for p in procs]}")
    return [got[r] for r in range(world)]


def figures(ranks: list[list[tuple]]) -> dict:
    """Median step (s), comm_s per step (median over steps, the slowest rank's) and the share of
    step time spent waiting for batches (the worst rank's), over steps SKIP+1 on."""
    step, comm, wait = [], [], []
    for steps in ranks:
        ends = np.array([s[0] for s in steps])
        d = np.diff(ends)[SKIP - 1 :]  # step k's duration: end k - end k-1, from step SKIP+1 on
        data_s = np.array([s[1] for s in steps])[SKIP:]
        step.append(float(np.median(d)))
        comm.append(float(np.median([s[2] for s in steps][SKIP:])))
        wait.append(float(data_s.sum() / d.sum()))
    return {"step_s": max(step), "comm_s": max(comm), "data_wait_share": max(wait)}


def start_s3(blobs: dict[str, bytes]):
    """moto_server on a free loopback port (curiosity.cli.local.start_s3_server, as the tests start
    it), a bucket holding the blobs; (process, bucket, endpoint)."""
    from curiosity.cli.local import start_s3_server
    from curiosity.service.storage.blobs import S3BlobStore

    proc, url = start_s3_server()
    os.environ.update(
        {
            "AWS_ACCESS_KEY_ID": "bench",
            "AWS_SECRET_ACCESS_KEY": "bench",
            "AWS_DEFAULT_REGION": "us-east-1",
        }
    )
    store = S3BlobStore("bench", "blobs", endpoint_url=url)
    store.client.create_bucket(Bucket="bench")
    store.put_many(blobs)
    return proc, "bench", url


def scaling(a) -> None:
    from curiosity.service.storage.blobs import LocalBlobStore, S3BlobStore

    N = a.workers
    cfg = make_config(a.preset).replace(
        tasks=TASKS,
        stage1_iters=0,
        stage2_cycles=a.steps + SKIP,
        batch_size=a.batch,
        checkpoint_every=10**6,
        threads=a.threads,
    )
    rng = np.random.default_rng(0)
    data = synthetic.make_training_data(
        synthetic.make_objects(24, rng), a.examples, cfg.input_size, seed=0
    )
    index, blobs = stored_images(data, a.stored_px, rng)
    tmp = Path(tempfile.mkdtemp(prefix="bench-train-"))
    LocalBlobStore(tmp / "blobs", fsync=False).put_many(blobs)
    s3, bucket, endpoint = start_s3(blobs)
    sources = {
        "memory": (data, 0),
        "local": ((partial(LocalBlobStore, tmp / "blobs", fsync=False), index), a.loader_workers),
        "s3": (
            (partial(S3BlobStore, bucket, "blobs", endpoint_url=endpoint), index),
            a.loader_workers,
        ),
    }
    load = [round(x, 2) for x in os.getloadavg()]
    runs: dict[tuple[str, int], list[dict]] = {}
    t0 = time.perf_counter()
    try:
        # 1 rank and N ranks in turn, the order reversed every other repeat, so that load from other
        # users of the machine (and the first run's cold start) hits both alike
        order = [(name, world) for name in sources for world in (1, N)]
        for k in range(a.repeats):
            for name, world in order if k % 2 == 0 else order[::-1]:
                source, lw = sources[name]
                runs.setdefault((name, world), []).append(
                    figures(run_ranks(world, cfg, source, lw, a.threads))
                )
    finally:
        s3.terminate()
        s3.wait()
        shutil.rmtree(tmp, ignore_errors=True)
    per_step = a.batch * sum(IMAGES.values())  # images a rank's stage-2 cycle takes
    out = {
        "workers": N,
        "preset": a.preset,
        "batch_per_rank": a.batch,
        "threads_per_rank": a.threads,
        "loader_workers": a.loader_workers,
        "steps": a.steps,
        "repeats": a.repeats,
        "examples": a.examples,
        "stored_px": a.stored_px,
        "cores": os.cpu_count(),
        "loadavg_before": load,
        "runs_wall_s": round(time.perf_counter() - t0, 1),
        "sources": {},
    }
    print(
        f"stage 2 (all four tasks), {a.preset} preset, batch {a.batch} per rank, "
        f"{a.threads} thread(s) a rank, {a.loader_workers} loader process(es) a streamed rank, "
        f"cache off; {os.cpu_count()} cores, load average {load[0]} at the start"
    )
    print(
        f"{'source':>7} {'ranks':>5} {'step s':>7} {'img/s':>7} {'efficiency':>10} "
        f"{'comm s/step':>11} {'data wait':>9}"
    )
    for name in sources:
        med = {
            w: {k: float(np.median([r[k] for r in runs[(name, w)]])) for k in runs[(name, w)][0]}
            for w in (1, N)
        }
        ips = {w: w * per_step / med[w]["step_s"] for w in (1, N)}
        eff = ips[N] / (N * ips[1])
        out["sources"][name] = {
            "efficiency": round(eff, 3),
            **{
                f"ranks{w}": {
                    "step_s": round(med[w]["step_s"], 3),
                    "img_s": round(ips[w], 1),
                    "comm_s_per_step": round(med[w]["comm_s"], 4),
                    "data_wait_share": round(med[w]["data_wait_share"], 4),
                }
                for w in (1, N)
            },
        }
        for w in (1, N):
            print(
                f"{name:>7} {w:>5} {med[w]['step_s']:>7.2f} {ips[w]:>7.1f} "
                f"{'' if w == 1 else f'{eff:.0%}':>10} {med[w]['comm_s']:>11.3f} "
                f"{med[w]['data_wait_share']:>9.1%}"
            )
    wait_max = max(
        v[f"ranks{w}"]["data_wait_share"] for v in out["sources"].values() for w in (1, N)
    )
    out["data_wait_share_max"] = wait_max
    out["data_wait_target_met"] = wait_max <= 0.05
    if os.cpu_count() < N * (a.threads + a.loader_workers):
        print(
            f"note: {N} ranks x ({a.threads} thread(s) + {a.loader_workers} loader process(es)) on "
            f"{os.cpu_count()} cores: the ranks share the cores, so this measures data-parallel "
            "overhead (communication, contention), not speed-up"
        )
        out["measures"] = "overhead (fewer cores than the ranks use)"
    else:
        out["measures"] = "speed-up"
    print(
        f"data wait share, worst run: {wait_max:.1%} (target <= 5%: "
        f"{'met' if wait_max <= 0.05 else 'NOT met'})"
    )
    print(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="cpu")
    ap.add_argument(
        "--steps",
        type=int,
        default=None,
        help="measured steps a run (default: 8; 6 with --workers)",
    )
    ap.add_argument("--repeats", type=int, default=None, help="default: 3 (2 with --workers)")
    ap.add_argument(
        "--workers", type=int, default=1, help=">= 2: data-parallel scaling against 1 rank"
    )
    ap.add_argument("--batch", type=int, default=8, help="--workers: batch per rank")
    ap.add_argument("--threads", type=int, default=1, help="--workers: torch threads per rank")
    ap.add_argument(
        "--loader-workers",
        type=int,
        default=1,
        help="--workers: loader processes per streamed rank",
    )
    ap.add_argument("--examples", type=int, default=256, help="--workers: examples per task")
    ap.add_argument("--stored-px", type=int, default=224, help="--workers: side of the stored PNGs")
    a = ap.parse_args()
    if a.workers > 1:
        a.repeats, a.steps = a.repeats or 2, a.steps or 6
        return scaling(a)
    a.repeats, a.steps = a.repeats or 3, a.steps or 8
    cfg = make_config(a.preset)
    torch.set_num_threads(cfg.threads or torch.get_num_threads())
    data = synthetic.make_training_data(
        synthetic.make_objects(24, np.random.default_rng(0)), 256, cfg.input_size, seed=0
    )
    B = cfg.batch_size
    per_step = {1: B, 2: B * sum(IMAGES.values())}
    rows, out = (
        [],
        {"preset": a.preset, "batch_size": B, "threads": torch.get_num_threads(), "steps": a.steps},
    )
    for stage in (1, 2):
        our_loop(data, cfg, stage, 2)  # warm-up (allocator, kernels)
        bare_loop(data, cfg, stage, 2)
        ours, bare, waits, totals = [], [], [], []
        for _ in range(
            a.repeats
        ):  # per-step times (step 2 on) of alternating runs, timed the same way
            e, w, total = our_loop(data, cfg, stage, a.steps)
            ours += np.diff(e).tolist()
            waits.append(w)
            totals.append(total)
            bare += np.diff(bare_loop(data, cfg, stage, a.steps)).tolist()
        n = per_step[stage]
        # the median step is robust to the bursts of load other users put on a shared machine
        ips_o, ips_b = n / float(np.median(ours)), n / float(np.median(bare))
        wait = float(np.median(waits))
        rows.append((stage, ips_o, ips_b, ips_b / ips_o - 1, wait))
        out[f"stage{stage}"] = {
            "ours_img_s": round(ips_o, 1),
            "bare_img_s": round(ips_b, 1),
            "overhead": round(ips_b / ips_o - 1, 4),
            "data_wait_share": round(wait, 4),
            "ours_best_img_s": round(n / min(ours), 1),
            "bare_best_img_s": round(n / min(bare), 1),
            "ours_step_s": [round(x, 3) for x in ours],
            "bare_step_s": [round(x, 3) for x in bare],
            "ours_call_s_incl_setup": [round(x, 3) for x in totals],
        }
    print(f"{'stage':>5} {'ours img/s':>11} {'bare img/s':>11} {'overhead':>9} {'data wait':>10}")
    for stage, o, b, ov, w in rows:
        print(f"{stage:>5} {o:>11.1f} {b:>11.1f} {ov:>8.1%} {w:>10.1%}")
    out["overhead_max"] = round(max(r[3] for r in rows), 4)
    out["data_wait_share_max"] = round(max(r[4] for r in rows), 4)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
