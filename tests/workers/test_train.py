import dataclasses
from datetime import timedelta

import numpy as np
import pytest
import torch
from torch.optim.optimizer import register_optimizer_step_post_hook

from curiosity.service.jobs.presets import TrainConfig, make_config
from curiosity.workers.data.arrays import MIN_POKE_SLOPE, poke_target, target_stats
from curiosity.workers.network import build_model
from curiosity.workers.train import TrainingCancelled, load_model, make_sampler, task_loss, train
from tests.support import free_port

TASKS = ["grasp", "push", "poke", "identity"]


def _cfg(tiny_cfg, **kw):
    return tiny_cfg.replace(**kw)


def test_stage2_root_steps_once_on_the_mean_of_the_task_gradients(tiny_cfg, tiny_data):
    eps = 1e-3  # comparable to the gradients, so a sum instead of a mean would show in the step
    # the paper's semantics: every task trains the root (the cpu preset trains poke head-only)
    cfg = _cfg(
        tiny_cfg,
        tasks=TASKS,
        head_only=(),
        poke_target="line",
        stage1_iters=0,
        stage2_cycles=1,
        weight_decay=0.0,
        rmsprop_eps=eps,
    )
    lr, alpha = cfg.lr, cfg.rmsprop_alpha
    # Reproduce the cycle's batches and each task's gradient independently.
    m0 = build_model(cfg)
    sampler = make_sampler(tiny_data, target_stats(tiny_data), cfg)
    root = list(m0.root.parameters())
    per_task = {}
    for t in TASKS:
        head = list(m0.heads[t].parameters()) if t in m0.heads else []
        batch = sampler.batch(t, stage=2, step=0)  # the batch the run's first cycle takes
        g = torch.autograd.grad(task_loss(m0, t, batch, cfg), root + head, allow_unused=True)
        g = [torch.zeros_like(p) if x is None else x for p, x in zip(root + head, g)]
        per_task[t] = (g[: len(root)], g[len(root) :])
    mean = [sum(per_task[t][0][i] for t in TASKS) / len(TASKS) for i in range(len(root))]

    def rms_step(p, g):  # torch.optim.RMSprop's first step, written out
        return p - lr * g / ((1 - alpha) * g * g).sqrt().add(eps)

    res = train(tiny_data, cfg)
    got_root = list(res.model.root.parameters())
    for p0, g, p, pg in zip(root, mean, got_root, (q.grad for q in got_root)):
        torch.testing.assert_close(pg, g, rtol=1e-4, atol=1e-7)  # the accumulated grad is the mean
        torch.testing.assert_close(p, rms_step(p0.detach(), g), rtol=1e-5, atol=1e-6)
    # the test can fail: stepping on the sum of the four would land elsewhere
    summed = rms_step(root[0].detach(), mean[0] * len(TASKS))
    assert (summed - got_root[0]).abs().max() > 1e-4
    for t in ("grasp", "push", "poke"):  # each head: one step on its own task's gradient only
        for p0, g, p in zip(
            m0.heads[t].parameters(), per_task[t][1], res.model.heads[t].parameters()
        ):
            torch.testing.assert_close(p, rms_step(p0.detach(), g), rtol=1e-5, atol=1e-6)


def _rank(rank: int, port: int, cfg: dict, data, out: str) -> None:
    """One rank of a 2-rank run (a process of its own): gloo over a TCPStore on loopback."""
    import torch.distributed as dist

    torch.set_num_threads(1)
    store = dist.TCPStore("127.0.0.1", port, 2, rank == 0, timeout=timedelta(seconds=60))
    dist.init_process_group("gloo", store=store, rank=rank, world_size=2)
    try:
        res = train(data, TrainConfig.from_dict(cfg), rank=rank)
        torch.save(res.model.state_dict(), f"{out}.{rank}")
    finally:
        dist.destroy_process_group()


