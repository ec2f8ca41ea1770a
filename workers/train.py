"""Two-stage multi-task training (paper "Training details", docs/design.md "Training semantics").

    result = train(data, make_config("cpu", tasks=[...]), on_progress=..., should_cancel=...,
                   on_checkpoint=..., resume=checkpoint_bytes_or_None)

Stage 1: root conv1-conv4 + grasp head on grasps alone, one RMSprop over both.
Stage 2: the full network (conv1-conv4 and the grasp head carried over from stage 1, the rest
still at its Gaussian init). Each cycle runs one batch of every task in turn; a head takes its
own RMSprop step right after its task's backward; the root's gradients (both siamese branches
write into the same shared weights) accumulate over the cycle, are divided by the number of
tasks that ran, and the root takes one RMSprop step. A task with no data is skipped and recorded.
Stage 1 runs only when "grasp" is a task, so ablations without grasp never see grasp data.
Pure function of (data, config, resume): no DB, no files; checkpoints are bytes.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from workers.data import Sampler, TrainingData, target_stats
from workers.network import CuriousNet, build_model
from service.jobs.presets import TrainConfig

HEADED = ("grasp", "push", "poke", "autoencoder")  # identity's loss sits on the root's fc7
CHECKPOINT_FORMAT = 1


class TrainingCancelled(Exception):
    def __init__(self, stage: int, step: int):
        super().__init__(f"cancelled at stage {stage} step {step}")
        self.stage, self.step = stage, step


@dataclass
class TrainResult:
    model: CuriousNet
    config: TrainConfig
    stats: dict  # push/poke target standardisation, needed to read the heads' outputs
    skipped: list[str]  # tasks asked for that had no data
    history: list[dict] = field(default_factory=list)  # {"stage", "step", "losses", "time"} per step
    checkpoint: bytes = b""  # final state, loadable with load_model


# ---------------------------------------------------------------- losses, one per task


def task_loss(model: CuriousNet, task: str, batch: dict, cfg: TrainConfig) -> torch.Tensor:
    x2 = batch.get("x2")
    out = model(batch["x"], x2, task=task)
    if task == "grasp":  # 18 binary classifiers; only the executed angle's bin is supervised
        logits = out["grasp"][torch.arange(len(batch["bin"])), batch["bin"]]
        return F.cross_entropy(logits, batch["success"])
    if task in ("push", "poke"):
        return F.mse_loss(out[task], batch["y"])
    if task == "identity" and cfg.identity_loss == "contrastive":
        # InfoNCE over the batch: each image must pick its own pair out of the batch's other images
        a, b = F.normalize(out["fc7"], dim=1), F.normalize(out["fc7_2"], dim=1)
        logits = a @ b.T / cfg.identity_temperature
        target = torch.arange(len(a))
        return (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target)) / 2
    if task == "identity":  # the paper's loss
        return F.cosine_embedding_loss(out["fc7"], out["fc7_2"], batch["y"], margin=cfg.identity_margin)
    if task == "autoencoder":
        target = F.adaptive_avg_pool2d(batch["x"], cfg.ae_size)
        return F.mse_loss(out["autoencoder"], target)
    raise ValueError(f"tasks: unknown task {task!r}")


def make_sampler(data: TrainingData, stats: dict, cfg: TrainConfig) -> Sampler:
    """The config's batches: its augmentation, and all-positive identity batches for the contrastive loss."""
    return Sampler(data, stats, cfg.batch_size, cfg.seed, augment_tasks=cfg.augment,
                   contrastive=cfg.identity_loss == "contrastive", grasp_turn_deg=cfg.grasp_turn_deg)


# ---------------------------------------------------------------- optimisers and checkpoints


def rmsprop(params, cfg: TrainConfig) -> torch.optim.RMSprop:
    return torch.optim.RMSprop(list(params), lr=cfg.lr, alpha=cfg.rmsprop_alpha, eps=cfg.rmsprop_eps,
                               weight_decay=cfg.weight_decay)


def stage1_params(model: CuriousNet):
    r = model.root
    for layer in (r.conv1, r.conv2, r.conv3, r.conv4, model.heads["grasp"]):
        yield from layer.parameters()


def stage2_optimisers(model: CuriousNet, tasks: list[str], cfg: TrainConfig) -> dict[str, torch.optim.Optimizer]:
    opts = {"root": rmsprop(model.root.parameters(), cfg)}
    opts.update({t: rmsprop(model.heads[t].parameters(), cfg) for t in tasks if t in HEADED})
    return opts


def make_checkpoint(model, opts, cfg, stats, stage, step, sampler, skipped, history, counts) -> bytes:
    state = {
        "format": CHECKPOINT_FORMAT, "config": cfg.to_dict(), "stats": stats, "stage": stage, "step": step, "counts": counts,
        "model": model.state_dict(), "optimisers": {k: o.state_dict() for k, o in opts.items()},
        "rng": {"torch": torch.get_rng_state(), "numpy": sampler.rng.bit_generator.state},
        "skipped": skipped, "history": history,
    }
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def load_checkpoint(blob: bytes) -> dict:
    state = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)  # blobs are data, not code
    if state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint: unsupported format {state.get('format')!r}")
    return state


