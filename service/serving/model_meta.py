"""What an exported model says of itself, typed: written into both ONNX files' metadata by the
export (workers/export.py) and read back by the engine that serves them (onnx_engine.py), so the
two sides share one definition instead of string keys. In the files each value is a string: text
as it is, anything else as JSON (what `onnx` metadata_props hold)."""

import json
from typing import Any

from pydantic import BaseModel, ConfigDict


class ModelMeta(BaseModel):
    # other keys (model_id, job_id, dataset_snapshot, what a caller adds) are kept as they came
    model_config = ConfigDict(extra="allow", frozen=True)

    preset: str
    input_size: int
    conv1_stride: int
    width: float
    normalisation: dict[str, Any]  # scale, mean, std, layout of the network's input
    stride: int  # grasp map: network-scale pixels between cells, and the first cell's centre
    offset: float
    patch: int
    angles_deg: list[int | float]
    grasp_patch_px: int | float  # source pixels a grasp patch covers (scaled to input_size)
    grasp_angles: str = (
        "bins"  # what grasp.onnx answers: bins (18 outputs, one pass) or turned (a `bins` input)
    )
    grasp_symmetric: bool = False
    grasp_distilled: dict[str, Any] | None = None  # the teacher a distilled student learnt from
    embed_dim: int | None = None  # embed.onnx only
    output: str = ""

    def to_props(self) -> dict[str, str]:
        return {
            k: v if isinstance(v, str) else json.dumps(v)
            for k, v in self.model_dump(exclude_none=True).items()
        }

    @classmethod
    def from_props(cls, props: dict[str, str]) -> "ModelMeta":
        values = {}
        for key, value in props.items():
            try:
                values[key] = json.loads(value)
            except ValueError:
                values[key] = value
        for key in (
            "preset",
            "grasp_angles",
            "output",
        ):  # text that may look like JSON ("null", a number)
            if key in props:
                values[key] = props[key]
        return cls.model_validate(values)
