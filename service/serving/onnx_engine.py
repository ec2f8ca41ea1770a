"""Serving a trained model with ONNX Runtime: fc7 embeddings and dense grasp maps.

The API process never imports torch: a model is its two verified ONNX files and their metadata.
`Engine` is one loaded model; swapping the served model is replacing the engine a request takes
at its start, so requests in flight finish on the model they began with."""

from dataclasses import dataclass

import numpy as np
import onnxruntime as ort

from curiosity.service import preprocess
from curiosity.service.errors import InvalidInput
from curiosity.service.preprocess import ANGLE_BINS
from curiosity.service.serving.model_meta import ModelMeta

TOP_GRASPS = 5
# A turned grasp head (docs/design.md, "Network") runs one network pass per angle bin it is asked
# for, all at once: memory grows with bins x pixels (7.8 GB for all 18 of a 1920x1080 image at the
# cpu preset). So a large image is asked a few bins at a time, about this many pixels a run (a
# head asked four ways, `grasp_symmetric`, runs four passes a bin: a quarter of the bins a run).
TURNED_PIXELS_PER_RUN = 2_000_000


def _session(data: bytes, threads: int) -> ort.InferenceSession:
    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = threads
    # Idle runtime threads sleep instead of spinning: in a server, requests (decoding, HTTP)
    # need the cores between runs, and spinning threads took them
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(data, sess_options=options, providers=["CPUExecutionProvider"])


def _meta(session: ort.InferenceSession) -> ModelMeta:
    return ModelMeta.from_props(session.get_modelmeta().custom_metadata_map)


@dataclass
class Engine:
    model_id: str
    embed_session: ort.InferenceSession
    grasp_session: ort.InferenceSession
    meta: ModelMeta

    @classmethod
    def from_bytes(
        cls, model_id: str, embed_onnx: bytes, grasp_onnx: bytes, threads: int = 0
    ) -> "Engine":
        embed = _session(embed_onnx, threads)
        return cls(model_id, embed, _session(grasp_onnx, threads), _meta(embed))

    @classmethod
    def of_model(cls, model_id: str, artifacts: dict, blobs, threads: int = 0) -> "Engine":
        """The engine of a stored model: the two ONNX files its artifacts
        name, read from `blobs`."""
        return cls.from_bytes(
            model_id,
            blobs.get(artifacts["embed.onnx"]),
            blobs.get(artifacts["grasp.onnx"]),
            threads,
        )

    @property
    def input_size(self) -> int:
        return self.meta.input_size

    @property
    def dim(self) -> int:
        assert self.meta.embed_dim is not None, "the engine's metadata is embed.onnx's"
        return int(self.meta.embed_dim)

    def network_input(self, image_rgb: np.ndarray) -> np.ndarray:
        """One image -> the embed network's input (3, S, S) float32, as in training."""
        return preprocess.normalize(preprocess.to_input(image_rgb, self.input_size))

    def embed_inputs(self, inputs: np.ndarray) -> np.ndarray:
        """(N, 3, S, S) -> (N, dim) fc7."""
        return self.embed_session.run(None, {self.embed_session.get_inputs()[0].name: inputs})[0]

    def _grasp_probabilities(self, x: np.ndarray) -> np.ndarray:
        """(1, 3, H, W) normalized at network scale -> (18, H', W')."""
        if self.meta.grasp_angles == "bins":
            return self.grasp_session.run(None, {"image": x})[0][0]
        passes = 4 if self.meta.grasp_symmetric else 1
        per_run = max(
            1, min(ANGLE_BINS, TURNED_PIXELS_PER_RUN // (passes * x.shape[2] * x.shape[3]))
        )
        runs = [np.arange(b, min(b + per_run, ANGLE_BINS)) for b in range(0, ANGLE_BINS, per_run)]
        return np.concatenate(
            [self.grasp_session.run(None, {"image": x, "bins": bins})[0][0] for bins in runs]
        )

    def graspmap(self, image_rgb: np.ndarray) -> dict:
        """The 18-angle success map over the whole image, in the request image's pixels."""
        patch_px, size = self.meta.grasp_patch_px, self.input_size
        scale = size / patch_px  # training crops patch_px source pixels to `size`
        h, w = image_rgb.shape[:2]
        if min(h, w) < patch_px:
            raise InvalidInput(
                f"image: {w}x{h} is smaller than one grasp patch ({int(patch_px)} px)",
                field="image",
            )
        scaled = preprocess.resize(image_rgb, (round(w * scale), round(h * scale)))
        x = preprocess.normalize(scaled)[None]
        probs = self._grasp_probabilities(x)  # (18, H', W')
        stride, offset = self.meta.stride / scale, self.meta.offset / scale
        angles = [float(a) for a in self.meta.angles_deg]
        flat = np.argsort(-probs, axis=None, kind="stable")[
            :TOP_GRASPS
        ]  # ties: the first cell, as argmax
        top = []
        for a, i, j in zip(*np.unravel_index(flat, probs.shape)):
            top.append(
                {
                    "u": offset + stride * j,
                    "v": offset + stride * i,
                    "theta_deg": angles[a],
                    "p": float(probs[a, i, j]),
                }
            )
        return {
            "model_id": self.model_id,
            "angles_deg": angles,
            "stride": stride,
            "offset": offset,
            "shape": list(probs.shape),
            "probabilities": probs,
            "best": top[0],
            "top": top,
        }


def answered(result: dict) -> dict:
    """A grasp map as `/graspmap` answers it (REST and gRPC): its probabilities rounded to 5 places
    and flat, row-major over `shape`; a map policy that reads this chooses as a
    robot over the wire does."""
    return {**result, "probabilities": np.round(result["probabilities"], 5).ravel()}
