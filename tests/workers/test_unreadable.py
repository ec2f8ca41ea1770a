"""Training and evaluation read stored images back: a record one of whose images is missing from
the blob folder or no longer decodes is left out whole and named (id, kind, reason), and the rest
trains; an image that goes bad after the job's index was made is trained as grey, never fatal."""

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import selectinload

from curiosity.service.jobs.presets import make_config
from curiosity.service.storage.blobs import LocalBlobStore
from curiosity.service.storage.db import Database
from curiosity.service.storage.tables import Interaction
from curiosity.workers.data.store import (
    eval_data,
    is_validation,
    stream_training_data,
    training_data,
)
from tests.service.serving.test_gallery import is_reason, spoil
from tests.workers.conftest import TINY
from tests.workers.test_dataset import CFG, _records
from tests.workers.test_streaming import make_snapshot


def test_a_streamed_snapshot_leaves_out_records_whose_images_cannot_be_read(tmp_path):
    settings, job_id = make_snapshot(tmp_path, views=30, grasps=12)
    db, store = Database(settings), LocalBlobStore(tmp_path / "blobs", fsync=False)
    with db.read() as session:
        rows = session.scalars(select(Interaction).options(selectinload(Interaction.images))).all()
        training = [r for r in rows if not is_validation(r.object_id)]
        views = [r for r in training if r.kind == "views"]
        grasps = [r for r in training if r.kind == "grasp"]
        held = next(r for r in rows if is_validation(r.object_id))
        bad = {
            views[0].id: (views[0].images[1].sha256, "corrupt"),
            grasps[0].id: (grasps[0].images[0].sha256, "missing"),
            held.id: (held.images[0].sha256, "corrupt"),
        }  # a validation record too
    for sha, how in bad.values():
        spoil(store, sha, how)
    cfg = make_config("cpu", **TINY)
    skipped: list[dict] = []
    with db.read() as session:
        data, _ = stream_training_data(session, job_id, cfg, lambda: store, skipped, page=7)
    assert sorted(s["id"] for s in skipped) == sorted(bad)
    assert all(
        is_reason(s["reason"], *bad[s["id"]]) and s["image"] == bad[s["id"]][0] for s in skipped
    )
    assert (
        data.n("identity_images") == 2 * (len(views) - 1)
        and data.n("grasp_patches") == len(grasps) - 1
    )

    # gone after the index was made (every batch is fixed ahead): that image trains as grey
    later = views[1].images[0].sha256
    spoil(store, later, "corrupt")
    images = data.images("identity_images", np.arange(data.n("identity_images")))
    grey = [k for k in range(len(images)) if (images[k] == 128).all()]
    assert [data.keys["identity_images"][k].decode() for k in grey] == [later]  # the rest as stored
    db.dispose()


def test_the_arrays_path_and_evaluation_leave_out_a_record_whose_image_does_not_decode():
    rows, blobs = _records(["box-001", "box-002", "mug-001"])
    views = [r for r in rows if r.kind == "views"]
    blobs[views[1].images[2].sha256] = b"\x89PNG\r\n\x1a\n not an image"
    skipped: list[dict] = []
    ev = eval_data(views, blobs, CFG, skipped)
    assert ev.images.shape == (8, 57, 57, 3) and ev.object_ids.tolist() == [0] * 4 + [1] * 4
    assert [s["id"] for s in skipped] == [views[1].id]
    assert is_reason(skipped[0]["reason"], views[1].images[2].sha256, "corrupt")

    skipped = []
    train, val = training_data(rows, blobs, CFG, skipped)
    assert [s["id"] for s in skipped] == [views[1].id]
    assert (train.n("identity_images") + val.n("identity_images")) == 8
