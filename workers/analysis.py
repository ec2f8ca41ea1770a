"""The paper's Section 4.1 for one model: what its conv4 and conv5 units respond to, and which
stored images its conv5 features call similar. Computed by a worker job, stored with the model,
read by the dashboard."""

import numpy as np
import torch
import torch.nn.functional as F
from sqlalchemy import select
from sqlalchemy.orm import Session

from curiosity.service import preprocess
from curiosity.service.interactions.stored import Unreadable, read_image, skip_note
from curiosity.service.jobs.presets import TrainConfig
from curiosity.service.storage.blobs import BlobStore
from curiosity.service.storage.tables import Interaction, InteractionImage, TrainedModel
from curiosity.workers.train import load_model

UNITS_PER_LAYER = 6
TOP_IMAGES = 6
QUERIES = 6
NEIGHBORS = 5


def receptive_fields(cfg: TrainConfig) -> dict[str, tuple[int, int]]:
    """(receptive field side, stride) in input pixels of conv4 and conv5 (all
    convolutions valid)."""
    rf, jump = 11, cfg.conv1_stride
    rf, jump = rf + 2 * jump, jump * 2  # pool1
    rf += 4 * jump  # conv2
    rf, jump = rf + 2 * jump, jump * 2  # pool2
    rf += 2 * jump  # conv3
    out = {}
    for layer in ("conv4", "conv5"):
        rf += 2 * jump
        out[layer] = (rf, jump)
    return out


@torch.no_grad()
def _maps(model, x: torch.Tensor) -> dict[str, torch.Tensor]:
    conv4 = model.root(x, upto="conv4")["conv4"]
    return {"conv4": conv4, "conv5": F.relu(model.root.conv5(conv4))}


def analyse(
    session: Session,
    blobs: BlobStore,
    row: TrainedModel,
    limit: int = 400,
    progress=lambda p: None,
    skipped: list | None = None,
) -> dict:
    """Images that cannot be read are left out, their records noted in `skipped`."""
    model, cfg, _ = load_model(blobs.get(row.checkpoint))
    model.eval()
    size = cfg.input_size
    found = session.execute(
        select(InteractionImage.sha256, Interaction.meta, Interaction.id, Interaction.kind)
        .join(Interaction, Interaction.seq == InteractionImage.interaction_seq)
        .where(InteractionImage.role.in_(["view", "image_before", "image"]))
        .order_by(Interaction.seq)
        .limit(limit)
    ).all()
    images, originals = [], []
    for r in found:
        try:
            originals.append(read_image(blobs, r.sha256))
            images.append(r)
        except Unreadable as e:
            if skipped is not None:
                skipped.append(skip_note(r.id, r.kind, e))
    if not images:
        raise ValueError("no stored images to analyse" + (" that can be read" if found else ""))
    shas = [r.sha256 for r in images]
    batch = torch.from_numpy(
        preprocess.normalize(np.stack([preprocess.to_input(im, size) for im in originals]))
    )
    maps = {"conv4": [], "conv5": []}
    for start in range(0, len(batch), 32):
        for layer, m in _maps(model, batch[start : start + 32]).items():
            maps[layer].append(m)
        progress(0.8 * min(1.0, (start + 32) / len(batch)))
    maps = {k: torch.cat(v) for k, v in maps.items()}
    fields = receptive_fields(cfg)

    units = []
    for layer, m in maps.items():
        n, c, h, w = m.shape
        peak, where = m.flatten(2).max(2)  # (N, C): each unit's strongest response in each image
        chosen = torch.argsort(peak.std(0), descending=True)[
            :UNITS_PER_LAYER
        ]  # the most selective units
        rf, jump = fields[layer]
        for unit in chosen.tolist():
            top = torch.argsort(peak[:, unit], descending=True)[:TOP_IMAGES].tolist()
            entries = []
            for i in top:
                y, x = divmod(int(where[i, unit]), w)
                oh, ow = originals[i].shape[:2]
                sx, sy = ow / size, oh / size  # the box in the stored image's pixels
                box = [
                    x * jump * sx,
                    y * jump * sy,
                    min(size, x * jump + rf) * sx,
                    min(size, y * jump + rf) * sy,
                ]
                entries.append(
                    {
                        "sha256": shas[i],
                        "box": [round(b, 1) for b in box],
                        "activation": float(peak[i, unit]),
                    }
                )
            units.append({"layer": layer, "unit": unit, "receptive_field": rf, "top": entries})

    # conv5 neighbours: queries are held-out views where there are any, else the first images
    feats = F.normalize(F.adaptive_max_pool2d(maps["conv5"], 2).flatten(1), dim=1)
    held_out = [i for i, r in enumerate(images) if (r.meta or {}).get("split") == "eval"]
    queries = (held_out or list(range(len(shas))))[:: max(1, len(held_out or shas) // QUERIES)][
        :QUERIES
    ]
    neighbors = []
    for q in queries:
        scores = feats @ feats[q]
        scores[q] = -2.0  # not itself
        best = torch.argsort(scores, descending=True)[:NEIGHBORS].tolist()
        neighbors.append(
            {
                "query_sha256": shas[q],
                "neighbors": [{"sha256": shas[i], "score": float(scores[i])} for i in best],
            }
        )
    progress(1.0)
    return {"units": units, "neighbors": neighbors, "images_considered": len(shas)}
