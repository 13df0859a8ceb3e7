"""Wall time of the `cavmerge` command from a cold start: a fresh process per call (issue 28).

Times, each ``--repeat`` times (default 5) in a fresh ``python -m cavmerge.cli`` process
(the ``cavmerge`` console script's entry point), the median of:

* ``--help``;
* ``check scenarios/tiny.toml`` (validate a scenario, print the resolved config);
* ``run scenarios/tiny.toml --quiet --out TMP`` (a whole tiny run, written to a fresh folder:
  imports, the SUMO network and routes, the MPC built (the JIT cache in ~/.cache/cavmerge is
  reused, as on any machine after the first run), the run, the CSVs).

The three commands are alternated (help, check, run, help, ...), so a change of the
machine's load hits them alike. Also reports which heavy modules ``--help`` and ``check``
imported (numpy, scipy, torch, casadi, pandas, libsumo: only numpy is needed, by ``check``), from a
``-X importtime`` run of each. Prints one line per command, then ONE line of JSON with the
medians [s], all times, the targets (``--help`` <= 0.3 s, ``check`` <= 0.5 s, ``run`` tiny
<= 2 s), the heavy imports and the load average (``os.getloadavg``) at the start and end:
the machine may be shared, so read the numbers with it.

    .venv/bin/python benchmarks/cli_start.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "scenarios" / "tiny.toml"
TARGETS_S = {"help": 0.3, "check": 0.5, "run_tiny": 2.0}
HEAVY = ("numpy", "scipy", "torch", "casadi", "pandas", "libsumo", "stable_baselines3", "gymnasium")


def _commands(out: Path) -> dict[str, list[str]]:
    return {
        "help": ["--help"],
        "check": ["check", str(TINY)],
        "run_tiny": ["run", str(TINY), "--quiet", "--out", str(out)],
    }


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    return env


def _time(args: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", *args], env=_env(), capture_output=True, text=True
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"cavmerge {' '.join(args)} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return wall


def _heavy_imports(args: list[str]) -> list[str]:
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "cavmerge.cli", *args],
        env=_env(),
        capture_output=True,
        text=True,
    )
    # the top-level package of every module imported (a package's own line can be missing
    # from -X importtime's output, e.g. numpy's: its submodules' lines name it)
    lines = [line for line in proc.stderr.splitlines() if "|" in line]
    names = {line.rsplit("|", 1)[-1].strip().split(".")[0] for line in lines}
    return sorted(h for h in HEAVY if h in names)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat must be >= 1")
    load_start = os.getloadavg()
    times: dict[str, list[float]] = {k: [] for k in TARGETS_S}
    with tempfile.TemporaryDirectory(prefix="cavmerge_cli_start_") as tmp:
        _time(_commands(Path(tmp) / "warm")["run_tiny"])  # the JIT cache and the network once, untimed
        for k in range(args.repeat):
            for name, cmd in _commands(Path(tmp) / f"run{k}").items():
                times[name].append(_time(cmd))
    heavy = {"help": _heavy_imports(["--help"]), "check": _heavy_imports(["check", str(TINY)])}
    med = {k: round(statistics.median(v), 3) for k, v in times.items()}
    for name, m in med.items():
        print(f"{name:9s} median {m:.3f} s (target <= {TARGETS_S[name]} s) of {args.repeat}: "
              + ", ".join(f"{t:.3f}" for t in times[name]))  # fmt: skip
    print(f"heavy imports: --help {heavy['help'] or 'none'}, check {heavy['check'] or 'none'}")
    out = {
        "median_s": med,
        "times_s": {k: [round(t, 3) for t in v] for k, v in times.items()},
        "targets_s": TARGETS_S,
        "met": {k: med[k] <= TARGETS_S[k] for k in med},
        "heavy_imports": heavy,
        "repeat": args.repeat,
        "load_avg_start": [round(x, 2) for x in load_start],
        "load_avg_end": [round(x, 2) for x in os.getloadavg()],
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
