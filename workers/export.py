"""Verified ONNX export: embed.onnx (images -> fc7) and grasp.onnx (image -> dense 18-angle map).

    files, report = export_models(
        model, cfg, meta={"model_id": ..., "job_id": ..., "dataset_snapshot": ...}
    )

Both take float32 NCHW RGB normalized by service/preprocess.normalize ((x/255 - MEAN) / STD).
- embed.onnx: input "images" (N, 3, S, S), S = input_size, dynamic N -> "fc7" (N, D), ReLU'd, not
  L2-normalized (the API normalizes on request).
- grasp.onnx: input "image" (N, 3, H, W), any H, W >= S (a turned head's also "bins", (K,) int64:
  which angle bins to answer) -> "probabilities" (N, 18 or K, H', W') with
  H' = (H - S) // stride + 1 (same for W): probability of success for angle bin a (a * 10
  degrees) of the patch whose top-left is (x, y) = (stride * j, stride * i), i.e. centred at
  (offset + stride * j, offset + stride * i), offset = (S - 1) / 2, in the input's pixels.
  An image that is not a multiple of the stride past S simply leaves its last few rows/cols out.
Verification at export (raises ExportVerificationError with the figures): ONNX Runtime vs torch
within `tol`, and the dense map vs patch-by-patch torch evaluation at the same positions (every bin
of the paper's head; bin 0 of a turned head, whose other bins are read between cells of a turned
image's map, curiosity.workers.network.CuriousNet.grasp_map: their mean difference is
reported, not gated).
"""

from __future__ import annotations

import io
import json
import warnings

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from curiosity.service import preprocess
from curiosity.service.jobs.presets import TrainConfig, distills
from curiosity.service.serving.model_meta import ModelMeta
from curiosity.workers.network import CuriousNet, grasp_geometry

OPSET = 17


class ExportVerificationError(RuntimeError):
    def __init__(self, figures: dict, tol: float):
        super().__init__(
            f"ONNX export verification failed (tolerance {tol}): {json.dumps(figures)}"
        )
        self.figures = figures


class _Embed(nn.Module):
    def __init__(self, model: CuriousNet):
        super().__init__()
        self.model = model

    def forward(self, images):
        return self.model(images)["fc7"]


class _GraspMap(nn.Module):
    def __init__(self, model: CuriousNet):
        super().__init__()
        self.model = model

    def forward(self, image, bins=None):
        return self.model.grasp_map(image, bins)


class _StudentMap(nn.Module):
    def __init__(self, model: CuriousNet):
        super().__init__()
        self.model = model

    def forward(self, image):
        return self.model.student_map(image)


def serves_student(model: CuriousNet, cfg: TrainConfig) -> bool:
    """Whether grasp.onnx is the distilled student's map (the config distils, the model has one)."""
    return distills(cfg) and "grasp_student" in model.heads


def metadata(cfg: TrainConfig, meta: dict | None, student: bool = False) -> ModelMeta:
    g = grasp_geometry(cfg)
    # what grasp.onnx answers: a distilled student is an 18-bin head, asked once
    angles = (
        {
            "grasp_angles": "bins",
            "grasp_symmetric": False,
            "grasp_distilled": {
                "teacher": {
                    "grasp_angles": cfg.grasp_angles,
                    "grasp_symmetric": cfg.grasp_symmetric,
                },
                "steps": cfg.grasp_distill_steps,
            },
        }
        if student
        else {"grasp_angles": cfg.grasp_angles, "grasp_symmetric": cfg.grasp_symmetric}
    )
    base = {
        "preset": cfg.preset,
        "input_size": cfg.input_size,
        "conv1_stride": cfg.conv1_stride,
        "width": cfg.width,
        "normalisation": {
            "scale": 1 / 255,
            "mean": preprocess.MEAN,
            "std": preprocess.STD,
            "layout": "NCHW float32 RGB",
        },
        "stride": g["stride"],
        "offset": g["offset"],
        "patch": g["patch"],
        "angles_deg": [10 * a for a in range(preprocess.ANGLE_BINS)],
        "grasp_patch_px": cfg.grasp_patch_px,
        **angles,
    }
    return ModelMeta.model_validate({**base, **(meta or {})})


def _export(
    module, examples: tuple, buf, in_names: list[str], out_name: str, dynamic: dict
) -> None:
    # dynamo=False: the TorchScript exporter needs no onnxscript and handles dynamic H, W here
    torch.onnx.export(
        module.eval(),
        examples,
        buf,
        input_names=in_names,
        output_names=[out_name],
        dynamic_axes=dynamic,
        opset_version=OPSET,
        dynamo=False,
    )


def _to_onnx(
    module: nn.Module,
    examples: tuple,
    in_names: list[str],
    out_name: str,
    dynamic: dict,
    meta: ModelMeta,
) -> bytes:
    buf = io.BytesIO()
    with (
        warnings.catch_warnings()
    ):  # tracing chatter about Python-side checks in torch's own layers
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        _export(module, examples, buf, in_names, out_name, dynamic)
    proto = onnx.load_from_string(buf.getvalue())
    for k, v in meta.to_props().items():
        proto.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(proto, full_check=True)
    return proto.SerializeToString()


def _session(blob: bytes) -> ort.InferenceSession:
    return ort.InferenceSession(blob, providers=["CPUExecutionProvider"])


