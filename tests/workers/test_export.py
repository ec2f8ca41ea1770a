import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from curiosity.service import preprocess
from curiosity.service.serving.model_meta import ModelMeta
from curiosity.workers.export import ExportVerificationError, export_models
from curiosity.workers.network import build_model, grasp_geometry
from tests.workers.conftest import GRASP_HEADS


@pytest.fixture(scope="module", params=list(GRASP_HEADS))
def exported(tiny_cfg, request):
    cfg = tiny_cfg.replace(**GRASP_HEADS[request.param])
    model = build_model(cfg)
    files, figures = export_models(
        model, cfg, {"model_id": "m-1", "job_id": "j-1", "dataset_snapshot": "s-1"}
    )
    return cfg, model, files, figures


def test_export_verifies_parity(exported):
    _cfg, _, files, fig = exported
    assert fig["embed_ort_vs_torch"] <= 1e-4
    assert fig["grasp_ort_vs_torch"] <= 1e-4 and fig["grasp_dense_vs_patches"] <= 1e-4
    for blob in files.values():
        onnx.checker.check_model(onnx.load_from_string(blob))


def test_metadata(exported):
    cfg, _, files, _ = exported
    for blob in files.values():
        meta = {p.key: p.value for p in onnx.load_from_string(blob).metadata_props}
        assert (
            meta["model_id"] == "m-1"
            and meta["preset"] == "cpu"
            and meta["dataset_snapshot"] == "s-1"
        )
        assert int(meta["input_size"]) == cfg.input_size
        assert json.loads(meta["normalisation"])["mean"] == list(preprocess.MEAN)
        assert int(meta["stride"]) == grasp_geometry(cfg)["stride"] == 8
        assert float(meta["offset"]) == (cfg.input_size - 1) / 2
        assert (
            meta["grasp_angles"] == cfg.grasp_angles
            and json.loads(meta["grasp_symmetric"]) == cfg.grasp_symmetric
        )
        typed = ModelMeta.from_props(
            meta
        )  # what the engine reads: the same object the export wrote
        assert (
            typed.to_props() == meta
            and typed.input_size == cfg.input_size
            and typed.model_id == "m-1"
        )


def test_onnx_runs_at_other_sizes(exported):
    cfg, _, files, _ = exported
    S, st = cfg.input_size, 8
    embed = ort.InferenceSession(files["embed.onnx"], providers=["CPUExecutionProvider"])
    x = preprocess.normalize(np.zeros((5, S, S, 3), np.uint8))
    assert embed.run(None, {"images": x})[0].shape == (5, 256)
    grasp = ort.InferenceSession(files["grasp.onnx"], providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    every = (
        {"bins": np.arange(18)} if cfg.grasp_angles == "turned" else {}
    )  # a turned head is asked which bins
    for n, h, w in [(1, S, S), (1, S + 40, S + 17), (2, 120, 90)]:
        x = preprocess.normalize(rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8))
        p = grasp.run(None, {"image": x, **every})[0]
        assert p.shape == (n, 18, (h - S) // st + 1, (w - S) // st + 1)
        assert ((p >= 0) & (p <= 1)).all()
        assert (
            np.abs(p[-1] - grasp.run(None, {"image": x[-1:], **every})[0][0]).max() < 1e-5
        )  # images do not mix


def test_the_engine_asks_a_turned_head_a_few_bins_at_a_time_on_a_large_image(tiny_cfg, monkeypatch):
    from curiosity.service.serving import onnx_engine

    cfg = tiny_cfg.replace(grasp_angles="turned")  # the paper's head answers every bin in one pass
    files, _ = export_models(build_model(cfg), cfg)
    engine = onnx_engine.Engine.from_bytes("m-1", files["embed.onnx"], files["grasp.onnx"])
    rgb = np.random.default_rng(1).integers(0, 256, (180, 240, 3), dtype=np.uint8)
    whole = engine.graspmap(rgb)["probabilities"]
    monkeypatch.setattr(onnx_engine, "TURNED_PIXELS_PER_RUN", 1)  # one bin a run: 18 runs
    np.testing.assert_allclose(
        engine.graspmap(rgb)["probabilities"], whole, atol=1e-5
    )  # batching: float rounding
    assert whole.shape[0] == 18


class _ImageMeanNorm(torch.nn.Module):
    def forward(self, x):
        return x - x.mean((2, 3), keepdim=True)


def test_non_local_network_fails_verification_with_figures(tiny_cfg):
    model = build_model(tiny_cfg)
    model.root.lrn = _ImageMeanNorm()  # depends on the whole image: the dense map != its patches
    with pytest.raises(ExportVerificationError) as err:
        export_models(model, tiny_cfg)
    assert err.value.figures["grasp_dense_vs_patches"] > 1e-4
    assert "grasp_dense_vs_patches" in str(err.value)
