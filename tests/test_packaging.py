"""What `pip install` puts into site-packages: one top-level package, `curiosity`, holding every
folder of the tree (pyproject.toml's package-dir mapping), with the dashboard's static
files beside its code."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel_files(tmp_path_factory) -> list[str]:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(out),
            str(ROOT),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = out.glob("curiosity-*.whl")
    return zipfile.ZipFile(wheel).namelist()


def test_the_only_top_level_package_is_curiosity(wheel_files):
    top = {
        name.split("/")[0]
        for name in wheel_files
        if not name.split("/")[0].endswith((".dist-info", ".data"))
    }
    assert top == {"curiosity"}


def test_every_folder_is_installed_under_the_namespace(wheel_files):
    for module in (
        "curiosity/v1/ingest_pb2.py",
        "curiosity/service/api/app.py",
        "curiosity/workers/train.py",
        "curiosity/cli/main.py",
        "curiosity/robot/client.py",
        "curiosity/robot/sim/world.py",
        "curiosity/service/dashboard/index.html",
        "curiosity/service/dashboard/app.js",
    ):
        assert module in wheel_files
    # every module of the tree is in the wheel: a new subpackage missing from
    # pyproject.toml fails here
    for folder in ("service", "workers", "cli", "robot"):
        for path in (ROOT / folder).rglob("*.py"):
            assert f"curiosity/{path.relative_to(ROOT).as_posix()}" in wheel_files, path
