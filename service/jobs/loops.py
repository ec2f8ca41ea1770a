"""The curiosity loop as a job (POST /jobs/loop): its setting, checked before it is queued, and the
rule that decides whether a round's model is served (docs/design.md, "Fine-tuning, policies and
rounds"). The worker's side is curiosity.workers.loop; `curiosity loop` starts one on its own
service and prints what it finds.

Round 0 collects `grasps_per_round` grasps with the random sampler and trains the grasp task;
each later round collects as many with `policy` through the served model's grasp map, fine-tunes
from that model on every grasp stored so far, and serves the new model only if its validation
grasp AUC did not fall below its source's on the same grasps (`promotion`). After each round
the served model grasps the held-out objects greedily (`heldout_grasps` episodes)."""

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy.orm import Session

from curiosity.service.errors import InvalidInput, invalid
from curiosity.service.jobs.lifecycle import ACTIVE, TrainJobIn
from curiosity.service.jobs.presets import check_preset
from curiosity.service.storage.tables import Job

# what a round trains unless the body says otherwise: the cpu preset's stage 1 on grasps alone
DEFAULT_TRAIN = {"stage1_iters": 250, "stage2_cycles": 0}
# a round's training job: these are the loop's to set, not the body's
FIXED_TRAIN = ("tasks", "init_from_model", "evaluate", "name", "seed", "preset")


class LoopJobIn(BaseModel):
    """POST /jobs/loop. Every field is optional."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    rounds: int = Field(
        4, ge=1, le=50, description="Rounds in all, round 0 (random grasps) included"
    )
    grasps_per_round: int = Field(
        300, ge=4, le=20_000, description="Grasps the simulated robot collects a round"
    )
    policy: Literal["curious", "greedy", "random"] = Field(
        "curious",
        description="How rounds after the first choose grasps from the served map: curious (the "
        "prediction nearest 0.5), greedy (the highest), random (the sampler: a control)",
    )
    explore: float | None = Field(
        None,
        ge=0.0,
        le=1.0,
        description="The map policy's exploration share (null: its default, 10% greedy, 0 curious)",
    )
    heldout_grasps: int = Field(
        300,
        ge=4,
        le=5_000,
        description="Grasp episodes on the held-out objects that measure "
        "each round's served model (round robin over 250)",
    )
    candidates: bool = Field(
        False,
        description="Also measure each round's own model on the held-out objects, "
        "promoted or not (the learning curve apart from the promotion rule)",
    )
    preset: str = Field("cpu", max_length=32)
    seed: int = Field(
        0, ge=0, le=2**31 - 1, description="Of the collection and of every round's training"
    )
    train: dict[str, Any] = Field(
        default_factory=lambda: dict(DEFAULT_TRAIN),
        description=(
            "Fields of POST /jobs/train for every round's training job (its tasks are grasp alone; "
            "the loop sets init_from_model, seed and preset)"
        ),
    )
    continue_from: str | None = Field(
        None,
        max_length=36,
        description=(
            "A loop job of the same setting whose finished rounds this one goes on from (more "
            "rounds, or after it failed)"
        ),
    )
    name: str = Field("", max_length=128)

    def resume_key(self) -> dict:
        """What a loop goes on from another's rounds only if it shares (the policy is checked per
        round: round 0 is random whatever the policy)."""
        return {
            "grasps_per_round": self.grasps_per_round,
            "heldout_grasps": self.heldout_grasps,
            "preset": self.preset,
            "train": self.train,
            "seed": self.seed,
            "explore": self.explore,
        }


def parse_loop_config(session: Session, body: dict[str, Any]) -> dict[str, Any]:
    """The job config of a POST /jobs/loop body: 422 naming the field for a bad one."""
    try:
        spec = LoopJobIn.model_validate(body)
    except ValidationError as e:
        raise invalid(e, "body") from None
    check_preset(spec.preset)
    for name in FIXED_TRAIN:
        if name in spec.train:
            raise InvalidInput(
                f"train.{name}: the loop sets it for every round", field=f"train.{name}"
            )
    try:
        TrainJobIn.model_validate({**spec.train, "preset": spec.preset, "tasks": ["grasp"]})
    except ValidationError as e:
        errors = [
            {"field": f"train.{err['field']}", "message": err["message"]}
            for err in invalid(e).errors
        ]
        raise InvalidInput(
            "; ".join(f"{err['field']}: {err['message']}" for err in errors),
            field=errors[0]["field"],
            errors=errors,
        ) from None
    if spec.continue_from is not None:
        _check_continue_from(session, spec)
    return spec.model_dump()


def _check_continue_from(session: Session, spec: LoopJobIn) -> None:
    source = session.get(Job, spec.continue_from)
    if source is None or source.kind != "loop":
        raise InvalidInput(
            f"continue_from: no loop job with id {spec.continue_from}", field="continue_from"
        )
    if source.status in ACTIVE:
        raise InvalidInput(
            f"continue_from: loop job {source.id} is {source.status}: cancel it or "
            "wait for its end",
            field="continue_from",
        )
    theirs = LoopJobIn.model_validate(source.config)
    if theirs.resume_key() != spec.resume_key():
        raise InvalidInput(
            f"continue_from: loop job {source.id} has another setting ({theirs.resume_key()})",
            field="continue_from",
        )
    if theirs.policy != spec.policy and theirs.rounds > 1:
        raise InvalidInput(
            f"continue_from: loop job {source.id} collected with {theirs.policy}, not "
            f"{spec.policy}",
            field="continue_from",
        )


def promotion(round_: int, auc: float | None, source_auc: float | None) -> tuple[bool, str]:
    """Whether a round's model is served, and why in words. Round 0's is (nothing is served by the
    loop yet); later ones only when their validation grasp AUC is at least their source's on the
    same grasps. An AUC that cannot be measured (validation grasps of one outcome) keeps the served
    model: no regression is not shown."""
    if round_ == 0:
        return True, "the first model (nothing served yet)"
    if auc is None or source_auc is None:
        return (
            False,
            "validation AUC undefined (too few validation grasps, or all of one outcome): kept "
            "the served model",
        )
    if auc >= source_auc:
        return True, f"validation AUC {auc:.3f} >= {source_auc:.3f} (its source's, same grasps)"
    return (
        False,
        f"validation AUC fell: {auc:.3f} < {source_auc:.3f} (its source's, same grasps): kept the "
        "served model",
    )
