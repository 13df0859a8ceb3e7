"""The README's commands run: every command of its code blocks is executed here on tiny
scenarios, and every command it names in the text is a real one, run here or by a named test.

* the first ``bash`` block (the two set-up commands) is checked by
  tests/test_install.py (the lock, and its test command = .ci/run's); its main job,
  ``cavmerge run paper --controller rl --seed 0``, is repeated in the quickstart block and
  run here like the others;
* every other ``bash`` block's lines run in one temporary working directory, in README
  order, with the paper scenario replaced by the tiny one (``paper`` -> ``tiny``: 6 CAVs)
  and the rate sweep by a two-cell sweep of the tiny scenario (4 vehicles); then the ``python`` block runs
  there (it reads the sweep the ``bash`` lines made);
* the README's expected output of the main job has the form of the line the run prints;
* every `cavmerge SUBCOMMAND --flag` named in the text is a subcommand and flag of the
  parser, run above or by the test named in `COVERED`.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

from cavmerge.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BIN = Path(sys.executable).parent
TINY_SWEEP = f"""base = "{ROOT / "scenarios" / "tiny.toml"}"
name = "readme_sweep"

[overrides]
demand.n_vehicles = 4

[grid]
controller = ["scheduled"]
seed = [1]

[zip]
demand.rate_main_vps = [0.3, 0.4]
demand.rate_merge_vps = [0.3, 0.4]
"""
# what the README names in its text but no block runs: the test that runs it
COVERED = {
    "train": ("tests/rl/test_train.py", '"train"'),
    "--gui": ("tests/cosim/test_traci_backend.py", "--gui"),
    "--animate": ("tests/test_animate.py", "--animate"),
    "--backend": ("tests/test_ray_cluster.py", "--backend"),
    "--y": ("tests/test_sweep.py", '"--y"'),
    "--policy": ("tests/rl/test_shipped_policy.py", "--policy"),
}


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README.read_text(), re.DOTALL)


def _bash_commands() -> list[str]:
    """The lines of every bash block but the first, comments stripped."""
    out = []
    for block in _blocks("bash")[1:]:
        for line in block.splitlines():
            line = line.split("  #", 1)[0].strip()
            if line and not line.startswith("#"):
                out.append(line)
    return out


def _on_tiny(cmd: str) -> list[str]:
    """The README's command as this test runs it: the project's venv, tiny scenarios."""
    args = shlex.split(cmd)
    assert args[0] == ".venv/bin/cavmerge", cmd
    args = [str(BIN / "cavmerge"), *args[1:]]
    if args[1] in ("run", "check"):
        args[2] = {"paper": "tiny"}.get(args[2], args[2])
    if args[1] == "sweep":
        args[2] = {"rate_sweep": "readme_sweep.toml"}.get(args[2], args[2])
    return args


def test_the_readme_is_short_and_starts_with_what_install_quickstart():
    lines = README.read_text().splitlines()
    assert len(lines) <= 250
    first_screen = "\n".join(lines[:30])
    assert "pip install -q -c constraints.txt" in first_screen  # install
    assert "**cavmerge** simulates" in first_screen  # what it is
    assert "```text\nrl seed 0: 50 CAVs;" in first_screen  # the main job's expected output


def test_every_readme_command_runs_on_tiny_scenarios(tmp_path):
    commands = _bash_commands()
    assert len(commands) >= 8 and any("sweep" in c for c in commands)
    (tmp_path / "readme_sweep.toml").write_text(TINY_SWEEP)
    printed = {}
    for cmd in commands:
        p = subprocess.run(_on_tiny(cmd), cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, f"{cmd}\n{p.stderr[-2000:]}"
        printed[cmd] = p.stdout
    # what the commands promise in their comments is there
    assert (tmp_path / "results" / "tiny-run" / "snapshot.png").exists()
    assert (tmp_path / "results" / "rate_sweep" / "metrics_vs_rate_total_vps.png").exists()
    assert list((tmp_path / "results" / "rate_sweep").glob("table_by_*.md"))
    # the main job's line has the form the README shows
    main_job = next(c for c in commands if "--controller rl --seed 0" in c)
    expected = re.search(r"```text\n(.*?)\n```", README.read_text(), re.DOTALL).group(1)
    assert _form(printed[main_job].strip()) == _form(expected)
    # the Python block, in the same folder (it loads the sweep above)
    (block,) = _blocks("python")
    p = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "half_u2_mean" in p.stdout and "scheduled" in p.stdout


def _form(line: str) -> str:
    """A summary line with its numbers, names and folder replaced: its form."""
    line = re.sub(r"-> .*$", "-> DIR", line)
    line = re.sub(r"^\S+ seed", "NAME seed", line)
    return re.sub(r"\d+(\.\d+)?", "N", line)


def test_every_command_named_in_the_text_exists_and_is_run():
    text = re.sub(r"```.*?```", "", README.read_text(), flags=re.DOTALL)
    named = re.findall(r"`cavmerge ([a-z]+)((?: [^`]*)?)`", text)
    assert len(named) >= 5
    subs = next(a for a in build_parser()._actions if a.dest == "command").choices
    run_here = " ".join(_bash_commands())
    for sub, rest in named:
        assert sub in subs, f"README names `cavmerge {sub}`, which is no subcommand"
        flags = {o for a in subs[sub]._actions for o in a.option_strings}
        for flag in re.findall(r"--[a-z-]+", rest):
            assert flag in flags, f"README names `cavmerge {sub} {flag}`, which is no flag of it"
        if f"cavmerge {sub}" not in run_here:
            _covered(sub)  # and its flags with it
            continue
        for flag in re.findall(r"--[a-z-]+", rest):
            if flag not in run_here:
                _covered(flag)


def _covered(what: str) -> None:
    assert what in COVERED, f"README names {what!r}, which neither a README block nor COVERED runs"
    path, needle = COVERED[what]
    assert needle in (ROOT / path).read_text(), f"{path} does not run {what!r}"
