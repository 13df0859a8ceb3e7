"""Soak: peak memory and wall time of one run against its length (issue 15, item 11).

The default scenario (``scenarios/paper.toml``) is run with ``demand.n_vehicles`` = each
of ``--vehicles`` (default 500 and 5000) and its time cap scaled with it (the scenario's
cap times N / its own n_vehicles, so that every run ends by its vehicles, not by the cap),
each as a fresh ``cavmerge run`` child process (this checkout's package), one after the
other. The peak resident memory is the child's own (``ru_maxrss`` of `os.wait4`); the wall
time is the child's from start to exit (interpreter start, imports and solver load
included: a few seconds, the same for every N). ``--steps`` also writes steps.csv (the
streamed writer of `cavmerge.run.steplog`).

Acceptance: the peak RSS of the longest run within 10 % of the shortest's
(``rss_within_10pct``), and wall time linear in vehicles: the seconds per vehicle of the
longest run within 25 % of the shortest's (``wall_linear``). Prints one JSON line.

    .venv/bin/python benchmarks/soak.py [--vehicles 500 5000] [--seed 3] [--steps]

Everything is written in a temporary folder, removed at the end (also after Ctrl-C).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cavmerge.config import load_scenario
from cavmerge.errors import ConfigError
from cavmerge.io import toml_text
from cavmerge.scenarios import PAPER

ROOT = Path(__file__).resolve().parent.parent
RSS_TOLERANCE = 0.10  # the longest run's peak RSS within 10 % of the shortest's
LINEAR_TOLERANCE = 0.25  # seconds per vehicle of the longest run within 25 % of the shortest's


def scenario_text(path: Path, n_vehicles: int) -> str:
    """The resolved scenario of ``path`` with ``n_vehicles`` and its time cap scaled to it
    (a ConfigError for a bad value, before anything runs)."""
    base = load_scenario(path)
    cap = base.demand.time_cap_s * max(1.0, n_vehicles / base.demand.n_vehicles)
    sc = load_scenario(path, {"demand.n_vehicles": n_vehicles, "demand.time_cap_s": cap})
    return toml_text(sc.resolved())


def measure(scenario: Path, out: Path, seed: int, steps: bool) -> dict[str, float]:
    """Run ``cavmerge run`` in a child; its wall time [s] and peak RSS [MB]."""
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    argv = [
        sys.executable,
        "-m",
        "cavmerge.cli",
        "run",
        str(scenario),
        "--out",
        str(out),
        "--seed",
        str(seed),
    ]
    argv += ["--quiet", *(["--steps"] if steps else [])]
    log_out, log_err = out.parent / f"{out.name}.stdout", out.parent / f"{out.name}.stderr"
    with open(log_out, "wb") as fo, open(log_err, "wb") as fe:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, env=env, cwd=out.parent, stdout=fo, stderr=fe)
        try:
            # wait4 gives the rusage of this child alone (Popen.wait would reap it without)
            _, status, usage = os.wait4(proc.pid, 0)
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        wall = time.perf_counter() - t0
    rc = os.waitstatus_to_exitcode(status)
    if rc != 0:
        lines = log_err.read_text(errors="replace").strip().splitlines() or [f"exit {rc}"]
        raise RuntimeError(f"cavmerge run ({scenario.name}) failed: {lines[-1]}")
    out_text = log_out.read_text(errors="replace")
    finished = json.loads((out / "run.json").read_text())["vehicles_finished"]
    return {
        "wall_s": round(wall, 1),
        "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),  # ru_maxrss is in KiB on Linux
        "vehicles_finished": finished,
        "summary": out_text.strip(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, nargs="+", default=[500, 5000], metavar="N")
    ap.add_argument("--scenario", type=Path, default=PAPER)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--steps", action="store_true", help="also write steps.csv (the streamed writer)")
    args = ap.parse_args()
    if len(args.vehicles) < 2:
        ap.error("--vehicles needs at least two run lengths to compare")
    try:
        texts = {n: scenario_text(args.scenario, n) for n in sorted(set(args.vehicles))}
    except ConfigError as exc:
        print(f"soak.py: error: {exc}", file=sys.stderr)
        return 2
    runs = []
    with tempfile.TemporaryDirectory(prefix="cavmerge-soak-") as tmp:
        for n, text in texts.items():
            scen = Path(tmp) / f"soak{n}.toml"
            scen.write_text(text)
            try:
                m = measure(scen, Path(tmp) / f"run{n}", args.seed, args.steps)
            except RuntimeError as exc:
                print(f"soak.py: {exc}", file=sys.stderr)
                return 1
            m = {"vehicles": n, **m, "s_per_vehicle": round(m["wall_s"] / n, 3)}
            runs.append(m)
            print(
                f"{n} vehicles: {m['wall_s']} s, peak RSS {m['peak_rss_mb']} MB", file=sys.stderr, flush=True
            )
    short, long = runs[0], runs[-1]
    rss_ratio = long["peak_rss_mb"] / short["peak_rss_mb"]
    per_vehicle_ratio = long["s_per_vehicle"] / short["s_per_vehicle"]
    print(
        json.dumps(
            {
                "scenario": str(args.scenario),
                "seed": args.seed,
                "steps_csv": args.steps,
                "runs": [{k: v for k, v in r.items() if k != "summary"} for r in runs],
                "rss_ratio": round(rss_ratio, 3),
                "rss_within_10pct": abs(rss_ratio - 1) <= RSS_TOLERANCE,
                "s_per_vehicle_ratio": round(per_vehicle_ratio, 3),
                "wall_linear": abs(per_vehicle_ratio - 1) <= LINEAR_TOLERANCE,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
