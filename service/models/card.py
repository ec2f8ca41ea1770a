"""A model card: what a model is, what it learnt from, how well it does against its baselines (with
the intervals the evaluation stored) and what it does not do, in Markdown. Served at
GET /models/{id}/card and logged with the model to an experiment tracker (workers/tracking.py);
written from the model row and its training job alone, so every model has one."""

from curiosity.service.models import verdicts
from curiosity.service.storage.tables import Job, TrainedModel
from curiosity.service.timestamps import iso

CONFIG_SHOWN = (
    "preset",
    "tasks",
    "seed",
    "stage1_iters",
    "stage2_cycles",
    "batch_size",
    "input_size",
    "width",
    "conv1_stride",
    "grasp_angles",
    "colour_jitter",
)
LIMITS = [
    "Trained on a simulated robot's interactions (PyBullet objects on a randomised table); figures "
    "on other images are the transfer figures below, where a transfer set was configured.",
    "Retrieval features carry colour: under a change of the light's colour the gain over random "
    'weights shrinks (docs/benchmarks.md, "Transfer: household objects from outside the world").',
    "Figures are measured on held-out objects the model never trained on, one training run: a "
    "figure inside its interval's noise is no evidence either way.",
]


def _fig(x) -> str:
    return f"{x:.3f}" if verdicts.finite(x) else "—"


def model_card(model: TrainedModel, job: Job | None) -> str:
    metrics = verdicts.marked(model.metrics or {})
    cfg = model.config or {}
    prov = metrics.get("provenance") or {}
    lines = [
        f"# Model card: {model.name or 'unnamed'} (`{model.id}`)",
        "",
        f"- Preset `{model.preset}`; created {iso(model.created_at)}; "
        f"{'served since ' + iso(model.promoted_at) if model.promoted_at else 'not promoted'}.",
        f"- Training job: `{model.job_id}`."
        if model.job_id
        else "- No training job (stored directly).",
        "- Network: an AlexNet-style root shared by a grasp head (conv4), a siamese push head "
        "(conv3), a poke head (fc6) and an identity embedding (fc7), after Pinto et al., ECCV "
        "2016; served as two ONNX files (embed.onnx: fc7 features; grasp.onnx: the "
        "dense grasp map).",
        "",
        "## Data",
        "",
    ]
    snapshot = (job.snapshot if job is not None else None) or {}
    if snapshot:
        counts = ", ".join(f"{k} {v}" for k, v in sorted((snapshot.get("counts") or {}).items()))
        lines.append(
            f"- The job's dataset snapshot, fixed at {snapshot.get('taken_at')}: {counts}."
        )
    if prov:
        lines.append(
            f"- Dataset fingerprint `{prov.get('dataset_fingerprint')}` "
            f"({prov.get('records')} records); export it with "
            f"`curiosity export --snapshot {model.job_id}`."
        )
    if (init := metrics.get("init_from_model")) and init.get("model_id"):
        lines.append(f"- Fine-tuned from model `{init['model_id']}`.")
    lines += ["", "## Config", "", "| field | value |", "|---|---|"]
    lines += [f"| {k} | {cfg[k]} |" for k in CONFIG_SHOWN if k in cfg]
    lines += ["", "## Figures", ""]
    said = metrics.get("verdicts") or {}
    if said:
        lines += [
            "Paired differences against each baseline on the held-out objects, 95% intervals "
            "resampling objects:",
            "",
        ]
        lines += [f"- {sentence}" for sentence in said.values()]
    else:
        lines.append(
            "- Not evaluated on held-out objects (the job ran without evaluation, or "
            "there were none)."
        )
    heads = metrics.get("validation_heads") or {}
    if "grasp_auc" in heads:
        lines.append(
            f"- Grasp head on {heads.get('grasp_n')} validation grasps: AUC "
            f"{_fig(heads.get('grasp_auc'))}, balanced accuracy "
            f"{_fig(heads.get('grasp_balanced_accuracy'))}."
        )
    transfer = metrics.get("transfer") or {}
    if transfer.get("available"):
        lines.append(
            "- Transfer: evaluated on the configured transfer set (objects from outside the "
            "simulator); its tables are in the model's metrics (`transfer`)."
        )
    elif transfer:
        lines.append(f"- Transfer: no figure ({transfer.get('reason')}).")
    lines += ["", "## Known limits", "", *[f"- {limit}" for limit in LIMITS]]
    if skipped := metrics.get("skipped_tasks"):
        lines.append(
            f"- Tasks left out of training for want of data: {', '.join(map(str, skipped))}."
        )
    lines += ["", "## Provenance", "", "| input | value |", "|---|---|"]
    lines += [
        f"| {k} | `{prov[k]}` |"
        for k in ("recipe", "weights_sha256", "code_version", "torch", "onnxruntime", "cpu")
        if k in prov
    ]
    return "\n".join(lines) + "\n"