def test_two_ranks_of_batch_b_step_as_one_rank_of_batch_2b(tiny_cfg, tiny_data, tmp_path):
    """Data-parallel training keeps the two-stage semantics: each rank takes its half of the
    global batch, heads step on the mean of their task's gradient over the ranks, the root on the
    mean over the tasks, then over the ranks. (Identity is left out: its negative pairs are drawn
    per rank, and the contrastive loss's negatives are a rank's own batch.)"""
    one = _cfg(
        tiny_cfg,
        tasks=["grasp", "push", "poke"],
        stage1_iters=2,
        stage2_cycles=2,
        batch_size=8,
        weight_decay=0.0,
        augment=(),  # augmentation draws per rank
        rmsprop_eps=1e-3,
    )  # comparable to the gradients: RMSprop's steps on near-zero ones are not chaotic
    two = one.replace(batch_size=4, workers=2)
    single = train(tiny_data, one).model.state_dict()
    ctx, port = torch.multiprocessing.get_context("fork"), free_port()
    ranks = [
        ctx.Process(target=_rank, args=(r, port, two.to_dict(), tiny_data, str(tmp_path / "m")))
        for r in (0, 1)
    ]
    for p in ranks:
        p.start()
    for p in ranks:
        p.join(120)
    assert [p.exitcode for p in ranks] == [0, 0]
    rank0, rank1 = (torch.load(tmp_path / f"m.{r}", weights_only=True) for r in (0, 1))
    for name, want in single.items():
        assert torch.equal(rank0[name], rank1[name]), name  # the ranks stay identical
        torch.testing.assert_close(rank0[name], want, rtol=1e-4, atol=1e-6, msg=name)
    # the test can fail: one rank of batch 4 (half the examples) lands elsewhere
    half = train(tiny_data, one.replace(batch_size=4)).model.state_dict()
    assert max((half[n] - rank0[n]).abs().max().item() for n in single) > 1e-4


def test_stage2_each_head_steps_once_per_cycle_then_the_root(tiny_cfg, tiny_data):
    cfg = _cfg(tiny_cfg, tasks=TASKS, stage1_iters=2, stage2_cycles=2)
    seen = []
    handle = register_optimizer_step_post_hook(lambda opt, args, kw: seen.append(opt))
    try:
        res = train(tiny_data, cfg)
    finally:
        handle.remove()
    owner = {
        id(p): name
        for name, mod in [("root", res.model.root), *res.model.heads.items()]
        for p in mod.parameters()
    }
    names = [owner[id(o.param_groups[0]["params"][0])] for o in seen]
    stage1, stage2 = names[:2], names[2:]
    assert stage1 == ["root", "root"]  # stage 1: one optimiser over conv1-4 + grasp head
    assert len(seen[0].param_groups[0]["params"]) == 8 + 8  # conv1-4 and the grasp head's 4 layers
    assert stage2 == ["grasp", "push", "poke", "root"] * 2
    assert len({id(o) for o in seen[2:]}) == 4


def test_task_without_data_is_skipped_and_recorded(tiny_cfg, tiny_data):
    data = dataclasses.replace(tiny_data, poke_images=None, poke_targets=None)
    res = train(data, _cfg(tiny_cfg, tasks=TASKS))
    assert res.skipped == ["poke"]
    s2 = [h["losses"] for h in res.history if h["stage"] == 2]
    assert len(s2) == 3 and all(set(h) == {"grasp", "push", "identity"} for h in s2)


def test_without_grasp_there_is_no_stage1(tiny_cfg, tiny_data):
    res = train(tiny_data, _cfg(tiny_cfg, tasks=["identity"]))
    assert {h["stage"] for h in res.history} == {2}


def test_no_data_for_any_task_is_an_error(tiny_cfg, tiny_data):
    data = dataclasses.replace(tiny_data, poke_images=None, poke_targets=None)
    with pytest.raises(ValueError, match="tasks"):
        train(data, _cfg(tiny_cfg, tasks=["poke"]))


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="tasks"):
        make_config("cpu", tasks=["grasp", "juggle"])
    with pytest.raises(ValueError, match="stage2_cycles"):
        make_config("cpu", stage2_cycles=-1)
    with pytest.raises(ValueError, match="bogus"):
        make_config("cpu", bogus=1)


