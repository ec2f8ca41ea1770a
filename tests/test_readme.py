"""The README's tour runs as written: its shell and Python blocks, in order, in one shell, against
the service the first block starts (on free ports instead of 8000 and 50051). `console` blocks
are shown, not run: the loop's settings start a service of their own (tests/cli/test_loop.py runs
the small one)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support import free_port

ROOT = Path(__file__).resolve().parents[1]


def tour_blocks() -> list[tuple[str, str]]:
    readme = (ROOT / "README.md").read_text()
    tour = readme[readme.index("## A tour") : readme.index("## Further reading")]
    return re.findall(r"```(sh|python)\n(.*?)```", tour, flags=re.S)


def as_script(blocks, port: int, grpc_port: int) -> str:
    lines = [
        "set -euo pipefail",
        "trap 'kill $(jobs -p) 2>/dev/null; wait' EXIT",
        f"export CURIOSITY_PORT={port} CURIOSITY_GRPC_PORT={grpc_port} "
        f"CURIOSITY_SERVER=http://127.0.0.1:{port}",
    ]
    for lang, text in blocks:
        text = text.replace("127.0.0.1:8000", f"127.0.0.1:{port}").replace(
            "127.0.0.1:50051", f"127.0.0.1:{grpc_port}"
        )
        lines.append(text if lang == "sh" else f"python - <<'PYTHON'\n{text}PYTHON")
    return "\n".join(lines) + "\n"


def test_the_tour_has_blocks_of_both_kinds():
    kinds = [lang for lang, _ in tour_blocks()]
    assert "sh" in kinds and "python" in kinds


@pytest.mark.timeout(1500)
def test_the_tour_runs(tmp_path):
    (tmp_path / "docs").symlink_to(ROOT / "docs")  # the example images, where the tour names them
    script = as_script(tour_blocks(), free_port(), free_port())
    bin_dir = str(Path(sys.executable).parent)
    env = {k: v for k, v in os.environ.items() if not k.startswith("CURIOSITY_")}
    env |= {
        "PATH": f"{bin_dir}:{env['PATH']}"
    }  # what is installed, as a user has it (no checkout on the path)
    out = subprocess.run(
        ["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1200
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert '"status":"created"' in out.stdout.replace(" ", "")
    for answer in ('"embeddings"', '"neighbors"', '"best"'):
        assert answer in out.stdout, (answer, out.stdout[-6000:])
    assert "Problem" not in out.stdout and '"status":4' not in out.stdout.replace(
        " ", ""
    )  # no error answered
    assert (tmp_path / "overlay.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert any((tmp_path / "samples").iterdir())
    assert "# Model card:" in out.stdout
    assert (tmp_path / "dataset" / "README.md").exists() and any(
        (tmp_path / "dataset" / "grasp").glob("*.parquet")
    )
