"""The served grasp map of a turned head: its four-way answers distilled into an 18-bin head (the
student) after stage 2, exported as the one-pass graph the engine serves
(TrainConfig.grasp_distill_steps)."""

import numpy as np
import onnx
import pytest
import torch

from curiosity.service import preprocess
from curiosity.service.jobs.presets import PRESETS, TrainConfig, distills, make_config
from curiosity.service.serving.onnx_engine import Engine
from curiosity.workers.data.arrays import to_tensor
from curiosity.workers.evaluate import grasp_probabilities, model_metrics
from curiosity.workers.export import export_models
from curiosity.workers.network import build_model
from curiosity.workers.train import TURNS, load_model, orbit, orbit_targets, train
from tests.workers.conftest import TINY

DISTIL = {
    **TINY,
    "tasks": ["grasp"],
    "stage1_iters": 15,
    "stage2_cycles": 0,
    "grasp_distill_steps": 40,
    "checkpoint_every": 20,
    "grasp_angles": "turned",
    "grasp_symmetric": True,
}


@pytest.fixture(scope="module")
def distilled(tiny_data):
    cfg = make_config("cpu", **DISTIL)
    checkpoints = []
    result = train(
        tiny_data,
        cfg,
        on_checkpoint=lambda blob, info: checkpoints.append((info["stage"], info["step"], blob)),
    )
    return cfg, result, checkpoints


def test_the_field_is_checked_and_on_in_the_cpu_preset():
    assert (
        PRESETS["cpu"].grasp_distill_steps > 0
        and distills(PRESETS["cpu"])
        and distills(PRESETS["study"])
    )
    assert PRESETS["paper"].grasp_distill_steps == 0 and not distills(PRESETS["paper"])
    assert not distills(
        make_config("cpu", grasp_angles="bins")
    )  # an 18-bin head is served as it is
    assert not distills(make_config("cpu", grasp_distill_steps=0))
    for build in (
        lambda **kw: make_config("cpu", **kw),
        PRESETS["cpu"].replace,
        lambda **kw: TrainConfig.from_dict({**PRESETS["cpu"].to_dict(), **kw}),
    ):
        with pytest.raises(ValueError, match="^grasp_distill_steps: must be >= 0"):
            build(grasp_distill_steps=-1)


@pytest.mark.parametrize("symmetric", [True, False])
def test_the_orbit_holds_the_teachers_answers(tiny_cfg, tiny_data, symmetric):
    """The teacher's bin-0 answers on a patch's 72 turned and mirrored views give its answer at
    every bin, asked once or four ways: for the patch itself and its mirror image, what the
    teacher answers when asked directly (CuriousNet.grasp_map)."""
    cfg = tiny_cfg.replace(grasp_angles="turned", grasp_symmetric=symmetric)
    model = build_model(cfg, seed=3).eval()
    x = to_tensor(tiny_data.grasp_patches[:2])
    with torch.no_grad():
        views = orbit(x)  # (2, 2, 36, 3, S, S)
        assert torch.allclose(views[:, 0, 0], x, atol=1e-5) and torch.allclose(
            views[:, 1, 0], x.flip(3), atol=1e-5
        )
        p0 = model._grasp_p(views.flatten(0, 2))[:, 0, 0, 0].unflatten(0, (2, 2, TURNS))
        targets = orbit_targets(p0, symmetric)
        assert torch.allclose(targets[:, 0, 0], model.grasp_map(x)[:, :, 0, 0], atol=1e-5)
        assert torch.allclose(targets[:, 1, 0], model.grasp_map(x.flip(3))[:, :, 0, 0], atol=1e-5)


def test_the_student_answers_as_its_teacher_does(distilled, tiny_data):
    """After distillation the student's 18 probabilities of the training patches lie within 0.1 of
    the teacher's on average; a randomly initialised student's do not."""
    cfg, result, _ = distilled
    model, patches = result.model, tiny_data.grasp_patches
    teacher = grasp_probabilities(model, patches)
    student = grasp_probabilities(model, patches, student=True)
    random = grasp_probabilities(build_model(cfg, seed=7), patches, student=True)
    assert np.abs(student - teacher).mean() < 0.1 < np.abs(random - teacher).mean()
    assert [h["stage"] for h in result.history].count(3) == cfg.grasp_distill_steps