def load_model(blob: bytes) -> tuple[CuriousNet, TrainConfig, dict]:
    """Checkpoint bytes -> (model in eval mode, config, stats)."""
    state = load_checkpoint(blob)
    cfg = TrainConfig.from_dict(state["config"])
    model = build_model(cfg)
    model.load_state_dict(state["model"])
    return model.eval(), cfg, state["stats"]


# ---------------------------------------------------------------- the loop


def train(
    data: TrainingData,
    cfg: TrainConfig,
    *,
    on_progress: Callable[[dict], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    on_checkpoint: Callable[[bytes, dict], None] | None = None,
    resume: bytes | None = None,
) -> TrainResult:
    """Train per cfg; on_progress gets {"stage", "step", "steps", "progress", "losses", "skipped",
    "data_s" (seconds this step spent assembling batches)}
    after every step, on_checkpoint (bytes, same info) every cfg.checkpoint_every steps and at
    each stage end. should_cancel() is polled every step; True raises TrainingCancelled."""
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    data.validate(cfg.input_size)
    counts = data.counts()
    tasks = [t for t in cfg.tasks if counts[t] > 0]
    skipped = [t for t in cfg.tasks if counts[t] == 0]
    if not tasks:
        raise ValueError(f"tasks: no data for any of {list(cfg.tasks)}")
    stats = target_stats(data)
    sampler = make_sampler(data, stats, cfg)
    model = build_model(cfg).train()
    n1 = cfg.stage1_iters if "grasp" in tasks else 0
    n2 = cfg.stage2_cycles
    stage, step, history, opt_state = 1, 0, [], None

    if resume is not None:
        state = load_checkpoint(resume)
        same = lambda c: {k: v for k, v in c.items() if k != "threads"}  # noqa: E731
        if same(state["config"]) != same(cfg.to_dict()) or state.get("counts") != counts:
            raise ValueError("resume: the checkpoint was made with another config or dataset")
        model.load_state_dict(state["model"])
        stats, stage, step, history = state["stats"], state["stage"], state["step"], state["history"]
        sampler.stats = stats
        torch.set_rng_state(state["rng"]["torch"])
        sampler.rng.bit_generator.state = state["rng"]["numpy"]
        opt_state = state["optimisers"]

    data_s = [0.0]  # time spent assembling batches since the last report

    def next_batch(task):
        t0 = time.perf_counter()
        b = sampler.batch(task)
        data_s[0] += time.perf_counter() - t0
        return b

    def report(stage_, step_, losses, opts):
        done = (step_ if stage_ == 1 else n1 + step_) / max(1, n1 + n2)
        info = {"stage": stage_, "step": step_, "steps": n1 if stage_ == 1 else n2, "progress": done,
                "losses": losses, "skipped": skipped, "data_s": data_s[0]}
        history.append({"stage": stage_, "step": step_, "losses": losses, "time": time.time(), "data_s": data_s[0]})
        data_s[0] = 0.0
        if on_progress:
            on_progress(info)
        last = step_ == (n1 if stage_ == 1 else n2)
        if on_checkpoint and (step_ % cfg.checkpoint_every == 0 or last):
            on_checkpoint(make_checkpoint(model, opts, cfg, stats, stage_, step_, sampler, skipped, history, counts), info)
        if should_cancel and should_cancel() and not (stage_ == 2 and last):
            raise TrainingCancelled(stage_, step_)

    # Stage 1: grasps only, conv1-conv4 + grasp head.
    if stage == 1:
        opts = {"stage1": rmsprop(stage1_params(model), cfg)}
        if opt_state and "stage1" in opt_state:
            opts["stage1"].load_state_dict(opt_state["stage1"])
        while step < n1:
            opts["stage1"].zero_grad(set_to_none=True)
            loss = task_loss(model, "grasp", next_batch("grasp"), cfg)
            loss.backward()
            opts["stage1"].step()
            step += 1
            report(1, step, {"grasp": loss.item()}, opts)
        stage, step, opt_state = 2, 0, None  # stage 2 starts with fresh optimisers

    # Stage 2: one batch per task per cycle; heads step after their backward, the root once per cycle.
    opts = stage2_optimisers(model, tasks, cfg)
    if opt_state:
        for k, o in opts.items():
            o.load_state_dict(opt_state[k])
    root_params = list(model.root.parameters())
    while step < n2:
        opts["root"].zero_grad(set_to_none=True)
        losses = {}
        for task in tasks:
            if task in opts:
                opts[task].zero_grad(set_to_none=True)
            loss = task_loss(model, task, next_batch(task), cfg)
            loss.backward()  # root grads accumulate across tasks (and across siamese branches)
            if task in opts:
                opts[task].step()
            losses[task] = loss.item()
        for p in root_params:
            if p.grad is not None:
                p.grad /= len(tasks)  # mean over the tasks of this cycle
        opts["root"].step()
        step += 1
        report(2, step, losses, opts)

    model.eval()
    final = make_checkpoint(model, opts, cfg, stats, 2, n2, sampler, skipped, history, counts)
    return TrainResult(model, cfg, stats, skipped, history, final)
