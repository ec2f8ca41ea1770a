"""The model registry: trained models, their tables and artifacts, and which one is served. Every
write of a model row goes through here (workers record models, galleries and analyses with it).

A model's provenance (what its weights are a function of: the dataset fingerprint, the config and
seed, the thread count, the code and library versions, and `recipe`, a hash of all of those) is
kept in its metrics JSON under "provenance" and answered as a field of its own; models of one
recipe must have the same weights, and `reproducibility` says whether they do."""

import logging
import uuid
from typing import Any

from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from curiosity.service.errors import NotFound
from curiosity.service.storage.db import get_or_404
from curiosity.service.storage.tables import TrainedModel
from curiosity.service.timestamps import Timestamp, utcnow

log = logging.getLogger("curiosity.registry")


def promoted(session: Session) -> TrainedModel | None:
    """The served model: the one promoted last."""
    return session.scalar(
        select(TrainedModel)
        .where(TrainedModel.promoted_at.is_not(None))
        .order_by(TrainedModel.promoted_at.desc())
        .limit(1)
    )


def get_model(session: Session, model_id: str) -> TrainedModel:
    return get_or_404(session, TrainedModel, model_id, "model", field="model_id")


class ModelView(BaseModel):
    """A model as every answer shows it; `config`, `stats`, `artifacts` and `reproducibility` are
    set only for one model in full (GET /models/{id}), and answers leave out what is unset."""

    model_config = ConfigDict(extra="forbid")

    id: str
    job_id: str | None
    name: str | None
    preset: str | None
    created_at: Timestamp | None
    promoted: bool = Field(description="This is the model being served")
    promoted_at: Timestamp | None
    metrics: dict[str, Any] | None = Field(
        description="Evaluation on held-out objects, against the baselines"
    )
    verification: dict[str, Any] | None = Field(
        description="ONNX against torch and against patch-by-patch evaluation"
    )
    gallery: dict[str, Any] | None = Field(description="The retrieval index, once built")
    config: dict[str, Any] | None = Field(None, description="GET /models/{id} only")
    stats: dict[str, Any] | None = Field(None, description="GET /models/{id} only")
    artifacts: dict[str, dict[str, str]] | None = Field(
        None, description="GET /models/{id} only: name -> sha256"
    )
    provenance: dict[str, Any] | None = Field(
        None,
        description="What its weights are a function of: dataset "
        "fingerprint, config, seed, threads, code and library versions, recipe",
    )
    reproducibility: dict[str, Any] | None = Field(
        None,
        description="GET /models/{id} only: the other models of its "
        'recipe and whether their weights are its own ("differs": a bug)',
    )


def to_dict(model: TrainedModel, served_id: str | None, full: bool = False) -> dict:
    in_full = (
        {
            "config": model.config,
            "stats": model.stats,
            "artifacts": {name: {"sha256": key} for name, key in model.artifacts.items()},
        }
        if full
        else {}
    )
    view = ModelView(
        id=model.id,
        job_id=model.job_id,
        name=model.name,
        preset=model.preset,
        created_at=model.created_at,
        promoted=model.id == served_id,
        promoted_at=model.promoted_at,
        verification=model.verification,
        gallery=model.gallery or None,
        metrics={k: v for k, v in (model.metrics or {}).items() if k != "provenance"},
        provenance=provenance(model),
        **in_full,
    )
    return view.model_dump(exclude_unset=True)


def describe(session: Session, model_id: str) -> dict:
    """GET /models/{id}: the model in full, with its reproducibility check."""
    model = get_model(session, model_id)
    served = promoted(session)
    return to_dict(model, served.id if served else None, full=True) | {
        "reproducibility": reproducibility(session, model)
    }


def provenance(model: TrainedModel) -> dict | None:
    return (model.metrics or {}).get("provenance")


def reproducibility(session: Session, model: TrainedModel) -> dict | None:
    """The other models of this one's recipe, by whether their weights are this one's: "reproduced"
    (all the same), "differs" (a bug: training is a function of its recipe), "unique" (no other).
    None for a model stored without provenance."""
    mine = provenance(model) or {}
    if not mine.get("recipe"):
        return None
    recipe = TrainedModel.metrics[("provenance", "recipe")].as_string()
    weights = TrainedModel.metrics[("provenance", "weights_sha256")].as_string()
    others = session.execute(
        select(TrainedModel.id, weights)
        .where(recipe == mine["recipe"], TrainedModel.id != model.id)
        .order_by(TrainedModel.created_at, TrainedModel.id)
    ).all()
    same = [i for i, w in others if w == mine.get("weights_sha256")]
    differ = [i for i, w in others if w != mine.get("weights_sha256")]
    return {
        "status": "differs" if differ else "reproduced" if same else "unique",
        "recipe": mine["recipe"],
        "same_weights": same,
        "other_weights": differ,
    }


def list_models(session: Session) -> dict:
    served = promoted(session)
    served_id = served.id if served else None
    rows = session.scalars(select(TrainedModel).order_by(TrainedModel.created_at.desc()))
    return {"items": [to_dict(m, served_id) for m in rows], "promoted": served_id}


def promote(session: Session, model_id: str, commit: bool = True) -> TrainedModel:
    """Mark the model served; committed unless `commit` is False (its index job commits with it)."""
    model = get_model(session, model_id)
    if not model.artifacts.get("embed.onnx") or not model.artifacts.get("grasp.onnx"):
        raise NotFound(f"model {model_id} has no exported ONNX files to serve", field="model_id")
    model.promoted_at = utcnow()
    if commit:
        session.commit()
    return model


def artifact_key(model: TrainedModel, name: str) -> str:
    key = model.artifacts.get(name) or (
        {"checkpoint.pt": model.checkpoint} if name == "checkpoint.pt" else {}
    ).get(name)
    if not key:
        raise NotFound(
            f"model {model.id} has no artifact {name!r} (it has {', '.join(model.artifacts)})",
            field="name",
        )
    return key


def model_id_for_job(job_id: str) -> str:
    """One model per training job, whatever happens: a job resumed after its model was stored
    finds it under the same id."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"curiosity:job:{job_id}"))


def add_model(session: Session, **fields) -> TrainedModel:
    """Store a model; an error in the log when another model of its recipe has other weights."""
    model = TrainedModel(**fields)
    session.add(model)
    session.commit()
    check = reproducibility(session, model)
    if check and check["status"] == "differs":
        log.error(
            "model %s: not reproducible: models %s of the same recipe %s (dataset, config, seed, "
            "threads, code and library versions) have other weights",
            model.id,
            ", ".join(check["other_weights"]),
            check["recipe"],
        )
    return model


def update_model(session: Session, model_id: str, **fields) -> TrainedModel:
    """Set fields of a stored model (its metrics, gallery or analysis) and commit."""
    model = get_model(session, model_id)
    for name, value in fields.items():
        setattr(model, name, value)
    session.commit()
    return model
