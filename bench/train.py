"""Training-loop overhead: workers.train.train against a bare PyTorch loop over the same network,
batch size and in-memory data, in one run, for stage 1 (grasp) and stage 2 (all four tasks).

The bare loop is the least a hand-written loop must do: data pre-normalized as float tensors,
random indices, forward, loss, backward, step (stage 2: heads after their backward, the root
once per cycle on the mean). Ours assembles batches from uint8 arrays through the shared
preprocessing each step and does its bookkeeping (history, callbacks). Runs alternate
(ours, bare, ours, bare, ...) so load from other users of the machine hits both; the
median step counts. Last line: one JSON object.

    python bench/train.py [--preset cpu] [--steps 8] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from workers import synthetic
from workers.data import standardise, target_stats, to_tensor
from workers.network import build_model
from service.jobs.presets import make_config
from workers.train import HEADED, rmsprop, stage1_params, task_loss, train

TASKS = ["grasp", "push", "poke", "identity"]
IMAGES = {"grasp": 1, "push": 2, "poke": 1, "identity": 2}  # images per example


def bare_loop(data, cfg, stage: int, steps: int) -> list[float]:
    """perf_counter at the end of each of `steps` iterations (stage 1) or cycles (stage 2)."""
    model = build_model(cfg).train()
    stats = target_stats(data)
    B, g = cfg.batch_size, torch.Generator().manual_seed(0)
    t = {  # everything already a float tensor in memory
        "grasp": (to_tensor(data.grasp_patches), torch.from_numpy(data.grasp_bins).long(),
                  torch.from_numpy(data.grasp_success.astype(np.int64))),
        "push": (to_tensor(data.push_before), to_tensor(data.push_after),
                 torch.from_numpy(standardise(data.push_actions, stats, "push"))),
        "poke": (to_tensor(data.poke_images), torch.from_numpy(standardise(data.poke_targets, stats, "poke"))),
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
    the final checkpoint) for the same work through workers.train.train."""
    c = cfg.replace(tasks=TASKS if stage == 2 else ["grasp"], stage1_iters=steps if stage == 1 else 0,
                    stage2_cycles=steps if stage == 2 else 0)
    data_s, ends = [], []

    def progress(info):
        ends.append(time.perf_counter())
        data_s.append(info["data_s"])

    t0 = time.perf_counter()
    train(data, c, on_progress=progress)
    total = time.perf_counter() - t0
    return ends, sum(data_s[1:]) / (ends[-1] - ends[0]), total


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    cfg = make_config(a.preset)
    torch.set_num_threads(cfg.threads or torch.get_num_threads())
    data = synthetic.make_training_data(synthetic.make_objects(24, np.random.default_rng(0)), 256,
                                        cfg.input_size, seed=0)
    B = cfg.batch_size
    per_step = {1: B, 2: B * sum(IMAGES.values())}
    rows, out = [], {"preset": a.preset, "batch_size": B, "threads": torch.get_num_threads(), "steps": a.steps}
    for stage in (1, 2):
        our_loop(data, cfg, stage, 2)  # warm-up (allocator, kernels)
        bare_loop(data, cfg, stage, 2)
        ours, bare, waits, totals = [], [], [], []
        for _ in range(a.repeats):  # per-step times (step 2 on) of alternating runs, timed the same way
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
        out[f"stage{stage}"] = {"ours_img_s": round(ips_o, 1), "bare_img_s": round(ips_b, 1),
                                "overhead": round(ips_b / ips_o - 1, 4), "data_wait_share": round(wait, 4),
                                "ours_best_img_s": round(n / min(ours), 1), "bare_best_img_s": round(n / min(bare), 1),
                                "ours_step_s": [round(x, 3) for x in ours], "bare_step_s": [round(x, 3) for x in bare],
                                "ours_call_s_incl_setup": [round(x, 3) for x in totals]}
    print(f"{'stage':>5} {'ours img/s':>11} {'bare img/s':>11} {'overhead':>9} {'data wait':>10}")
    for stage, o, b, ov, w in rows:
        print(f"{stage:>5} {o:>11.1f} {b:>11.1f} {ov:>8.1%} {w:>10.1%}")
    out["overhead_max"] = round(max(r[3] for r in rows), 4)
    out["data_wait_share_max"] = round(max(r[4] for r in rows), 4)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
