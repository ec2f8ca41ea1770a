"""Measure a preset end to end on the synthetic world: wall time to train and its evaluation
numbers against the random-init and colour-histogram baselines. Last line: one JSON object.

    python bench/cpu_preset.py [--preset cpu] [--override key=value ...]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from curiosity.service.jobs.presets import make_config
from curiosity.workers import evaluate
from curiosity.workers.data import synthetic
from curiosity.workers.train import train


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--override", nargs="*", default=[], help="key=value (JSON values)")
    ap.add_argument("--n", type=int, default=600, help="examples per task")
    ap.add_argument("--save", help="write the final checkpoint here")
    ap.add_argument("--train-objects", type=int, default=36)
    ap.add_argument("--eval-objects", type=int, default=24)
    a = ap.parse_args()
    cfg = make_config(
        a.preset, **{k: json.loads(v) for k, v in (o.split("=", 1) for o in a.override)}
    )
    rng = np.random.default_rng(0)
    objects = synthetic.make_objects(a.train_objects + a.eval_objects, rng)
    train_objs, eval_objs = (
        objects[: a.train_objects],
        objects[a.train_objects :],
    )  # eval: never trained on
    t0 = time.time()
    data = synthetic.make_training_data(train_objs, a.n, cfg.input_size, seed=0)
    ev = synthetic.make_eval_data(eval_objs, 4, cfg.input_size, seed=1, tasks_n=200)
    t_data = time.time() - t0
    t0, c0 = time.time(), time.process_time()
    res = train(data, cfg)
    t_train, cpu_train = (
        time.time() - t0,
        time.process_time() - c0,
    )  # cpu: robust to other users' load
    if a.save:
        with open(a.save, "wb") as f:
            f.write(res.checkpoint)
    t0 = time.time()
    ours = evaluate.evaluate_model(res.model, ev, res.stats)
    base = evaluate.evaluate_baselines(cfg, ev)
    t_eval = time.time() - t0
    rows = [
        ("ours", ours),
        ("random_init", base["random_init"]),
        ("colour_histogram", base["colour_histogram"]),
    ]
    print(f"{'model':18} inst@1 inst@5 inst@10 cat@1 cat@5 probe")
    for name, r in rows:
        i, c = r["instance"], r["category"]
        print(
            f"{name:18} {i['recall@1']:.3f} {i['recall@5']:.3f} {i['recall@10']:.3f}  "
            f"{c['recall@1']:.3f} {c['recall@5']:.3f} {r['linear_probe_accuracy']:.3f}"
        )
    print("heads:", ours.get("heads"))
    s1 = [h["losses"]["grasp"] for h in res.history if h["stage"] == 1]
    print(
        "stage-1 grasp loss first/last 20:",
        np.mean(s1[:20]) if s1 else None,
        np.mean(s1[-20:]) if s1 else None,
    )
    s2 = [h["losses"] for h in res.history if h["stage"] == 2]
    for t in res.config.tasks:
        v = [h[t] for h in s2 if t in h]
        if v:
            print(f"stage-2 {t} loss first/last 10: {np.mean(v[:10]):.4f} {np.mean(v[-10:]):.4f}")
    print(
        json.dumps(
            {
                "preset": a.preset,
                "n_per_task": a.n,
                "train_objects": a.train_objects,
                "eval_objects": a.eval_objects,
                "config": {
                    k: cfg.to_dict()[k]
                    for k in (
                        "input_size",
                        "conv1_stride",
                        "width",
                        "batch_size",
                        "stage1_iters",
                        "stage2_cycles",
                        "threads",
                    )
                },
                "data_s": round(t_data, 1),
                "train_s": round(t_train, 1),
                "train_cpu_s": round(cpu_train, 1),
                "eval_s": round(t_eval, 1),
                "ours": ours,
                "baselines": base,
            }
        )
    )


if __name__ == "__main__":
    main()
