"""`curiosity demo` runs the whole loop and leaves a report (small counts, a short training)."""

import subprocess
import sys

from tests.support import free_port


def test_demo_runs_end_to_end(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "cli", "demo", "--data-dir", str(tmp_path), "--port", str(free_port()),
         "--grpc-port", str(free_port()), "--scale", "0.05", "--stage1-iters", "10", "--stage2-cycles", "5"],
        capture_output=True, text=True, timeout=900,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    report = (tmp_path / "report.html").read_text()
    for part in ("Training losses", "recall@k against the baselines", "random-init root", "colour histogram",
                 "Nearest stored images", "Grasp map", "data:image/png;base64", "<polyline"):
        assert part in report
    assert "held-out objects: retrieval and linear probe" in out.stderr and "wall time" in out.stderr
