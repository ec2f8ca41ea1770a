"""`curiosity export` and `curiosity import` on both backends: the dataset out as Hugging Face
parquet and WebDataset shards, loaded by `datasets` and `webdataset` themselves, and back in through
the robots' ingest path, the same records and image bytes after the round trip."""

import json
import os
import subprocess
import sys
import uuid
from datetime import datetime, timezone

import httpx
import numpy as np
import psycopg
import pytest

from tests.conftest import PG_ADMIN_URL
from tests.support import ADMIN_KEY, AUTH, Server, png, record, rest_post, settings_of

CLI = [sys.executable, "-m", "curiosity.cli"]


def run(args: list[str], env: dict, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(
        [*CLI, *args], env={**os.environ, **env}, capture_output=True, text=True, timeout=240
    )
    if check:
        assert done.returncode == 0, done.stderr[-3000:]
    return done


def summary_of(done: subprocess.CompletedProcess) -> dict:
    return json.loads(done.stdout.strip().splitlines()[-1])


def server_env(server) -> dict:
    return {"CURIOSITY_DATA_DIR": str(server.data_dir), **server.env}


def noise_png(side: int, seed: int) -> bytes:
    import cv2

    img = np.random.default_rng(seed).integers(0, 256, (side, side, 3), dtype=np.uint8)
    return cv2.imencode(".png", img)[1].tobytes()


@pytest.fixture(scope="module")
def stored(server):
    """Records of every kind, two of them held-out views with a category and material."""
    with httpx.Client(base_url=server.url, timeout=30) as c:
        for kind in ("grasp", "push", "poke", "views"):
            for i in range(5):
                rec, images = record(kind, seed=i)
                rec["robot_id"] = "exchange-robot"
                assert rest_post(c, rec, images).status_code in (200, 201)
        for i in range(2):
            rec, images = record("views", seed=100 + i)
            rec["robot_id"] = "exchange-robot"
            rec["meta"] = {"split": "eval", "category": "mug", "material": "ceramic"}
            assert rest_post(c, rec, images).status_code in (200, 201)
    return 22


@pytest.fixture(scope="module")
def empty_server(tmp_path_factory, server):
    """A second server on the same kind of backend, with nothing stored: where an
    export goes back in."""
    env = dict(server.env)
    name = None
    if "CURIOSITY_DATABASE_URL" in env:
        name = f"curiosity_test_{uuid.uuid4().hex[:12]}"
        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        env["CURIOSITY_DATABASE_URL"] = f"{PG_ADMIN_URL.rsplit('/', 1)[0]}/{name}"
        env["CURIOSITY_BLOB_URL"] = env["CURIOSITY_BLOB_URL"] + "-second"
        run(["db", "upgrade"], env)
    srv = Server(tmp_path_factory.mktemp("empty"), env).start()
    yield srv
    srv.stop()
    if name:
        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def out_for(server, tmp_path, name: str) -> str:
    """A folder on the embedded default, an S3 prefix beside the server's
    blobs on PostgreSQL + S3."""
    url = server.env.get("CURIOSITY_BLOB_URL")
    return (
        str(tmp_path / name)
        if url is None
        else f"{url.rsplit('/', 1)[0]}/exports-{uuid.uuid4().hex[:8]}/{name}"
    )


def data_files(summary: dict) -> dict[str, str]:
    """name -> sha256 of every file but the card (which names where its records came from)."""
    return {f["name"]: f["sha256"] for f in summary["files"] if f["name"] != "README.md"}


def test_round_trip_gives_the_same_records_and_image_bytes(server, empty_server, stored, tmp_path):
    robot = ["--robot", "exchange-robot"]
    first = {
        fmt: summary_of(
            run(
                ["export", "--format", fmt, "--out", out_for(server, tmp_path, fmt), *robot],
                server_env(server),
            )
        )
        for fmt in ("hf", "webdataset")
    }
    assert first["hf"]["records"] == stored
    assert first["hf"]["counts"]["views"] == {"train": 4, "validation": 1, "eval": 2}
    assert first["hf"]["fingerprint"] == first["webdataset"]["fingerprint"]

    into = ["--server", empty_server.url, "--key", ADMIN_KEY]
    loaded = summary_of(
        run(["import", first["hf"]["location"], "--format", "hf", *into], server_env(server))
    )
    assert sum(loaded["stored"].values()) == stored and loaded["bad"] == 0
    again = summary_of(
        run(
            [
                "import",
                first["webdataset"]["location"],
                "--format",
                "webdataset",
                *into,
                "--grpc",
                empty_server.grpc_target,
            ],
            server_env(server),
        )
    )  # over the gRPC stream
    assert (
        again["stored"] == {} and sum(again["duplicate"].values()) == stored
    )  # the same records, exactly once

    for fmt in ("hf", "webdataset"):
        second = summary_of(
            run(
                [
                    "export",
                    "--format",
                    fmt,
                    "--out",
                    out_for(empty_server, tmp_path, f"{fmt}-2"),
                    *robot,
                ],
                server_env(empty_server),
            )
        )
        assert second["fingerprint"] == first[fmt]["fingerprint"]
        assert data_files(second) == data_files(first[fmt])  # byte for byte


EMBEDDED_ONLY = pytest.mark.parametrize("backend_env", ["sqlite-local"], indirect=True)


@EMBEDDED_ONLY  # the loaders read a folder: the embedded default's export
def test_an_export_loads_with_datasets_and_webdataset(server, stored, tmp_path, blob_store):
    datasets = pytest.importorskip("datasets")
    webdataset = pytest.importorskip("webdataset")
    hf_dir, wds_dir = tmp_path / "hf", tmp_path / "wds"
    run(
        ["export", "--format", "hf", "--out", str(hf_dir), "--robot", "exchange-robot"],
        server_env(server),
    )
    run(
        ["export", "--format", "webdataset", "--out", str(wds_dir), "--robot", "exchange-robot"],
        server_env(server),
    )

    views = datasets.load_dataset(str(hf_dir), "views")  # the card's configs
    assert sorted(views) == ["eval", "train", "validation"]
    held = views["eval"][0]
    assert held["category"] == "mug" and held["material"] == "ceramic" and len(held["views"]) == 3
    assert held["views"][0].size == (64, 48)  # decoded by `datasets` as the Image feature

    grasps = datasets.load_dataset("parquet", data_dir=str(hf_dir / "grasp"))
    row = grasps["train"][0]
    assert row["angle_bin"] == 3 and row["success"] is True and row["theta_deg"] == 30.0
    assert json.loads(row["meta"]) == {"episode": int(json.loads(row["meta"])["episode"])}

    pushes = webdataset.WebDataset(
        sorted(str(p) for p in (wds_dir / "push").glob("*.tar")), shardshuffle=False
    )
    samples = list(pushes)
    assert len(samples) == 5
    for s in samples:
        doc = json.loads(s["json"])
        assert doc["kind"] == "push" and doc["id"] == s["__key__"]
        for im in doc["images"]:
            assert s[im["file"]] == blob_store.get(im["sha256"])  # the stored bytes


def test_a_snapshot_exports_to_the_same_bytes_every_time(server, stored, tmp_path):
    from curiosity.service.jobs import lifecycle
    from curiosity.service.storage.db import Database

    db = Database(settings_of(server.data_dir, server.env))
    with db.session() as session:
        job = lifecycle.create_job(session, kind="train", config={}, owner="admin")
        lifecycle.take_snapshot(session, job.id)
        job_id = job.id
    db.dispose()
    with httpx.Client(base_url=server.url, timeout=30) as c:  # after the snapshot: not in it
        rec, images = record("grasp", seed=999)
        assert rest_post(c, rec, images).status_code in (200, 201)
    runs = [
        summary_of(
            run(
                [
                    "export",
                    "--format",
                    "hf",
                    "--snapshot",
                    job_id,
                    "--out",
                    out_for(server, tmp_path, f"snap-{i}"),
                ],
                server_env(server),
            )
        )
        for i in range(2)
    ]
    assert [f["sha256"] for f in runs[0]["files"]] == [f["sha256"] for f in runs[1]["files"]]
    assert rec["id"] not in json.dumps(runs[0])
    assert runs[0]["records"] == sum(sum(c.values()) for c in runs[0]["counts"].values())

    missing = run(
        [
            "export",
            "--format",
            "hf",
            "--snapshot",
            str(uuid.uuid4()),
            "--out",
            str(tmp_path / "none"),
        ],
        server_env(server),
        check=False,
    )
    assert missing.returncode == 1 and "snapshot: no job with id" in missing.stderr


def test_bad_rows_are_named_and_the_rest_goes_in(server, empty_server, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from curiosity.service.exchange import hf

    good, bad_angle, no_image = (record("grasp", seed=s)[0] for s in (1, 2, 3))
    bad_angle["grasp"]["theta_deg"] = 200.0
    rows = []
    for rec in (good, bad_angle, no_image):
        rows.append(
            {
                "id": rec["id"],
                "robot_id": "importer",
                "object_id": rec["object_id"],
                "captured_at": datetime(2026, 12, 12, 10, tzinfo=timezone.utc),
                "split": "train",
                "category": None,
                "material": None,
                "meta": "{}",
                **rec["grasp"],
                "angle_bin": 0,
                "image": None if rec is no_image else {"bytes": png(seed=7), "path": None},
            }
        )
    (tmp_path / "ds" / "grasp").mkdir(parents=True)
    pq.write_table(
        pa.Table.from_pylist(rows, schema=hf.schema("grasp")),
        tmp_path / "ds" / "grasp" / "train-00000.parquet",
    )

    done = run(
        [
            "import",
            str(tmp_path / "ds"),
            "--format",
            "hf",
            "--server",
            empty_server.url,
            "--key",
            ADMIN_KEY,
        ],
        server_env(server),
        check=False,
    )
    assert done.returncode == 1, done.stderr
    summary = summary_of(done)
    assert summary["stored"] == {"grasp": 1} and summary["bad"] == 2
    named = {(b["row"], b["id"]) for b in summary["bad_rows"]}
    assert named == {(1, bad_angle["id"]), (2, None)}  # the file's rows 1 and 2 (0 went in)
    assert "theta_deg" in done.stderr and "row 1" in done.stderr


@EMBEDDED_ONLY  # the writers stream the same way to any place
def test_memory_does_not_grow_with_the_dataset(server, tmp_path):
    """The export streams: a dataset five times larger takes little more memory, far less than
    its extra bytes."""
    with httpx.Client(base_url=server.url, timeout=60) as c:
        for robot, n in (("mem-small", 8), ("mem-large", 40)):
            for i in range(n):
                rec, _ = record("grasp", seed=i)
                rec["robot_id"] = robot
                assert rest_post(
                    c, rec, [("image", noise_png(384, seed=hash((robot, i)) % 2**32))]
                ).status_code in (200, 201)
    peaks, sizes = {}, {}
    for robot in ("mem-small", "mem-large"):
        code = (
            "import resource, sys; from curiosity.cli.main import app\n"
            "try:\n    app()\nexcept SystemExit:\n    pass\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)"
        )
        done = subprocess.run(
            [
                sys.executable,
                "-c",
                code,
                "export",
                "--format",
                "hf",
                "--robot",
                robot,
                "--shard-mb",
                "2",
                "--out",
                out_for(server, tmp_path, robot),
            ],
            env={**os.environ, **server_env(server)},
            capture_output=True,
            text=True,
            timeout=240,
        )
        assert done.returncode == 0, done.stderr[-2000:]
        peaks[robot] = int(done.stderr.strip().splitlines()[-1]) * 1024
        sizes[robot] = summary_of(done)["bytes"]
    extra_data = sizes["mem-large"] - sizes["mem-small"]
    assert extra_data > 12e6
    assert peaks["mem-large"] - peaks["mem-small"] < 0.4 * extra_data, (peaks, sizes)


def test_an_export_job_stores_its_files_for_download(tmp_path):
    """POST /exports on a server with its worker: the job's result names the files, each downloads,
    and the sweep keeps them."""
    datasets = pytest.importorskip("datasets")
    srv = Server(tmp_path / "data", {}).start()
    try:
        with httpx.Client(base_url=srv.url, headers=AUTH, timeout=60) as c:
            for kind in ("grasp", "views"):
                for i in range(3):
                    assert rest_post(c, *record(kind, seed=i)).status_code in (200, 201)
            assert c.post("/exports", json={"format": "parquet"}).status_code == 422
            r = c.post("/exports", json={"format": "hf", "snapshot": str(uuid.uuid4())})
            assert r.status_code == 404 and "snapshot" in r.json()["detail"]
            r = c.post("/exports", json={"format": "hf", "kinds": ["grasp", "views"]})
            assert (
                r.status_code == 202 and r.headers["location"] == f"/exports/{r.json()['job_id']}"
            )
            job_id = r.json()["job_id"]
            from tests.support import wait_job

            assert wait_job(c, job_id)["status"] == "succeeded"
            job = c.get(f"/exports/{job_id}").json()
            assert (
                job["result"]["counts"]["grasp"]["train"]
                + job["result"]["counts"]["grasp"]["validation"]
                == 3
            )
            folder = tmp_path / "downloaded"
            for f in job["result"]["files"]:
                got = c.get(f"/exports/{job_id}/files/{f['name']}")
                assert got.status_code == 200 and len(got.content) == f["size"]
                (folder / f["name"]).parent.mkdir(parents=True, exist_ok=True)
                (folder / f["name"]).write_bytes(got.content)
            assert c.get(f"/exports/{job_id}/files/nothing.tar").status_code == 404
            assert (
                len(datasets.load_dataset(str(folder), "grasp")["train"])
                + len(datasets.load_dataset(str(folder), "grasp").get("validation", []))
                == 3
            )

        swept = run(
            ["blobs", "sweep", "--grace-s", "0", "--dry-run"],
            {"CURIOSITY_DATA_DIR": str(srv.data_dir)},
        )
        assert swept.stdout.startswith("would remove 0 ")
    finally:
        srv.stop()