def test_the_teacher_is_the_run_without_distillation(distilled, tiny_data):
    """Distillation touches neither the root nor the teacher: they are those of the same run with
    the stage off, bit for bit (and the student is in the checkpoint beside them)."""
    cfg, result, _ = distilled
    plain = train(tiny_data, cfg.replace(grasp_distill_steps=0)).model.state_dict()
    state = result.model.state_dict()
    assert (
        set(state) - set(plain)
        == {k for k in state if k.startswith("heads.grasp_student.")}
        != set()
    )
    assert all(np.array_equal(plain[k].numpy(), state[k].numpy()) for k in plain)
    loaded = load_model(result.checkpoint)[0]
    assert all(np.array_equal(v.numpy(), loaded.state_dict()[k].numpy()) for k, v in state.items())


def test_a_run_resumed_in_distillation_ends_as_the_uninterrupted_one(distilled, tiny_data):
    cfg, result, checkpoints = distilled
    mid = next(blob for stage, step, blob in checkpoints if stage == 3 and step == 20)
    resumed = train(tiny_data, cfg, resume=mid)
    assert resumed.checkpoint == result.checkpoint


def test_the_export_serves_the_student_in_one_pass(distilled):
    cfg, result, _ = distilled
    files, figures = export_models(result.model, cfg, {"model_id": "m-1"})
    assert figures["grasp_dense_vs_patches"] <= 1e-4 and figures["grasp_ort_vs_torch"] <= 1e-4
    proto = onnx.load_from_string(files["grasp.onnx"])
    assert [i.name for i in proto.graph.input] == ["image"]  # no bins to ask: every bin at once
    engine = Engine.from_bytes("m-1", files["embed.onnx"], files["grasp.onnx"])
    assert engine.meta.grasp_angles == "bins" and engine.meta.grasp_symmetric is False
    assert engine.meta.grasp_distilled["teacher"] == {
        "grasp_angles": "turned",
        "grasp_symmetric": True,
    }
    runs = []
    engine.grasp_session = _Counting(engine.grasp_session, runs)
    image = np.random.default_rng(0).integers(
        0, 256, (160, 214, 3), dtype=np.uint8
    )  # >= one 107 px grasp patch
    answer = engine.graspmap(image)
    assert len(runs) == 1 and answer["shape"][0] == 18
    x = preprocess.normalize(image[:80, :100])[None]  # at network scale
    with torch.no_grad():
        want = result.model.student_map(torch.from_numpy(x))[0].numpy()
    assert np.abs(engine._grasp_probabilities(x) - want).max() <= 1e-4 and len(runs) == 2
    # the teacher is still in the checkpoint: exported without the stage, it is the turned graph
    teacher = onnx.load_from_string(
        export_models(result.model, cfg.replace(grasp_distill_steps=0))[0]["grasp.onnx"]
    )
    assert [i.name for i in teacher.graph.input] == ["image", "bins"]


class _Counting:
    def __init__(self, session, runs):
        self.session, self.runs = session, runs

    def run(self, *args, **kwargs):
        self.runs.append(args)
        return self.session.run(*args, **kwargs)


def test_the_metrics_put_the_student_beside_its_teacher(distilled, tiny_data):
    cfg, result, _ = distilled
    validation = tiny_data  # the tests' synthetic grasps, as a stand-in for grasps no training saw
    validation.grasp_objects = np.arange(len(tiny_data.grasp_patches)) % 6
    try:
        metrics = model_metrics(result.model, cfg, result.stats, None, validation)
    finally:
        validation.grasp_objects = None
    d = metrics["grasp_distilled"]
    assert (
        d["teacher"] == {"grasp_angles": "turned", "grasp_symmetric": True}
        and d["steps"] == cfg.grasp_distill_steps
    )
    v = d["validation"]
    assert v["teacher"]["grasp_auc"] == pytest.approx(
        metrics["validation_heads"]["grasp_auc"], abs=1e-6
    )
    assert (
        v["auc_diff"]["low"] <= v["auc_diff"]["diff"] <= v["auc_diff"]["high"]
        and v["resampled"] == "objects"
    )
    assert v["auc_diff"]["diff"] == pytest.approx(
        v["student"]["grasp_auc"] - v["teacher"]["grasp_auc"]
    )
    assert (
        0 <= v["map_mean_abs_diff"] < 0.1
        and 0 <= v["best_angle_same"] <= v["best_angle_within_one_bin"] <= 1
    )
    plain = model_metrics(
        train(tiny_data, cfg.replace(grasp_distill_steps=0)).model,
        cfg.replace(grasp_distill_steps=0),
        result.stats,
        None,
        tiny_data,
    )
    assert "grasp_distilled" not in plain
