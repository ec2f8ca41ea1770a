"""Data already stored can be put right: training skips (and reports) records whose derived values
or images are unusable instead of failing, and an admin quarantines or deletes a record (REST and
CLI) so that no later snapshot holds it."""

import os
import sqlite3
import subprocess
import sys

from curiosity.service.storage.blobs import LocalBlobStore
from tests.service.jobs.test_jobs import TINY, seed_records
from tests.support import AUTH, Server, wait_job


def cli(srv: Server, *args: str) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "curiosity.cli", *args, "--data-dir", str(srv.data_dir)],
        env={**os.environ, **srv.env},
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.strip().splitlines()[-1]


def test_unusable_records_are_skipped_and_quarantined_or_deleted_ones_are_in_no_snapshot(tmp_path):
    srv = Server(tmp_path, {}).start()
    try:
        with srv.client() as client:
            seed_records(client)
            items = client.get("/interactions?limit=100", headers=AUTH).json()["items"]
            by_kind = {
                kind: [i for i in items if i["kind"] == kind and i["meta"].get("split") != "eval"]
                for kind in ("grasp", "push", "poke", "views")
            }
            # put wrong after the fact: a poke line no float32 holds, a grasp whose image is gone
            bad_poke, lost_grasp = by_kind["poke"][0]["id"], by_kind["grasp"][0]["id"]
            with sqlite3.connect(tmp_path / "curiosity.db") as db:
                db.execute("UPDATE interactions SET poke_slope = 1e292 WHERE id = ?", (bad_poke,))
            lost_image = by_kind["grasp"][0]["images"][0]["sha256"]
            LocalBlobStore(tmp_path / "blobs").delete(lost_image)

            quarantined, deleted = by_kind["push"][0]["id"], by_kind["views"][0]["id"]
            ingest_key = cli(srv, "keys", "create", "--scopes", "ingest", "--name", "robot")
            r = client.post(
                f"/interactions/{quarantined}/quarantine",
                json={"reason": "arm slipped"},
                headers={"Authorization": f"Bearer {ingest_key}"},
            )
            assert r.status_code == 403  # admin only
            r = client.post(
                f"/interactions/{quarantined}/quarantine",
                json={"reason": "arm slipped"},
                headers=AUTH,
            )
            assert r.status_code == 200 and r.json()["quarantined_at"]
            assert client.get(f"/interactions/{quarantined}", headers=AUTH).json()["quarantined_at"]
            assert "deleted" in cli(srv, "records", "delete", deleted)
            assert client.get(f"/interactions/{deleted}", headers=AUTH).status_code == 404
            assert client.delete(f"/interactions/{deleted}", headers=AUTH).status_code == 404

            r = client.post("/jobs/train", json={**TINY, "evaluate": False}, headers=AUTH)
            job = wait_job(client, r.json()["job_id"])
            assert job["status"] == "succeeded", job["error"]
            assert job["snapshot"]["counts"] == {"grasp": 6, "push": 5, "poke": 6, "views": 5}
            events = client.get(f"/jobs/{job['id']}/events", headers=AUTH, timeout=30).text
            assert "skipped 2 unusable records" in events
            assert f"{bad_poke} (poke: poke_slope is out of range" in events
            assert (
                f"{lost_grasp} (grasp: its image {lost_image[:12]} cannot be read from "
                "the blob store" in events
            )

            assert "quarantined" in cli(
                srv, "records", "quarantine", by_kind["grasp"][1]["id"], "--reason", "blurred"
            )
            r = client.post("/jobs/train", json={**TINY, "evaluate": False}, headers=AUTH)
            job = wait_job(client, r.json()["job_id"])
            assert job["snapshot"]["counts"] == {"grasp": 5, "push": 5, "poke": 6, "views": 5}
    finally:
        srv.stop()
