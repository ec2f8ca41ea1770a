"""Builds the robot SDK's own distribution, `curiosity-robot`: a wheel of curiosity.robot (records,
spool, client, transports, grasp policies) and the generated protos (curiosity.v1) that needs only
httpx, grpcio, protobuf and tenacity, for a robot's computer; the simulated robot and its command
(`curiosity-robot`) in the `sim` extra. Its version and the versions it pins are the project's
own (pyproject.toml), read here, so the two distributions never disagree.

    python scripts/build_sdk.py [--out dist]     # prints the wheel's path as its last line

A robot installs the wheel alone (`pip install curiosity_robot-*.whl`); the server's `curiosity`
holds the same modules, so one environment has one of the two, not both."""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the distribution's one-line description
SUMMARY = "The robot side of Curiosity: records, a spool, REST and gRPC delivery, grasp policies"
BASE = ("httpx", "grpcio", "protobuf", "tenacity")  # what a robot needs: nothing of the server's
SIM = (
    "numpy",
    "pybullet",
    "opencv-python-headless",
    "typer",
    "rich",
)  # the simulated robot and its command


def requirement(name: str, project: dict) -> str:
    """The project's own requirement string for `name`, from its dependencies or any extra."""
    every = project["dependencies"] + [
        r for reqs in project["optional-dependencies"].values() for r in reqs
    ]
    for req in every:
        if re.split(r"[\s<>=!~;\[]", req, maxsplit=1)[0].lower() == name:
            return req
    raise SystemExit(f"{name} is not a requirement of pyproject.toml")


def pyproject(project: dict) -> str:
    base = ", ".join(f'"{requirement(n, project)}"' for n in BASE)
    sim = ", ".join(f'"{requirement(n, project)}"' for n in SIM)
    return f'''[build-system]
requires = ["setuptools>=69"]
build-backend = "setuptools.build_meta"

[project]
name = "curiosity-robot"
version = "{project["version"]}"
description = "{SUMMARY}"
requires-python = "{project["requires-python"]}"
dependencies = [{base}]

[project.optional-dependencies]
sim = [{sim}]

[project.scripts]
curiosity-robot = "curiosity.robot.cli:robot_app"

[tool.setuptools]
packages = ["curiosity", "curiosity.v1", "curiosity.robot", "curiosity.robot.sim"]
'''


def build(out: Path) -> Path:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="curiosity-robot-") as tmp:
        stage = Path(tmp)
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
        shutil.copytree(ROOT / "proto" / "curiosity", stage / "curiosity", ignore=ignore)
        shutil.copytree(ROOT / "robot", stage / "curiosity" / "robot", ignore=ignore)
        (stage / "pyproject.toml").write_text(pyproject(project))
        (stage / "README.md").write_text((ROOT / "robot" / "README.md").read_text())
        for old in out.glob("curiosity_robot-*.whl"):
            old.unlink()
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
                str(stage),
            ],
            check=True,
        )
    (wheel,) = out.glob("curiosity_robot-*.whl")
    return wheel


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=ROOT / "dist")
    print(build(ap.parse_args().out))


if __name__ == "__main__":
    main()
