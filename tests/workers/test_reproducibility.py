"""A model is a function of its data, its config, its seed and its thread count: the same records
in another arrival order train to the same bytes, a resumed run keeps the threads it began with,
and a model row records its provenance, flagged when one of the same recipe has other weights."""

import logging
import uuid
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import psycopg
import pytest

from curiosity.service.config import Settings
from curiosity.service.jobs.presets import make_config
from curiosity.service.models import registry
from curiosity.service.storage.blobs import LocalBlobStore
from curiosity.service.storage.db import Database
from curiosity.workers.data.store import eval_data, snapshot_order, stream_training_data
from curiosity.workers.export import export_models
from curiosity.workers.provenance import provenance
from curiosity.workers.train import train, weights_sha256
from tests.conftest import PG_ADMIN_URL
from tests.workers.conftest import TINY
from tests.workers.test_dataset import _records
from tests.workers.test_streaming import make_snapshot

# every random draw on: augmentation of every task that has one, identity's pairs, the auto-encoder
CFG = make_config("cpu", **TINY).replace(
    tasks=("grasp", "push", "poke", "identity", "autoencoder"),
    augment=("grasp", "poke", "identity", "autoencoder"),
    stage2_cycles=4,
)
COUNTS = {"views": 16, "grasps": 12, "pushes": 8, "pokes": 8}


def _job(root, **kw):
    """A snapshot's fingerprint and what a training job makes of it:
    checkpoint bytes, ONNX files."""
    settings, job_id = make_snapshot(root, **COUNTS, **kw)
    db = Database(settings)
    with db.read() as s:
        data, _ = stream_training_data(
            s, job_id, CFG, lambda: LocalBlobStore(root / "blobs"), page=5
        )
        _, fingerprint = snapshot_order(s, job_id)
    db.dispose()
    result = train(data, CFG)
    files, _ = export_models(result.model, CFG, {"model_id": "m", "job_id": "j"})
    return fingerprint, result.checkpoint, files


def test_the_same_records_in_another_arrival_order_train_to_the_same_bytes(tmp_path):
    fp_a, checkpoint_a, files_a = _job(tmp_path / "a")
    fp_b, checkpoint_b, files_b = _job(
        tmp_path / "b", arrival=1
    )  # the same records, stored in a shuffled order
    assert fp_a == fp_b
    assert checkpoint_a == checkpoint_b
    assert files_a == files_b  # embed.onnx and grasp.onnx, byte for byte
    fp_c, checkpoint_c, _ = _job(
        tmp_path / "c", seed=1
    )  # other records: another fingerprint, another model
    assert fp_c != fp_a and checkpoint_c != checkpoint_a


def test_held_out_objects_are_numbered_whatever_order_their_records_came_in():
    rows, blobs = _records(["mug-001", "box-002", "box-001"])
    views = [r for r in rows if r.kind == "views"]
    a, b = eval_data(views, blobs, CFG), eval_data(views[::-1], blobs, CFG)
    for name in ("images", "object_ids", "categories", "views"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), (
            name
        )  # the bootstrap draws objects by number


def test_a_resumed_run_keeps_the_thread_count_it_began_with(tiny_data):
    """The thread count changes how float sums are split, so a run resumed on a host set to other
    threads takes its checkpoint's: it equals the uninterrupted run bit for bit."""
    cfg = make_config("cpu", **TINY).replace(tasks=("grasp", "push", "identity"), threads=1)
    ckpts = []
    full = train(tiny_data, cfg, on_checkpoint=lambda blob, info: ckpts.append(blob))
    resumed = train(tiny_data, cfg.replace(threads=2), resume=ckpts[4])
    assert resumed.config.threads == full.config.threads == 1
    assert resumed.checkpoint == full.checkpoint


def _model(session, model_id: str, weights: str, fingerprint: str = "f" * 64) -> None:
    cfg = make_config("cpu", **TINY)
    registry.add_model(
        session,
        id=model_id,
        preset="cpu",
        config=cfg.to_dict(),
        metrics={"provenance": provenance(cfg, fingerprint, 40, weights)},
    )