@pytest.mark.parametrize("task", ["grasp", "poke", "push", "identity", "autoencoder"])
def test_loss_goes_down(tiny_cfg, tiny_data, task):
    n1, n2 = (40, 0) if task == "grasp" else (0, 40)
    # quarter turns: with the preset's 10-degree turns 40 steps on 12 toy objects are too few to fit
    res = train(
        tiny_data,
        _cfg(
            tiny_cfg,
            tasks=[task],
            head_only=(),
            stage1_iters=n1,
            stage2_cycles=n2,
            batch_size=16,
            grasp_turn_deg=90,
        ),
    )
    losses = [h["losses"][task] for h in res.history]
    assert np.mean(losses[-8:]) < 0.8 * np.mean(losses[:8]), losses


def test_cancel_then_resume_equals_an_uninterrupted_run(tiny_cfg, tiny_data):
    cfg = _cfg(tiny_cfg, tasks=TASKS)
    full = train(tiny_data, cfg)
    ckpts, progress = [], []
    stop_at = {"stage": 2, "step": 1}

    def cancel():
        return progress[-1]["stage"] == stop_at["stage"] and progress[-1]["step"] == stop_at["step"]

    with pytest.raises(TrainingCancelled):
        train(
            tiny_data,
            cfg,
            on_progress=progress.append,
            should_cancel=cancel,
            on_checkpoint=lambda b, info: ckpts.append((b, info)),
        )
    assert [(i["stage"], i["step"]) for _, i in ckpts] == [(1, 1), (1, 2), (1, 3), (2, 1)]
    for blob, _ in (ckpts[-1], ckpts[1]):  # resume mid stage 2 and mid stage 1
        resumed = train(tiny_data, cfg, resume=blob)
        for (n, a), b in zip(full.model.state_dict().items(), resumed.model.state_dict().values()):
            assert torch.equal(a, b), n
        assert [h["losses"] for h in resumed.history] == [h["losses"] for h in full.history]
    with pytest.raises(ValueError, match="resume"):
        train(tiny_data, cfg.replace(lr=0.5), resume=ckpts[-1][0])
    model, cfg2, stats = load_model(full.checkpoint)
    assert cfg2 == cfg and stats == full.stats
    assert set(stats) == {"grasp_success_rate", "push_mean", "push_std", "poke_mean", "poke_std"}
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), full.model.parameters()))


def test_a_log_slope_poke_target_trains_on_the_log_of_the_slope_and_reloads(tiny_cfg, tiny_data):
    cfg = tiny_cfg.replace(tasks=("poke",), poke_target="log_slope")
    res = train(tiny_data, cfg)
    model, cfg2, stats = load_model(res.checkpoint)
    assert (
        cfg2.poke_target == "log_slope" and len(stats["poke_mean"]) == len(stats["poke_std"]) == 1
    )
    batch = make_sampler(tiny_data, stats, cfg).batch("poke")
    assert batch["y"].shape == (cfg.batch_size, 1) and model(batch["x"], task="poke")[
        "poke"
    ].shape == (cfg.batch_size, 1)
    # a fit whose slope came out at or below zero (a noisy poke) is floored before the log
    np.testing.assert_allclose(
        poke_target(np.array([[-0.5, 1.0], [2.0, 0.0]]), "log_slope"),
        [[np.log(MIN_POKE_SLOPE)], [np.log(2.0)]],
    )


def test_a_head_only_task_trains_its_head_and_leaves_the_root_as_if_it_were_not_a_task(
    tiny_cfg, tiny_data
):
    without = train(tiny_data, tiny_cfg.replace(tasks=("grasp", "push", "identity")))
    head_only = train(
        tiny_data,
        tiny_cfg.replace(tasks=("grasp", "push", "poke", "identity"), head_only=("poke",)),
    )
    for (name, a), b in zip(
        without.model.root.state_dict().items(), head_only.model.root.state_dict().values()
    ):
        assert torch.equal(a, b), name
    assert torch.equal(
        without.model.heads["grasp"].fc3.weight, head_only.model.heads["grasp"].fc3.weight
    )
    untrained = build_model(tiny_cfg).heads["poke"].fc2.weight
    assert not torch.equal(
        head_only.model.heads["poke"].fc2.weight, untrained
    )  # the poke head did learn
    assert [set(h["losses"]) for h in head_only.history if h["stage"] == 2][0] == {
        "grasp",
        "push",
        "poke",
        "identity",
    }
    with pytest.raises(ValueError, match="^head_only: "):
        tiny_cfg.replace(head_only=("identity",))  # identity has no head of its own
