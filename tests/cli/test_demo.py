"""`curiosity demo` runs the whole loop and leaves a report (small counts, a short training)."""

import re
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
                 "8x8 thumbnail", "Does it beat the baselines?", "(paired, 95%)", "Nearest stored images", "Grasp map",
                 "data:image/png;base64", "<polyline"):
        assert part in report
    # plots a person can read: labelled axes, a legend, bar values and intervals (tests/cli/test_report.py has the rest)
    for part in ("training progress", 'class="legend-entry" data-name="grasp"', "instance recall@k (%)",
                 "category recall@k (%)", 'class="value"', 'class="errorbar"', "Heads on validation objects", "not cover"):
        assert part in report, part
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", report)  # the images' bytes aside
    assert not re.search(r"\b(None|nan|NaN)\b", text)
    assert "95% intervals resample objects" in out.stderr and "wall time" in out.stderr
    # progress lines in a log, where no bar shows
    assert re.search(r"training: (queued|running|succeeded) \d+%", out.stderr), out.stderr[-2000:]
    # a verdict in words for every baseline, whichever way it goes
    for baseline in ("random-init root", "colour histogram", "8x8 thumbnail"):
        assert any(w + " " + baseline in out.stderr for w in ("BEATS", "LOSES TO", "NOT distinguishable from")), baseline
