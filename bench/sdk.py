"""Benchmark: what a robot installs, the SDK's own distribution against the whole project.

Builds `curiosity-robot` (scripts/build_sdk.py), installs it in a fresh virtual environment, and
measures, against the project's own `curiosity` in this environment (the baseline, what a robot
installed before the SDK had a distribution of its own):
- install size: the files of the distribution and of every distribution it needs (its base
  requirements, followed recursively; extras left out), from each environment's metadata;
- `import curiosity.robot` wall time, median of `--runs` fresh interpreters in each environment;
- how many distributions each brings, and whether any of the server's (fastapi, sqlalchemy,
  celery, onnxruntime, faiss-cpu, opencv) is among them.

    python bench/sdk.py [--runs 7]
Prints a table, then one JSON object of the figures as the last line."""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import emit, fmt_table  # noqa: E402

SERVER_SIDE = (
    "fastapi",
    "sqlalchemy",
    "celery",
    "onnxruntime",
    "faiss-cpu",
    "opencv-python-headless",
)

# run inside each environment: the distribution's requirement closure and its files' bytes
CLOSURE = r"""
import json, re, sys
from importlib import metadata
def norm(n): return re.sub(r"[-_.]+", "-", n).lower()
todo, seen = [sys.argv[1]], {}
while todo:
    name = norm(todo.pop())
    if name in seen:
        continue
    try:
        dist = metadata.distribution(name)
    except metadata.PackageNotFoundError:
        continue  # a requirement whose marker leaves it out here
    seen[name] = sum(f.locate().stat().st_size for f in dist.files or [] if f.locate().exists())
    for req in dist.requires or []:
        if "extra ==" not in req:
            todo.append(re.split(r"[\s<>=!~;\[(]", req, maxsplit=1)[0])
print(json.dumps(seen))
"""


def closure(python: Path | str, dist: str) -> dict[str, int]:
    out = subprocess.run(
        [str(python), "-c", CLOSURE, dist], capture_output=True, text=True, check=True, timeout=120
    )
    return json.loads(out.stdout)


def import_time(python: Path | str, runs: int, cwd: Path) -> float:
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        subprocess.run(
            [str(python), "-c", "import curiosity.robot"], check=True, cwd=cwd, timeout=120
        )
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--runs", type=int, default=7)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-sdk-") as tmp:
        tmp = Path(tmp)
        built = subprocess.run(
            [sys.executable, str(ROOT / "scripts" / "build_sdk.py"), "--out", str(tmp / "dist")],
            capture_output=True,
            text=True,
            check=True,
            timeout=300,
        )
        wheel = built.stdout.strip().splitlines()[-1]
        subprocess.run([sys.executable, "-m", "venv", str(tmp / "venv")], check=True, timeout=120)
        sdk_python = tmp / "venv" / "bin" / "python"
        t = time.perf_counter()
        subprocess.run(
            [str(sdk_python), "-m", "pip", "install", "-q", wheel],
            check=True,
            capture_output=True,
            timeout=600,
        )
        install_s = time.perf_counter() - t
        envs = {
            "curiosity-robot (fresh venv)": (sdk_python, "curiosity-robot"),
            "curiosity (this environment)": (sys.executable, "curiosity"),
        }
        rows, figures = [], {}
        for label, (python, dist) in envs.items():
            files = closure(python, dist)
            seconds = import_time(python, a.runs, tmp)
            server = sorted(d for d in files if d in SERVER_SIDE)
            figures[dist] = {
                "install_mb": round(sum(files.values()) / 1e6, 1),
                "distributions": len(files),
                "import_s": round(seconds, 3),
                "server_side": server,
            }
            rows.append(
                [
                    label,
                    figures[dist]["install_mb"],
                    len(files),
                    round(1e3 * seconds),
                    ", ".join(server) or "none",
                ]
            )
    print(
        fmt_table(
            [
                "environment",
                "install MB",
                "distributions",
                "import curiosity.robot ms",
                "server packages",
            ],
            rows,
        )
    )
    sdk, full = figures["curiosity-robot"], figures["curiosity"]
    ratios = {
        "install_size_sdk_vs_full": round(sdk["install_mb"] / full["install_mb"], 3),
        "import_time_sdk_vs_full": round(sdk["import_s"] / full["import_s"], 3),
    }
    for k, v in ratios.items():
        print(f"{k}: {v}")
    emit(
        {
            "bench": "sdk",
            "runs": a.runs,
            "sdk_install_s": round(install_s, 1),
            **figures,
            "ratios": ratios,
        }
    )


if __name__ == "__main__":
    main()
