"""`make bench`: the benchmarks that guard the request paths' figures, each bounded in time.

Runs each script below as its own process (its own baseline in its own run), with a time limit;
reads the JSON object each prints last; prints one table of every guarded ratio against its
target and, as the last line, one JSON object with every ratio. A script that fails or runs past
its limit is a row saying so, and the suite goes on: at most 10 minutes in all.

    python bench/suite.py [--only latency,ingest,embed,graspmap]
Exit status 1 if a target is missed or a script did not finish."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# script -> (arguments, limit in seconds)
RUNS = {
    "latency": (["--requests", "200", "--rounds", "3"], 90),
    "ingest": (["--records", "600"], 170),
    "embed": (["--seconds", "3", "--rounds", "2"], 170),
    "graspmap": (["--heads", "bins,symmetric", "--dense-only", "symmetric", "--rounds", "1"], 170),
}

# (script, figure in its "ratios", at least (>=) or at most (<=), target)
TARGETS = [
    ("latency", "healthz_wire_vs_inproc_p50", "<=", 2.0),
    ("ingest", "rest_4_ratio", ">=", 0.2),
    ("ingest", "rest_16_ratio", ">=", 0.5),
    ("ingest", "grpc_2_ratio", ">=", 1.0),
    ("embed", "server_c1_vs_bare_e2e_single", ">=", 0.6),
    ("embed", "server_c16_vs_bare_e2e_single", ">=", 0.9),
    ("embed", "ort_vs_torch_single", ">=", 1.5),
    ("embed", "ort_vs_torch_batched", ">=", 1.5),
    ("graspmap", "cpu_bins_speedup_vs_best_loop", ">=", 10.0),
]


def run(script: str, args: list[str], limit: float) -> tuple[dict | None, str, float]:
    """(its last JSON object or None, "ok" or what went wrong, seconds)."""
    t0 = time.perf_counter()
    try:
        done = subprocess.run(
            [sys.executable, str(HERE / f"{script}.py"), *args],
            capture_output=True,
            text=True,
            timeout=limit,
        )
    except subprocess.TimeoutExpired:
        return None, f"ran past its {limit:.0f} s limit", time.perf_counter() - t0
    seconds = time.perf_counter() - t0
    sys.stderr.write(done.stdout + done.stderr[-2000:])
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        return None, f"failed (exit {done.returncode})", seconds
    return json.loads(lines[-1]), "ok", seconds


def ratios_of(script: str, figures: dict) -> dict[str, float]:
    if script == "ingest":  # its figures are flat
        return {k: v for k, v in figures.items() if k.endswith("_ratio")}
    out = dict(figures.get("ratios", {}))
    for r in figures.get("results", []):  # graspmap: per preset and head
        if r.get("speedup_vs_best_loop") is not None:
            out[f"{r['preset']}_{r['head']}_speedup_vs_best_loop"] = r["speedup_vs_best_loop"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--only", default=",".join(RUNS))
    a = ap.parse_args()
    chosen = a.only.split(",")
    ratios, status, seconds = {}, {}, {}
    for script in chosen:
        args, limit = RUNS[script]
        print(f"# {script} (at most {limit} s) ...", file=sys.stderr, flush=True)
        figures, status[script], seconds[script] = run(script, args, limit)
        if figures is not None:
            ratios[script] = ratios_of(script, figures)
    rows, missed = [], []
    for script, name, sense, target in TARGETS:
        if script not in chosen:
            continue
        value = ratios.get(script, {}).get(name)
        met = value is not None and (value >= target if sense == ">=" else value <= target)
        if not met:
            missed.append(f"{script}.{name}")
        rows.append(
            [
                script,
                name,
                "-" if value is None else f"{value:.3f}",
                f"{sense} {target:g}",
                "yes" if met else ("no" if value is not None else status[script]),
            ]
        )
    for script in chosen:
        rows.append([script, "(seconds)", f"{seconds[script]:.0f}", "", status[script]])
    from common import fmt_table

    print(fmt_table(["script", "ratio", "value", "target", "met"], rows))
    print(
        json.dumps(
            {
                "bench": "suite",
                "ratios": ratios,
                "status": status,
                "seconds": {k: round(v) for k, v in seconds.items()},
                "missed": missed,
            }
        )
    )
    sys.exit(1 if missed else 0)


if __name__ == "__main__":
    main()