@pytest.fixture(params=["sqlite", "postgres"])
def db(request, tmp_path):
    """An empty, migrated database on each backend (the registry reads inside the JSON column)."""
    name = f"curiosity_test_{uuid.uuid4().hex[:12]}"
    if request.param == "postgres":
        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
    url = (
        f"sqlite:///{tmp_path}/curiosity.db"
        if request.param == "sqlite"
        else f"{PG_ADMIN_URL.rsplit('/', 1)[0]}/{name}"
    )
    database = Database(Settings(data_dir=tmp_path, database_url=url, auto_migrate=True))
    yield database
    database.dispose()
    if request.param == "postgres":
        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def test_models_of_one_recipe_with_other_weights_are_flagged(db, caplog):
    with db.session() as s:
        _model(s, "m-1", "a" * 64)
        assert registry.describe(s, "m-1")["reproducibility"]["status"] == "unique"
        _model(s, "m-2", "a" * 64)
        _model(s, "m-3", "a" * 64, fingerprint="e" * 64)  # other data: another recipe
        assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
        with caplog.at_level(logging.ERROR, logger="curiosity.registry"):
            _model(s, "m-4", "b" * 64)  # the same recipe, other weights: a bug, said in the log
        assert "m-4: not reproducible" in caplog.text and "m-1, m-2" in caplog.text
        shown = {m: registry.describe(s, m) for m in ("m-1", "m-3", "m-4")}
    assert shown["m-1"]["reproducibility"] | {"recipe": None} == {
        "status": "differs",
        "recipe": None,
        "same_weights": ["m-2"],
        "other_weights": ["m-4"],
    }
    assert shown["m-3"]["reproducibility"]["status"] == "unique"
    assert shown["m-4"]["reproducibility"]["other_weights"] == ["m-1", "m-2"]
    p = shown["m-4"]["provenance"]
    assert (
        p["dataset_fingerprint"] == "f" * 64
        and p["seed"] == 0
        and p["threads"] == 1
        and p["weights_sha256"] == "b" * 64
    )
    assert {"code_version", "torch", "onnxruntime", "config_sha256", "recipe"} <= set(p)
    assert "provenance" not in shown["m-4"]["metrics"]  # its own field, not an evaluation figure


def test_the_weights_hash_is_of_the_values_only(tiny_cfg):
    import torch

    from curiosity.workers.network import build_model

    a, b = build_model(tiny_cfg), build_model(tiny_cfg).to(memory_format=torch.contiguous_format)
    assert weights_sha256(a) == weights_sha256(b)  # another layout in memory, the same weights
    b.root.conv1.bias.data[0] += 1e-7
    assert weights_sha256(a) != weights_sha256(b)


def _without_ids(onnx_file: bytes) -> bytes:
    """An ONNX file less the model and job ids its metadata carries (each job's own)."""
    import onnx

    proto = onnx.load_from_string(onnx_file)
    keep = [p for p in proto.metadata_props if p.key not in ("model_id", "job_id")]
    del proto.metadata_props[:]
    proto.metadata_props.extend(keep)
    return proto.SerializeToString()


def _train_one(srv) -> tuple[dict, dict]:
    """A short training job on a live service: its model and the model's files."""
    from tests.support import AUTH, wait_job

    with srv.client() as c:
        r = c.post(
            "/jobs/train",
            json={
                "preset": "tiny",
                "stage1_iters": 2,
                "stage2_cycles": 2,
                "batch_size": 4,
                "grasp_distill_steps": 2,
                "evaluate": False,
            },
            headers=AUTH,
        )
        job = wait_job(c, r.json()["job_id"])
        assert job["status"] == "succeeded", job["error"]
        model = c.get(f"/models/{job['model_id']}", headers=AUTH).json()
        return model, {
            name: c.get(f"/models/{model['id']}/artifacts/{name}", headers=AUTH).content
            for name in ("checkpoint.pt", "embed.onnx", "grasp.onnx")
        }


def test_records_sent_over_rest_and_over_grpc_in_other_orders_train_to_the_same_model(tmp_path):
    """Two services, each with its worker: the same records sent to one over REST, to the other over
    a gRPC stream in the reverse order. A training job on each makes the same model: one dataset
    fingerprint and recipe, the same weights, the same checkpoint bytes, and ONNX files that differ
    only in the model and job ids they carry."""
    from curiosity.v1 import ingest_pb2 as pb
    from tests.support import Server, grpc_stream, record, rest_post, to_proto

    records = [record(["grasp", "push", "poke", "views"][k % 4], seed=k) for k in range(24)]
    env = {"CURIOSITY_TRAIN_THREADS": "1"}  # the same on both hosts (the default is the preset's)
    services = [Server(tmp_path / "rest", env), Server(tmp_path / "grpc", env)]
    with ThreadPoolExecutor(2) as pool:  # the two at once: each job trains on one core
        try:
            list(pool.map(Server.start, services))
            with services[0].client() as c:
                assert all(rest_post(c, rec, images).status_code == 201 for rec, images in records)
            acks = grpc_stream(
                services[1].grpc_target,
                [to_proto(rec, images) for rec, images in reversed(records)],
            )
            assert [a.status for a in acks] == [pb.Ack.CREATED] * len(records)
            models = list(pool.map(_train_one, services))
        finally:
            list(pool.map(Server.stop, services))
    (a, files_a), (b, files_b) = models
    assert a["id"] != b["id"]
    for key in ("dataset_fingerprint", "records", "threads", "recipe", "weights_sha256"):
        assert a["provenance"][key] == b["provenance"][key], key
    assert a["provenance"]["records"] == len(records) and a["provenance"]["threads"] == 1
    assert files_a["checkpoint.pt"] == files_b["checkpoint.pt"]
    for name in ("embed.onnx", "grasp.onnx"):
        assert files_a[name] != files_b[name]  # each carries its own model's id
        assert _without_ids(files_a[name]) == _without_ids(files_b[name]), name
