"""`curiosity demo` runs the whole loop and leaves a report (small counts, a short training). That
a second run prints the same results follows from what tests/robot/test_sim.py (records are a
function of their seed, whichever worker process builds them) and
tests/workers/test_reproducibility.py (records in any order, over either transport, train to the
same model) check, in a fraction of a second demo's time."""

import re
import subprocess
import sys

import pytest

from tests.support import free_port


def run_demo(data_dir) -> subprocess.CompletedProcess:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "curiosity.cli",
            "demo",
            "--data-dir",
            str(data_dir),
            "--port",
            str(free_port()),
            "--grpc-port",
            str(free_port()),
            "--scale",
            "0.05",
            "--stage1-iters",
            "10",
            "--stage2-cycles",
            "5",
            "--grasp-distill-steps",
            "3",
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    return out


def results(out: subprocess.CompletedProcess) -> str:
    """What a run prints of its model: the table, the provenance, the verdicts, the answers."""
    text = out.stderr
    return text[text.index("held-out objects:") : text.index("wall time")]


# the module's demo run is set up inside its first test: that test's time limit is the run's
pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("demo")
    return data_dir, run_demo(data_dir)


def test_demo_runs_end_to_end(first):
    tmp_path, out = first
    report = (tmp_path / "report.html").read_text()
    for part in (
        "Training losses",
        "recall@k against the baselines",
        "random-init root",
        "colour histogram",
        "8x8 thumbnail",
        "Does it beat the baselines?",
        "(paired, 95%)",
        "Nearest stored images",
        "Grasp map",
        "data:image/png;base64",
        "<polyline",
    ):
        assert part in report
    # plots a person can read: labelled axes, a legend, bar values and intervals
    # (tests/cli/test_report.py has the rest)
    for part in (
        "training progress",
        'class="legend-entry" data-name="grasp"',
        "instance recall@k (%)",
        "category recall@k (%)",
        'class="value"',
        'class="errorbar"',
        "Heads on validation objects",
        "not cover",
    ):
        assert part in report, part
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", report)  # the images' bytes aside
    assert not re.search(r"\b(None|nan|NaN)\b", text)
    assert "95% intervals resample objects" in out.stderr and "wall time" in out.stderr
    assert "provenance: dataset " in results(out)  # what the model is a function of
    # progress lines in a log, where no bar shows
    assert re.search(r"training: (queued|running|succeeded) \d+%", out.stderr), out.stderr[-2000:]
    # a verdict in words for every baseline, whichever way it goes
    for baseline in ("random-init root", "colour histogram", "8x8 thumbnail"):
        assert any(
            w + " " + baseline in out.stderr
            for w in ("BEATS", "LOSES TO", "NOT distinguishable from")
        ), baseline
    # it ends by acting on its own map: each held-out object grasped once at the map's
    # best, once at random
    assert "grasping 12 held-out objects once each" in out.stderr
    # the model measured on objects from outside the world (a few of the transfer set's), in words
    transfer = re.findall(
        r"ours (?:BEATS|LOSES TO|is NOT distinguishable from) random-init root on 6 household "
        r"objects from outside the world, [a-z ,]+: instance R@1 ",
        out.stderr,
    )
    assert len(transfer) == 4 and all(line in report for line in transfer), out.stderr[-3000:]
    verdict = re.search(
        r"the map's best grasp (BEATS|LOSES TO|is NOT distinguishable from) a random grasp on 12 "
        r"held-out objects: success ([\d.]+) \[",
        out.stderr,
    )
    assert verdict, out.stderr[-3000:]
    assert "a random grasp on 12 held-out objects" in report
    # the retrieval example: its query by a stated rule, its neighbours counted
    # beside the model's R@1
    assert re.search(
        r"retrieval \(the held-out view of lowest record id\): \d+ of the top \d+ are the query's "
        r"object; the model's held-out R@1 is [\d.]+",
        out.stderr,
    ), out.stderr[-2000:]
    assert "the held-out view of lowest record id" in report and "of these" in report
