"""The robot SDK as its own distribution (scripts/build_sdk.py): its wheel holds the SDK and the
protos only, and a fresh environment with nothing but that wheel and its four dependencies sends
records to a live server over REST and gRPC, with none of the server's packages installed."""

import json
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

from tests.support import ADMIN_KEY, AUTH, NO_WORKER, Server

ROOT = Path(__file__).resolve().parents[1]
SERVER_ONLY = (
    "fastapi",
    "uvicorn",
    "sqlalchemy",
    "celery",
    "onnxruntime",
    "faiss",
    "torch",
    "cv2",
    "numpy",
    "boto3",
)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sdk")
    done = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "build_sdk.py"), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return Path(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def sdk_python(wheel, tmp_path_factory) -> Path:
    """A fresh virtual environment with the SDK's wheel and what pip resolves
    for it, nothing else."""
    venv = tmp_path_factory.mktemp("sdk-venv")
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    done = subprocess.run(
        [str(python), "-m", "pip", "install", "-q", str(wheel)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return python


def test_the_wheel_holds_the_sdk_and_the_protos_only(wheel):
    names = [n for n in zipfile.ZipFile(wheel).namelist() if ".dist-info/" not in n]
    assert {n.split("/")[1] for n in names if n.count("/") >= 2} == {"robot", "v1"}
    for module in (
        "curiosity/robot/client.py",
        "curiosity/robot/spool.py",
        "curiosity/robot/transports.py",
        "curiosity/robot/policy.py",
        "curiosity/v1/ingest_pb2_grpc.py",
        "curiosity/robot/sim/world.py",
    ):
        assert module in names
    metadata = (
        zipfile.ZipFile(wheel)
        .read(next(n for n in zipfile.ZipFile(wheel).namelist() if n.endswith("METADATA")))
        .decode()
    )
    required = sorted(
        line.split(":", 1)[1].split(";")[0].strip().split(">")[0].split("=")[0]
        for line in metadata.splitlines()
        if line.startswith("Requires-Dist:") and "extra ==" not in line
    )
    assert required == ["grpcio", "httpx", "protobuf", "tenacity"]


@pytest.mark.timeout(900)
def test_a_fresh_environment_sends_records_with_the_sdk_alone(sdk_python, tmp_path):
    srv = Server(tmp_path / "server", NO_WORKER).start()
    try:
        script = textwrap.dedent(f"""
            import importlib.util, json, sys, tempfile
            from curiosity.robot import Client, Grasp, Image, Record
            png = bytes.fromhex({(ROOT / "docs" / "examples" / "grasp.png").read_bytes().hex()!r})
            ids = []
            for grpc_target in (None, {srv.grpc_target!r}):
                with Client(
                    {srv.url!r}, {ADMIN_KEY!r}, grpc_target=grpc_target,
                    spool_dir=tempfile.mkdtemp(),
                ) as c:
                    rec = Record(
                        "grasp", "sdk-arm", [Image("image", png)], Grasp(64, 64, 30.0, True),
                        object_id="mug",
                    )
                    c.submit(rec)
                    c.flush()
                    ids.append(rec.id)
            print(json.dumps({{"ids": ids, "server_packages": [m for m in {SERVER_ONLY!r}
                                                              if importlib.util.find_spec(m)]}}))
            """)
        done = subprocess.run(
            [str(sdk_python), "-c", script],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=tmp_path,
        )  # not the checkout: only what is installed
        assert done.returncode == 0, done.stderr[-3000:]
        out = json.loads(done.stdout.strip().splitlines()[-1])
        assert out["server_packages"] == []
        with srv.client() as client:
            for record_id in out["ids"]:  # one over REST, one over gRPC
                stored = client.get(f"/interactions/{record_id}", headers=AUTH)
                assert stored.status_code == 200 and stored.json()["robot_id"] == "sdk-arm"
    finally:
        srv.stop()