@torch.no_grad()
def verify(
    model: CuriousNet, cfg: TrainConfig, embed_blob: bytes, grasp_blob: bytes, seed: int = 0
) -> dict:
    """Figures: max abs differences (ORT vs torch; dense vs patch-by-patch) of the
    map grasp.onnx serves."""
    model.eval()
    S, g = cfg.input_size, grasp_geometry(cfg)
    rng = np.random.default_rng(seed)
    imgs = rng.integers(0, 256, (3, S, S, 3), dtype=np.uint8)
    x = preprocess.normalize(imgs)
    ref = model(torch.from_numpy(x))["fc7"].numpy()
    sess = _session(embed_blob)
    got = np.concatenate([sess.run(None, {"images": x})[0], sess.run(None, {"images": x[:1]})[0]])
    figures = {"embed_ort_vs_torch": float(np.abs(got - np.concatenate([ref, ref[:1]])).max())}
    # a non-square image with a ragged edge (not a whole number of strides past S)
    H, W = S + 2 * g["stride"] + 5, S + 3 * g["stride"] + 9
    img = preprocess.normalize(rng.integers(0, 256, (H, W, 3), dtype=np.uint8))[None]
    student = serves_student(model, cfg)
    served = model.student_map if student else model.grasp_map
    dense_t = served(torch.from_numpy(img)).numpy()
    grasp_sess = _session(grasp_blob)
    turned = cfg.grasp_angles == "turned" and not student
    every = {"bins": np.arange(preprocess.ANGLE_BINS, dtype=np.int64)} if turned else {}
    dense_o = grasp_sess.run(None, {"image": img, **every})[0]
    st = g["stride"]
    patches = np.stack(
        [
            img[0, :, st * i : st * i + S, st * j : st * j + S]
            for i in range(dense_t.shape[2])
            for j in range(dense_t.shape[3])
        ]
    )
    p = served(torch.from_numpy(patches))[:, :, 0, 0].numpy()  # one patch at a time, every bin
    p = p.reshape(dense_t.shape[2], dense_t.shape[3], 18).transpose(2, 0, 1)[None]
    exact = slice(0, 1) if turned else slice(None)  # a turned head: bin 0 (network.grasp_map)
    figures.update(
        {
            "grasp_ort_vs_torch": float(np.abs(dense_o - dense_t).max()),
            "grasp_dense_vs_patches": float(np.abs(dense_o - p)[:, exact].max()),
            "grasp_map_shape": list(dense_o.shape),
            "grasp_test_image": [H, W],
        }
    )
    if turned:  # read between cells, not gated; on this noise image, a worst case
        figures["grasp_turned_bins_vs_patches_mean"] = float(np.abs(dense_o - p)[:, 1:].mean())
        some = np.array(
            [5, 0], np.int64
        )  # a few bins at a time, as the engine asks on a large image
        part = grasp_sess.run(None, {"image": img, "bins": some})[0]
        figures["grasp_some_bins_vs_all"] = float(np.abs(part - dense_o[:, some]).max())
    if dense_o.shape[2:] != ((H - S) // st + 1, (W - S) // st + 1):
        figures["grasp_shape_mismatch"] = True
    return figures


def export_models(
    model: CuriousNet, cfg: TrainConfig, meta: dict | None = None, tol: float = 1e-4
) -> tuple[dict[str, bytes], dict]:
    """-> ({"embed.onnx": bytes, "grasp.onnx": bytes}, verification figures). Raises on failure."""
    model = model.eval()
    student = serves_student(model, cfg)
    md = metadata(cfg, meta, student)
    S = cfg.input_size
    embed = _to_onnx(
        _Embed(model),
        (torch.zeros(2, 3, S, S),),
        ["images"],
        "fc7",
        {"images": {0: "batch"}, "fc7": {0: "batch"}},
        md.model_copy(update={"output": "fc7", "embed_dim": model.root.dims["fc7"]}),
    )
    image = torch.zeros(1, 3, S + 16, S + 32)
    dynamic = {
        "image": {0: "batch", 2: "height", 3: "width"},
        "probabilities": {0: "batch", 2: "map_h", 3: "map_w"},
    }
    if student:  # the distilled head: one pass, every bin
        grasp = _to_onnx(
            _StudentMap(model),
            (image,),
            ["image"],
            "probabilities",
            dynamic,
            md.model_copy(update={"output": "probabilities (N, 18, H', W')"}),
        )
    elif cfg.grasp_angles == "bins":
        grasp = _to_onnx(
            _GraspMap(model),
            (image,),
            ["image"],
            "probabilities",
            dynamic,
            md.model_copy(update={"output": "probabilities (N, 18, H', W')"}),
        )
    else:  # which bins to answer: the engine asks for a few at a time on a large image (memory)
        grasp = _to_onnx(
            _GraspMap(model),
            (image, torch.arange(preprocess.ANGLE_BINS)),
            ["image", "bins"],
            "probabilities",
            {
                **dynamic,
                "bins": {0: "angles"},
                "probabilities": {**dynamic["probabilities"], 1: "angles"},
            },
            md.model_copy(
                update={
                    "output": "probabilities (N, K, H', W') for the K angle bins of `bins` (int64)"
                }
            ),
        )
    figures = verify(model, cfg, embed, grasp)
    worst = max(
        figures["embed_ort_vs_torch"],
        figures["grasp_ort_vs_torch"],
        figures["grasp_dense_vs_patches"],
        figures.get("grasp_some_bins_vs_all", 0.0),
    )
    if not worst <= tol or figures.get("grasp_shape_mismatch"):
        raise ExportVerificationError(figures, tol)
    figures["tolerance"] = tol
    return {"embed.onnx": embed, "grasp.onnx": grasp}, figures
