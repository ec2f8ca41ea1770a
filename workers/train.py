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
Stage 3 (`distills(cfg)`, after a stage 1): the turned grasp head, asked as the config says (the
teacher), distilled into an 18-bin head on the frozen root's conv4 (the student, `distil_loss`)
on the 72 turned and mirrored views of DISTIL_PATCHES training patches a step, the map the export
serves in one pass; the root and the teacher do not change.
Pure function of (data, config, resume): no DB, no files; checkpoints are bytes.

Batches: the run's sequence of (stage, task, step) is known before step one, and every batch is a
pure function of it (curiosity.workers.data.arrays.Sampler), so a torch DataLoader makes them ahead,
in `loader_workers` processes (0: in this process), in order; nothing about the loader is in a
checkpoint. Data-parallel (`cfg.workers` ranks, a torch.distributed process group the caller
initialised): each rank takes its slice of every global batch; gradients are averaged over the
ranks by an explicit all_reduce where the single-rank loop steps (a head's after its task's
backward, the root's once a cycle, after its mean over the tasks), so the two-stage semantics are
those of one rank with N times the batch.

Reproducible: the weights are a function of (data, config, thread count): torch's deterministic
kernels are on for the run, every random draw is seeded (the init by cfg.seed, batches by the
Sampler), and a resumed run keeps the thread count it began with (its checkpoint's config), since
the thread count changes how float sums are split (docs/design.md, "Reproducibility").
"""

from __future__ import annotations

import hashlib
import io
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
import torch.distributed as dist
import torch.nn.functional as F

from curiosity.service.jobs.presets import TrainConfig, distills
from curiosity.service.preprocess import ANGLE_BINS
from curiosity.workers.data.arrays import Examples, Sampler, target_stats
from curiosity.workers.network import BIN_DEG, CuriousNet, build_model, student_from_teacher, turn

HEADED = ("grasp", "push", "poke", "autoencoder")  # identity's loss sits on the root's fc7
# 2: batches a function of (stage, step), no sampler state; 1 loads, cannot resume
CHECKPOINT_FORMAT = 2


class RankLost(Exception):
    """Another rank of a data-parallel run is gone (its process died or its connection broke)."""


class TrainingCancelled(Exception):
    def __init__(self, stage: int, step: int):
        super().__init__(f"cancelled at stage {stage} step {step}")
        self.stage, self.step = stage, step


@dataclass
class TrainResult:
    model: CuriousNet
    config: TrainConfig  # as trained: its `threads` those the run used
    stats: dict  # push/poke target standardisation, needed to read the heads' outputs
    skipped: list[str]  # tasks asked for that had no data
    history: list[dict] = field(default_factory=list)  # {"stage", "step", "losses"} per step
    checkpoint: bytes = b""  # final state, loadable with load_model


# ---------------------------------------------------------------- losses, one per task


def task_loss(model: CuriousNet, task: str, batch: dict, cfg: TrainConfig) -> torch.Tensor:
    x2 = batch.get("x2")
    out = model(batch["x"], x2, task=task, train_root=task not in cfg.head_only)
    # 18 binary classifiers (or a turned head's one); only the executed angle's is supervised
    if task == "grasp":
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
        return F.cosine_embedding_loss(
            out["fc7"], out["fc7_2"], batch["y"], margin=cfg.identity_margin
        )
    if task == "autoencoder":
        target = F.adaptive_avg_pool2d(batch["x"], cfg.ae_size)
        return F.mse_loss(out["autoencoder"], target)
    raise ValueError(f"tasks: unknown task {task!r}")


TURNS = 2 * ANGLE_BINS  # 10-degree turns in a full turn


def orbit(patches: torch.Tensor) -> torch.Tensor:
    """(B, 3, S, S) -> (B, 2, 36, 3, S, S): each patch turned by 10j degrees about its centre
    (curiosity.workers.network.turn), unmirrored (0) and then mirrored (1): every view the teacher
    is asked about, for any of them, at any bin, asked four ways (`orbit_targets`)."""
    n = len(patches)
    deg = (BIN_DEG * torch.arange(TURNS, dtype=patches.dtype)).repeat(n)
    many = patches.repeat_interleave(TURNS, 0)
    return (
        torch.stack([turn(many, deg), turn(many, deg, mirror=True)], 1)
        .unflatten(0, (n, TURNS))
        .transpose(1, 2)
    )


def orbit_targets(p0: torch.Tensor, symmetric: bool) -> torch.Tensor:
    """The teacher's bin-0 probabilities of each patch's orbit, p0 (B, 2, 36) (mirrored, turned by
    10j) -> (B, 2, 36, 18): its answer for each view at each bin, asked as the teacher is
    (`symmetric`: the mean over the jaws' four symmetries, CuriousNet._turned_maps). The teacher
    asks bin b of view (mirror m, turn k) by turning it by e = -10b (and e + 180) and mirroring it
    or not (m'): with M a mirror and R a turn, M R_e M = R_-e, so that view is the orbit's
    (turn k + e / 10, mirror m') when m = 0, and (turn k - e / 10, mirror 1 - m') when m = 1."""
    k = torch.arange(TURNS)[:, None]
    b = torch.arange(ANGLE_BINS)[None, :]
    ways = ((0, 0), (ANGLE_BINS, 0), (0, 1), (ANGLE_BINS, 1)) if symmetric else ((0, 0),)
    views = []
    for m in (0, 1):
        acc = 0
        for extra, mirror in ways:
            e = -b + extra  # in 10-degree steps
            j = (k + e) % TURNS if m == 0 else (k - e) % TURNS
            mu = mirror if m == 0 else 1 - mirror
            acc = acc + p0[:, mu][:, j]  # (B, 36, 18)
        views.append(acc / len(ways))
    return torch.stack(views, 1)


def distil_loss(model: CuriousNet, batch: dict, cfg: TrainConfig) -> torch.Tensor:
    """The student's two logits per bin, on every view of each patch's orbit, against the teacher's
    probabilities there as soft labels (cross-entropy: the binary KL to the teacher plus a
    constant). The teacher's 72 passes of a patch are its orbit's views, which are also the
    student's augmented inputs: one root pass (without a graph) serves both."""
    views = orbit(batch["plain"]).flatten(0, 2)  # (B x 72, 3, S, S)
    with torch.no_grad():
        conv4 = model.root(views, "conv4")["conv4"]
        p0 = torch.softmax(model.heads["grasp"](conv4).flatten(3).squeeze(3), dim=2)[
            :, 0, 1
        ]  # bin 0: jaws along x
        targets = orbit_targets(p0.unflatten(0, (-1, 2, TURNS)), cfg.grasp_symmetric).flatten(
            0, 2
        )  # (B x 72, 18)
    logits = model.heads["grasp_student"](conv4).flatten(3).squeeze(3)  # (B x 72, 18, 2)
    return F.cross_entropy(
        logits.reshape(-1, 2), torch.stack([1 - targets, targets], -1).reshape(-1, 2)
    )


def make_sampler(data: Examples, stats: dict, cfg: TrainConfig, rank: int = 0) -> Sampler:
    """The config's batches: its augmentation, all-positive identity batches for the contrastive
    loss, this rank's slice of each global batch."""
    return Sampler(
        data,
        stats,
        cfg.batch_size,
        cfg.seed,
        augment_tasks=cfg.augment,
        contrastive=cfg.identity_loss == "contrastive",
        grasp_turn_deg=cfg.grasp_turn_deg,
        grasp_turned=cfg.grasp_angles == "turned",
        poke=cfg.poke_target,
        rank=rank,
        world=cfg.workers,
        colour_jitter=cfg.colour_jitter,
        grayscale=cfg.grayscale,
        blur=cfg.blur,
        colour_pairs=cfg.colour_pairs,
    )


class _Batches(torch.utils.data.Dataset):
    """Item i: the batch of the run's i-th (stage, task, step), made wherever the loader runs it."""

    def __init__(self, sampler: Sampler, plan: list[tuple[int, str, int]]):
        self.sampler, self.plan = sampler, plan

    def __len__(self) -> int:
        return len(self.plan)

    def __getitem__(self, i: int) -> dict:
        stage, task, step = self.plan[i]
        return self.sampler.batch(task, stage, step)


def batches(sampler: Sampler, plan: list, start: int, loader_workers: int = 0):
    """The plan's batches from item `start` on, in order; made ahead by `loader_workers` processes
    (each prefetches two), or in this process when 0."""
    extra = (
        {
            "prefetch_factor": 2,
            "multiprocessing_context": "fork",
            "worker_init_fn": getattr(sampler.d, "worker_init", None),
        }
        if loader_workers
        else {}
    )
    return torch.utils.data.DataLoader(
        _Batches(sampler, plan),
        batch_size=None,
        sampler=range(start, len(plan)),
        num_workers=loader_workers,
        **extra,
    )


class _Ranks:
    """The all_reduces of a data-parallel run (none with one rank); their time in `comm_s`."""

    def __init__(self, world: int):
        self.world, self.comm_s = world, 0.0

    def mean_grads(self, params) -> None:
        """Every rank's gradients replaced by their mean over the ranks (one flat all_reduce)."""
        if self.world == 1:
            return
        grads = [p.grad for p in params if p.grad is not None]  # the same on every rank: same tasks
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        self._all_reduce(flat)
        flat /= self.world
        at = 0
        for g in grads:
            g.copy_(flat[at : at + g.numel()].view_as(g))
            at += g.numel()

    def any(self, flag: bool) -> bool:
        """True on every rank when it is True on any (cancel, a lost lease: all
        ranks stop together)."""
        if self.world == 1:
            return flag
        t = torch.tensor([int(flag)])
        self._all_reduce(t, dist.ReduceOp.MAX)
        return bool(t.item())

    def _all_reduce(self, t: torch.Tensor, op=dist.ReduceOp.SUM) -> None:
        t0 = time.perf_counter()
        try:
            dist.all_reduce(t, op=op)
        except RuntimeError as e:  # gloo/NCCL: a peer closed its connection or timed out
            raise RankLost(f"a rank of this run is gone: {e}") from e
        self.comm_s += time.perf_counter() - t0


# ---------------------------------------------------------------- optimisers and checkpoints


def rmsprop(params, cfg: TrainConfig) -> torch.optim.RMSprop:
    return torch.optim.RMSprop(
        list(params),
        lr=cfg.lr,
        alpha=cfg.rmsprop_alpha,
        eps=cfg.rmsprop_eps,
        weight_decay=cfg.weight_decay,
    )


def stage1_params(model: CuriousNet):
    r = model.root
    for layer in (r.conv1, r.conv2, r.conv3, r.conv4, model.heads["grasp"]):
        yield from layer.parameters()


def stage2_optimisers(
    model: CuriousNet, tasks: list[str], cfg: TrainConfig
) -> dict[str, torch.optim.Optimizer]:
    opts = {"root": rmsprop(model.root.parameters(), cfg)}
    opts.update({t: rmsprop(model.heads[t].parameters(), cfg) for t in tasks if t in HEADED})
    return opts


def make_checkpoint(model, opts, cfg, stats, stage, step, skipped, history, counts) -> bytes:
    """The run's state as bytes: nothing of when or where it ran, so that the same run
    gives the same bytes."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "config": cfg.to_dict(),
        "stats": stats,
        "stage": stage,
        "step": step,
        "counts": counts,
        "model": model.state_dict(),
        "optimisers": {k: o.state_dict() for k, o in opts.items()},
        "skipped": skipped,
        "history": history,
    }
    buf = io.BytesIO()
    torch.save(_interned(state), buf)
    return buf.getvalue()


def _interned(value):
    """Every string in a state interned: pickle writes a string once per object, so equal strings
    made apart (a resumed run's loaded keys, this run's own) would give other
    bytes for the same state."""
    if isinstance(value, dict):
        return {_interned(k): _interned(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_interned(v) for v in value)
    return sys.intern(value) if isinstance(value, str) else value


def load_checkpoint(blob: bytes) -> dict:
    state = torch.load(
        io.BytesIO(blob), map_location="cpu", weights_only=True
    )  # blobs are data, not code
    if state.get("format") not in (1, CHECKPOINT_FORMAT):  # format 1 (older models) still loads
        raise ValueError(f"checkpoint: unsupported format {state.get('format')!r}")
    return state


def weights_sha256(model: torch.nn.Module) -> str:
    """sha256 over the model's state (names, dtypes, shapes and values, in a fixed layout): equal
    exactly when the weights are equal bit for bit, whatever file they were saved in."""
    h = hashlib.sha256()
    for name, t in model.state_dict().items():
        h.update(f"{name} {t.dtype} {tuple(t.shape)}\n".encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@contextmanager
def deterministic():
    """torch's deterministic kernels while training (a kernel without one raises instead of
    running). On the CPU, where the loop runs, they are what torch runs anyway."""
    was = torch.are_deterministic_algorithms_enabled()
    _set_deterministic(True)
    try:
        yield
    finally:
        _set_deterministic(was)


def _set_deterministic(mode: bool) -> None:
    # torch.use_deterministic_algorithms also sets an option of torch's compiler, and so imports it
    # (1.5 s of CPU on a worker's first job, and its memory); the loop runs eager, where only the
    # kernels' flag counts. The public call where torch no longer has the flag's own.
    set_flag = getattr(torch._C, "_set_deterministic_algorithms", None)
    if set_flag is None:
        torch.use_deterministic_algorithms(mode)
    else:
        set_flag(mode, warn_only=False)


def load_model(blob: bytes) -> tuple[CuriousNet, TrainConfig, dict]:
    """Checkpoint bytes -> (model in eval mode, config, stats)."""
    state = load_checkpoint(blob)
    cfg = TrainConfig.from_dict(state["config"])
    model = build_model(cfg)
    model.load_state_dict(state["model"])
    return model.eval(), cfg, state["stats"]


# ---------------------------------------------------------------- the loop


@deterministic()
def train(
    data: Examples,
    cfg: TrainConfig,
    *,
    on_progress: Callable[[dict], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    on_checkpoint: Callable[[bytes, dict], None] | None = None,
    resume: bytes | None = None,
    rank: int = 0,
    loader_workers: int = 0,
) -> TrainResult:
    """Train per cfg; on_progress gets {"stage", "step", "steps", "progress", "losses", "skipped",
    "data_s" (seconds this step waited for its batches), "comm_s" (seconds in all_reduce)}
    after every step, on_checkpoint (bytes, same info) every cfg.checkpoint_every steps and at
    each stage end (give it on one rank only). should_cancel() is polled every step; True (on any
    rank) raises TrainingCancelled on every rank. With cfg.workers > 1 the default torch.distributed
    process group must be initialised, `rank` this process's rank in it; RankLost when a peer goes.
    Threads: cfg.threads (0: as many as torch has), or on resume those the run began with; the
    result's config (and every checkpoint's) says how many."""
    state = load_checkpoint(resume) if resume is not None else None
    cfg = cfg.replace(
        threads=(state["config"].get("threads") if state else 0)
        or cfg.threads
        or torch.get_num_threads()
    )
    torch.set_num_threads(cfg.threads)
    data.validate(cfg.input_size)
    ranks = _Ranks(cfg.workers)
    if cfg.workers > 1 and not (dist.is_initialized() and dist.get_world_size() == cfg.workers):
        raise ValueError(
            f"workers: {cfg.workers} ranks need an initialised process group of that size"
        )
    counts = data.counts()
    tasks = [t for t in cfg.tasks if counts[t] > 0]
    skipped = [t for t in cfg.tasks if counts[t] == 0]
    if not tasks:
        raise ValueError(f"tasks: no data for any of {list(cfg.tasks)}")
    stats = target_stats(data, cfg.poke_target)
    model = build_model(cfg).train()  # the same init on every rank: it is seeded by cfg.seed
    n1 = cfg.stage1_iters if "grasp" in tasks else 0
    n2 = cfg.stage2_cycles
    n3 = (
        cfg.grasp_distill_steps if distills(cfg) and n1 else 0
    )  # a teacher that never trained is not distilled
    stage, step, history, opt_state = 1, 0, [], None

    if state is not None:
        same = lambda c: {k: v for k, v in c.items() if k != "threads"}  # noqa: E731
        if state["format"] != CHECKPOINT_FORMAT:
            raise ValueError(
                f"resume: the checkpoint is of format {state['format']}, made by an older version"
            )
        if same(state["config"]) != same(cfg.to_dict()) or state.get("counts") != counts:
            raise ValueError("resume: the checkpoint was made with another config or dataset")
        model.load_state_dict(state["model"])
        stats, stage, step, history = (
            state["stats"],
            state["stage"],
            state["step"],
            state["history"],
        )
        opt_state = state["optimisers"]
    sampler = make_sampler(data, stats, cfg, rank)
    # every batch of the run, in the order the loop takes them
    plan = (
        [(1, "grasp", k) for k in range(n1)]
        + [(2, t, k) for k in range(n2) for t in tasks]
        + [(3, "distill", k) for k in range(n3)]
    )
    start = {1: step, 2: n1 + step * len(tasks), 3: n1 + n2 * len(tasks) + step}[stage]
    loader = [iter(batches(sampler, plan, start, loader_workers))]
    data_s = [0.0]  # time spent waiting for batches since the last report
    comm_at = [0.0]

    def next_batch():
        t0 = time.perf_counter()
        b = next(loader[0])
        data_s[0] += time.perf_counter() - t0
        return b

    steps_of = {1: n1, 2: n2, 3: n3}

    def report(stage_, step_, losses, opts):
        done = (step_ + sum(steps_of[s] for s in range(1, stage_))) / max(1, n1 + n2 + n3)
        comm = ranks.comm_s - comm_at[0]
        comm_at[0] = ranks.comm_s
        info = {
            "stage": stage_,
            "step": step_,
            "steps": steps_of[stage_],
            "progress": done,
            "losses": losses,
            "skipped": skipped,
            "data_s": data_s[0],
            "comm_s": comm,
        }
        history.append({"stage": stage_, "step": step_, "losses": losses})
        data_s[0] = 0.0
        if on_progress:
            on_progress(info)
        last = step_ == steps_of[stage_]
        if on_checkpoint and (step_ % cfg.checkpoint_every == 0 or last):
            on_checkpoint(
                make_checkpoint(model, opts, cfg, stats, stage_, step_, skipped, history, counts),
                info,
            )
        final = last and stage_ == (3 if n3 else 2)  # the run is done: nothing left to cancel
        if ranks.any(bool(should_cancel and should_cancel())) and not final:
            raise TrainingCancelled(stage_, step_)

    try:
        # Stage 1: grasps only, conv1-conv4 + grasp head.
        if stage == 1:
            opts = {"stage1": rmsprop(stage1_params(model), cfg)}
            if opt_state and "stage1" in opt_state:
                opts["stage1"].load_state_dict(opt_state["stage1"])
            params = list(stage1_params(model))
            while step < n1:
                opts["stage1"].zero_grad(set_to_none=True)
                loss = task_loss(model, "grasp", next_batch(), cfg)
                loss.backward()
                ranks.mean_grads(params)
                opts["stage1"].step()
                step += 1
                report(1, step, {"grasp": loss.item()}, opts)
            stage, step, opt_state = 2, 0, None  # stage 2 starts with fresh optimisers

        # Stage 2: one batch per task per cycle; heads step after their backward, the
        # root once per cycle.
        opts = stage2_optimisers(model, tasks, cfg)
        if stage == 2 and opt_state:
            for k, o in opts.items():
                o.load_state_dict(opt_state[k])
        root_params = list(model.root.parameters())
        root_tasks = max(1, len([t for t in tasks if t not in cfg.head_only]))
        while stage == 2 and step < n2:
            opts["root"].zero_grad(set_to_none=True)
            losses = {}
            for task in tasks:
                if task in opts:
                    opts[task].zero_grad(set_to_none=True)
                loss = task_loss(model, task, next_batch(), cfg)
                loss.backward()  # root grads accumulate across tasks (and across siamese branches)
                if task in opts:
                    ranks.mean_grads(model.heads[task].parameters())
                    opts[task].step()
                losses[task] = loss.item()
            for p in root_params:
                if p.grad is not None:
                    p.grad /= root_tasks  # mean over the tasks of this cycle that train the root
            ranks.mean_grads(root_params)  # then over the ranks
            opts["root"].step()
            step += 1
            report(2, step, losses, opts)
        if stage == 2:
            stage, step = 3, 0

        # Stage 3: the grasp head's student, on the frozen root (docs/design.md, "Serving").
        if n3:
            if step == 0:
                student_from_teacher(model)
            student = list(model.heads["grasp_student"].parameters())
            opts = {"distill": rmsprop(student, cfg)}
            if opt_state and "distill" in opt_state:
                opts["distill"].load_state_dict(opt_state["distill"])
            while step < n3:
                opts["distill"].zero_grad(set_to_none=True)
                loss = distil_loss(model, next_batch(), cfg)
                loss.backward()
                ranks.mean_grads(student)
                opts["distill"].step()
                step += 1
                report(3, step, {"distill": loss.item()}, opts)
    finally:
        loader.clear()  # its loader processes end with it (also when cancelled or failed)

    model.eval()
    final = make_checkpoint(
        model, opts, cfg, stats, 3 if n3 else 2, n3 or n2, skipped, history, counts
    )
    return TrainResult(model, cfg, stats, skipped, history, final)
