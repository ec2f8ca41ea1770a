"""InferenceService: Embed, Retrieve and GraspMap over gRPC, through the same functions as REST."""

import logging

import grpc
import numpy as np

from curiosity.service.errors import InternalError, InvalidInput, ProblemError
from curiosity.service.rpc.auth import authorize
from curiosity.service.serving import answers
from curiosity.service.storage.faults import storage_problem
from curiosity.v1 import inference_pb2 as pb
from curiosity.v1 import inference_pb2_grpc as pbg

CODES = {
    422: grpc.StatusCode.INVALID_ARGUMENT,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    404: grpc.StatusCode.NOT_FOUND,
    503: grpc.StatusCode.UNAVAILABLE,
    507: grpc.StatusCode.RESOURCE_EXHAUSTED,
    500: grpc.StatusCode.INTERNAL,
}


log = logging.getLogger("curiosity.rpc")


def _grasp(g: dict) -> pb.Grasp2D:
    return pb.Grasp2D(u=g["u"], v=g["v"], theta_deg=g["theta_deg"], p=g["p"])


class InferenceServicer(pbg.InferenceServiceServicer):
    def __init__(self, keys, models, settings):
        self.keys, self.models, self.settings = keys, models, settings

    async def _call(self, context, fn):
        await authorize(context, self.keys, "infer")
        try:
            return await fn()
        except ProblemError as e:
            await context.abort(CODES.get(e.status, grpc.StatusCode.INVALID_ARGUMENT), e.detail)
        except Exception as e:  # noqa: BLE001  (named, without its text: that goes to the log)
            named = storage_problem(e) or InternalError("an internal error (logged)")
            if named.status == 500:
                log.exception("gRPC inference failed")
            await context.abort(CODES[named.status], named.detail)

    async def Embed(self, request, context):
        async def run():
            if not request.images:
                raise InvalidInput("images: at least one image is required", field="images")
            if len(request.images) > self.settings.embed_max_images:
                raise InvalidInput(
                    f"images: at most {self.settings.embed_max_images}", field="images"
                )
            out = await answers.embed(
                self.models, list(request.images), normalize=request.normalize
            )
            return pb.EmbedResponse(
                model_id=out["model_id"],
                dim=out["dim"],
                embeddings=[pb.Embedding(values=v) for v in out["embeddings"]],
            )

        return await self._call(context, run)

    async def Retrieve(self, request, context):
        async def run():
            which = request.WhichOneof("query")
            if which is None:
                raise InvalidInput("query: send an image or an embedding", field="query")
            query = (
                {"image": request.image}
                if which == "image"
                else {"embedding": list(request.embedding.values)}
            )
            f = request.filter
            out = await answers.retrieve(
                self.models,
                **query,
                k=request.k or 10,
                max_k=self.settings.max_k,
                exclude_self=request.exclude_self,
                exclude_interaction_id=request.exclude_interaction_id or None,
                min_score=request.min_score if request.HasField("min_score") else None,
                filters={
                    "object_id": f.object_id,
                    "kind": f.kind,
                    "robot_id": f.robot_id,
                    "split": f.split,
                    "category": f.category,
                },
            )
            return pb.RetrieveResponse(
                model_id=out["model_id"],
                neighbors=[
                    pb.Neighbor(
                        interaction_id=n["interaction_id"],
                        object_id=n["object_id"] or "",
                        sha256=n["sha256"],
                        score=n["score"],
                        kind=n.get("kind") or "",
                        robot_id=n.get("robot_id") or "",
                        split=n.get("split") or "",
                        category=n.get("category") or "",
                    )
                    for n in out["neighbors"]
                ],
            )

        return await self._call(context, run)

    async def GraspMap(self, request, context):
        async def run():
            if not request.image:
                raise InvalidInput("image: required", field="image")
            out = await answers.graspmap(self.models, request.image)
            return pb.GraspMapResponse(
                model_id=out["model_id"],
                angles_deg=out["angles_deg"],
                stride=out["stride"],
                offset=out["offset"],
                shape=out["shape"],
                probabilities=np.asarray(out["probabilities"], np.float32).ravel().tolist(),
                best=_grasp(out["best"]),
                top=[_grasp(g) for g in out["top"]],
            )

        return await self._call(context, run)
