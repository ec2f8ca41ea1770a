"""Streaming training data: a job's snapshot is an index read in pages; its images are fetched and
decoded per batch (in loader processes), so memory stays flat however large the snapshot."""

import hashlib
import json
import subprocess
import sys
import uuid
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import torch
from sqlalchemy import insert

from curiosity.service.config import Settings
from curiosity.service.jobs.presets import make_config
from curiosity.service.storage.blobs import LocalBlobStore
from curiosity.service.storage.db import Database
from curiosity.service.storage.tables import (
    Blob,
    Interaction,
    InteractionImage,
    Job,
    JobRecord,
    Object,
    Robot,
)
from curiosity.workers.data.store import is_validation, load_training_data, stream_training_data
from curiosity.workers.train import train
from tests.workers.conftest import TINY

NOW = datetime(2026, 12, 12, tzinfo=timezone.utc)


def make_snapshot(
    root: Path,
    *,
    views: int,
    grasps: int = 0,
    pushes: int = 0,
    pokes: int = 0,
    side: int = 64,
    seed: int = 0,
    objects: list[str] | None = None,
    arrival: int | None = None,
) -> tuple[Settings, str]:
    """A SQLite database and a blob directory under `root` holding these records (two views per
    views record, flat colours with a rectangle: cheap to encode) of `objects` in turn (default 37
    objects, about one in ten of them in the validation split), and a job whose snapshot holds
    them all; (settings, job id). The records are a function of the counts and `seed`; `arrival`
    shuffles the order they are stored in (their seq), as robots sending at once would."""
    objects = objects or [f"o-{k}" for k in range(37)]
    settings = Settings(data_dir=root)
    db, store = Database(settings), LocalBlobStore(root / "blobs", fsync=False)
    rng = np.random.default_rng(seed)
    blobs, links, records = {}, [], []

    def image() -> str:
        img = np.full((side, side, 3), rng.integers(0, 255, 3), np.uint8)
        x, y = rng.integers(0, side // 2, 2)
        img[y : y + side // 3, x : x + side // 3] = rng.integers(0, 255, 3)
        data = cv2.imencode(".png", img)[1].tobytes()
        sha = hashlib.sha256(data).hexdigest()
        if sha not in blobs:
            store.put(sha, data)
            blobs[sha] = {
                "sha256": sha,
                "size": len(data),
                "content_type": "image/png",
                "width": side,
                "height": side,
                "created_at": NOW,
            }
        return sha

    kinds = ["views"] * views + ["grasp"] * grasps + ["push"] * pushes + ["poke"] * pokes
    ids = np.random.default_rng([seed, 1]).integers(0, 2**63, len(kinds))
    seqs = np.arange(1, len(kinds) + 1)
    if arrival is not None:
        seqs = np.random.default_rng(arrival).permutation(seqs)
    for n, kind in enumerate(kinds, start=1):
        seq, rid = int(seqs[n - 1]), str(uuid.UUID(int=int(ids[n - 1])))
        rec = {
            "seq": seq,
            "id": rid,
            "kind": kind,
            "robot_id": "r",
            "object_id": objects[n % len(objects)],
            "captured_at": NOW,
            "received_at": NOW,
            "meta": {},
            "content_hash": hashlib.sha256(rid.encode()).hexdigest(),
        }
        if kind == "grasp":
            rec |= {
                "u": side / 2,
                "v": side / 2,
                "theta_deg": 30.0,
                "success": bool(n % 2),
                "angle_bin": 3,
            }
        elif kind == "push":
            rec |= {
                "x_start": 0.1,
                "y_start": 0.0,
                "x_final": 0.2,
                "y_final": float(n % 5) / 10,
                "z_height": 0.02,
            }
        elif kind == "poke":
            rec |= {
                "poke_series": [[0, 0], [1, 1]],
                "poke_slope": float(n % 3),
                "poke_intercept": 0.5,
            }
        records.append(rec)
        roles = {"views": ["view", "view"], "push": ["image_before", "image_after"]}.get(
            kind, ["image"]
        )
        links += [
            {"interaction_seq": seq, "position": k, "role": role, "sha256": image()}
            for k, role in enumerate(roles)
        ]
    job_id = str(uuid.uuid4())
    with db.session() as s:
        s.execute(insert(Robot), [{"id": "r", "first_seen": NOW}])
        s.execute(insert(Object), [{"id": o, "first_seen": NOW} for o in objects])
        s.execute(insert(Blob), list(blobs.values()))
        s.execute(insert(Interaction), sorted(records, key=lambda r: r["seq"]))  # as they arrived
        s.execute(insert(InteractionImage), links)
        s.add(Job(id=job_id, kind="train", status="running", config={}))
        s.flush()
        s.execute(
            insert(JobRecord), [{"job_id": job_id, "interaction_seq": r["seq"]} for r in records]
        )
        s.commit()
    db.dispose()
    return settings, job_id


def test_a_streamed_snapshot_trains_exactly_as_its_arrays(tmp_path):
    """The same snapshot as arrays in memory and as a stream (pages of 7 records, two loader
    processes, a cache too small to hold it): the same trained weights, bit for bit."""
    settings, job_id = make_snapshot(tmp_path, views=20, grasps=16, pushes=12, pokes=12)
    cfg = make_config("cpu", **TINY).replace(
        tasks=["grasp", "push", "poke", "identity", "autoencoder"],
        augment=("grasp", "identity"),
        stage1_iters=3,
        stage2_cycles=4,
    )
    db, store = Database(settings), LocalBlobStore(tmp_path / "blobs", fsync=False)
    with db.read() as s:
        arrays, val_a = load_training_data(s, store, job_id, cfg)
    with db.read() as s:
        stream, val_s = stream_training_data(
            s,
            job_id,
            cfg,
            lambda: LocalBlobStore(tmp_path / "blobs"),
            page=7,
            cache_bytes=40 * cfg.input_size**2 * 3,
        )
    db.dispose()
    assert stream.counts() == arrays.counts() and stream.counts()["grasp"] > 0
    assert val_s.counts() == val_a.counts()
    a = train(arrays, cfg)
    b = train(stream, cfg, loader_workers=2)
    for (name, x), y in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        assert torch.equal(x, y), name
    assert stream.fetched == 0  # every image was fetched and decoded in the loader processes
    # resumed from a checkpoint of the streamed run: the same again (nothing of the loader is in it)
    ckpts = []
    train(stream, cfg, on_checkpoint=lambda blob, info: ckpts.append(blob))
    c = train(stream, cfg, resume=ckpts[4], loader_workers=1)
    assert all(
        torch.equal(x, y)
        for x, y in zip(a.model.state_dict().values(), c.model.state_dict().values())
    )


# Run in a fresh process, so that its peak RSS is the training's own: the peak of the training
# process and (once it has ended) of its loader process.
MEASURE = """
import json, resource, sys
import torch
torch.set_num_threads(1)
from curiosity.service.jobs.presets import make_config
from curiosity.service.storage.blobs import LocalBlobStore
from curiosity.service.storage.db import Database
from curiosity.service.config import Settings
from curiosity.workers.data.store import is_validation, load_training_data, stream_training_data
from curiosity.workers.train import train
root, job_id, mode, cfg = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
cfg = make_config("cpu", **cfg)
db = Database(Settings(data_dir=root))
store = lambda: LocalBlobStore(root + "/blobs", fsync=False)
with db.read() as s:
    if mode == "stream":
        data, _ = stream_training_data(s, job_id, cfg, store, page=200, cache_bytes=8 << 20)
    else:
        data, _ = load_training_data(s, store(), job_id, cfg)
train(data, cfg, loader_workers=1 if mode == "stream" else 0)
# this process's own high-water mark: ru_maxrss would keep the parent's (pytest's) across exec
peak = next(int(l.split()[1]) << 10 for l in open("/proc/self/status") if l.startswith("VmHWM:"))
child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss << 10
print(json.dumps({"training": peak, "loader": child}))
"""


def _peaks(root: Path, job_id: str, mode: str, cfg: dict) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", MEASURE, str(root), job_id, mode, json.dumps(cfg)],
        check=True,
        capture_output=True,
        text=True,
        cwd=Path(__file__).parents[2],
        timeout=240,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_memory_stays_flat_when_the_snapshot_is_several_times_the_budget(tmp_path):
    """The same training on a snapshot of 40 views records and on one of 800: 1,600 images (64 px
    stored, cheap to make) at 227 px, 247 MB as the network's inputs, nearly four times the budget
    of 64 MB. Streamed, the training process and its loader process each peak less than the budget
    above what the small snapshot costs (the fixed cost of torch, the model, the loader); the arrays
    path, on the same snapshot, peaks at twice the inputs above it (identity's arrays and the
    auto-encoder's): so the test can fail."""
    budget = 64 << 20
    cfg = {
        **TINY,
        "input_size": 227,
        "conv1_stride": 4,
        "grasp_patch_px": 227,
        "batch_size": 8,
        "tasks": ["identity"],
        "augment": [],
        "stage1_iters": 0,
        "stage2_cycles": 6,
        "checkpoint_every": 1000,
    }
    training = [
        o for o in (f"o-{k}" for k in range(60)) if not is_validation(o)
    ]  # the split is capped apart
    _, small = make_snapshot(tmp_path / "small", views=40, objects=training)
    _, big = make_snapshot(tmp_path / "big", views=800, objects=training)
    inputs = 1600 * 227 * 227 * 3
    assert inputs > 3.5 * budget
    base = _peaks(tmp_path / "small", small, "stream", cfg)
    streamed = _peaks(tmp_path / "big", big, "stream", cfg)
    grown = {k: streamed[k] - base[k] for k in base}
    assert grown["training"] < budget and grown["loader"] < budget, (grown, base)
    arrays = _peaks(tmp_path / "big", big, "arrays", cfg)
    assert arrays["training"] - base["training"] > 1.8 * inputs, (arrays, base)
