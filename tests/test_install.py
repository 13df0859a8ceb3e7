"""Installs that keep working: the lock, the packaged scenarios, the version, the wheel.

* the lock (constraints.txt): the running environment has the locked version of every direct
  dependency (`pip freeze`; in CI the venv is fresh from the lock, so this proves the
  README's command installs the lock), the lock meets pyproject's ranges, and
  tools/refresh_constraints.py remakes exactly it from this environment;
* the README's two commands install with ``-c constraints.txt``, and its test command is .ci/run's;
* scenarios by name (`cavmerge run tiny`, `cavmerge scenarios`), `--version`, `dir(cavmerge)`;
* the wheel (slow): built from this working tree, installed with ``--no-deps`` into a fresh
  venv outside the checkout whose other packages come from this environment (a ``.pth``
  line to its site-packages, where the editable cavmerge's own ``.pth`` is not processed,
  so ``import cavmerge`` can only find the wheel), then `cavmerge run tiny`, `cavmerge
  check paper` and the API with "tiny" and "paper" by name there (the whole paper run). It proves the package's
  files (scenarios, their CSV, the shipped policy) ship in the wheel and work from site-packages with
  no checkout around; not that pip resolves the dependencies (the lock tests do that).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from packaging.utils import canonicalize_name

import cavmerge
from cavmerge import scenarios as packaged
from cavmerge.errors import ConfigError
from tests.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "constraints.txt"


def _refresh_module():
    return load_script(ROOT / "tools" / "refresh_constraints.py", "refresh_constraints")


def cli(*args: object, cwd: Path | None = None, exe: str | None = None) -> subprocess.CompletedProcess[str]:
    cmd = [exe] if exe else [sys.executable, "-m", "cavmerge.cli"]
    return subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True, timeout=600, cwd=cwd)


# ------------------------------------------------------------------------------------------ the lock
def test_direct_dependencies_are_the_locked_versions():
    refresh = _refresh_module()
    lock = refresh.read_lock(LOCK)
    freeze = subprocess.run(
        [sys.executable, "-m", "pip", "freeze", "--exclude-editable"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    installed = {
        canonicalize_name(m.group(1)): m.group(2).split("+")[0]
        for m in re.finditer(r"^([A-Za-z0-9_.\-]+)==(\S+)$", freeze, re.MULTILINE)
    }
    direct = refresh.project_requirements()
    assert len(direct) >= 20
    wrong = {}
    for req in direct:
        name = canonicalize_name(req.name)
        assert name in lock, f"{req.name} is a dependency but not in constraints.txt"
        assert req.specifier.contains(lock[name], prereleases=True), f"the lock's {name} breaks {req}"
        if installed.get(name) != lock[name]:
            wrong[name] = (installed.get(name), lock[name])
    assert not wrong, f"installed != locked (installed, locked): {wrong}; install with -c constraints.txt"


def test_refresh_remakes_the_lock_from_this_environment(tmp_path):
    script = ROOT / "tools" / "refresh_constraints.py"
    p = subprocess.run([sys.executable, script, "--check"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    out = tmp_path / "constraints.txt"
    p = subprocess.run([sys.executable, script, "--out", out], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    body = [line for line in out.read_text().splitlines() if not line.startswith("#")]
    assert body == [line for line in LOCK.read_text().splitlines() if not line.startswith("#")]
    # --check sees a change: an older pin, a missing one
    out.write_text(out.read_text().replace(body[0], body[0].split("==")[0] + "==0.0.1"))
    p = subprocess.run([sys.executable, script, "--check", "--out", out], capture_output=True, text=True)
    assert p.returncode == 1 and "out of date" in p.stderr


def test_the_readme_commands_and_ci_install_from_the_lock():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)```", readme, re.DOTALL).group(1)
    commands = [line for line in block.splitlines() if line and not line.startswith("#")]
    assert len(commands) == 2
    for cmd in commands:
        assert '.venv/bin/pip install -q -c constraints.txt -e ".[all' in cmd, cmd
    ci = [
        line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line and not line.startswith("#")
    ]
    assert commands[1] in ci, "the README's test command and .ci/run differ"
    assert "pytest" in commands[1] and "-m" not in commands[1].split("pytest", 1)[1], "CI runs the full suite"


# ----------------------------------------------------------------------------- scenarios and version
def test_every_packaged_file_resolves_by_name_and_path(tmp_path, monkeypatch):
    names = packaged.names()
    assert {"paper", "tiny", "rate_sweep", "open/paper", "generalisation/lane4"} <= set(names)
    assert sorted(p.name for p in (ROOT / "scenarios").rglob("*.toml")) == sorted(
        Path(n).name + ".toml" for n in names
    )
    for name in names:
        assert packaged.resolve(name) == packaged.HERE / f"{name}.toml"
        assert packaged.resolve(f"{name}.toml") == packaged.HERE / f"{name}.toml"
    # a path wins over a name; the old path through the symlink is the same file
    assert packaged.resolve(ROOT / "scenarios/tiny.toml").resolve() == packaged.resolve("tiny")
    assert (ROOT / "scenarios").is_symlink() and os.readlink(ROOT / "scenarios") == "cavmerge/scenarios"
    # a folder named like a packaged scenario (a run folder "tiny") does not hide it
    (tmp_path / "tiny").mkdir()
    monkeypatch.chdir(tmp_path)
    assert packaged.resolve("tiny") == packaged.HERE / "tiny.toml"
    for bad in ("nope", "../tiny", "/tiny", ""):
        with pytest.raises(ConfigError, match=r"not found|an empty name"):
            packaged.resolve(bad)


def test_files_that_name_other_files_still_find_them():
    from cavmerge.config import load_scenario
    from cavmerge.study.sweep import load_sweep

    poc = load_scenario(packaged.resolve("proof_of_concept"))
    assert poc.demand.arrivals_csv == packaged.HERE / "proof_of_concept_arrivals.csv"
    for e in packaged.catalog():
        if e.kind == "sweep":
            assert load_sweep(e.path).cells, e.name
        else:
            load_scenario(e.path)


def test_scenarios_command_lists_each_with_one_line():
    p = cli("scenarios")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert [line.split()[0] for line in lines] == packaged.names()
    for line in lines:
        _name, kind, about = line.split(maxsplit=2)
        assert kind in ("scenario", "sweep") and len(about) > 20, line
    assert re.search(r"^tiny +scenario +A tiny scenario", p.stdout, re.MULTILINE)
    assert re.search(r"^rate_sweep +sweep ", p.stdout, re.MULTILINE)


def test_an_unknown_name_is_one_line_and_exit_2(tmp_path):
    p = cli("run", "no_such_scenario", "--out", tmp_path / "run", cwd=tmp_path)
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "no_such_scenario" in p.stderr and "cavmerge scenarios" in p.stderr
    assert not (tmp_path / "run").exists()


def test_version_and_dir():
    p = cli("--version")
    assert p.returncode == 0
    commit = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    assert re.fullmatch(
        rf"cavmerge {re.escape(cavmerge.__version__)} \(commit {commit}(\+dirty)?\)\n", p.stdout
    )
    listed = dir(cavmerge)
    assert {*cavmerge.__all__, "__version__"} <= set(listed)
    assert {"run_scenario", "load_run", "load_sweep", "Run"} <= set(listed)
    assert "TYPE_CHECKING" not in listed and "Any" not in listed


# ------------------------------------------------------------------------------------------ the wheel
def _source_copy(dest: Path) -> Path:
    """The working tree's files (tracked, and untracked but not ignored) copied to ``dest``,
    so that the build's own files (build/, *.egg-info) do not land in the checkout."""
    files = (
        subprocess.run(
            ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True, check=True
        )
        .stdout.decode()
        .split("\0")
    )
    for rel in filter(None, files):
        src = ROOT / rel
        if not src.exists() and not src.is_symlink():
            continue  # deleted in the working tree
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            target.symlink_to(os.readlink(src))
        else:
            shutil.copy2(src, target)
    return dest


@pytest.mark.slow
def test_the_wheel_runs_outside_the_checkout(tmp_path):
    src = _source_copy(tmp_path / "src")
    dist = tmp_path / "dist"
    p = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", dist, src],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    (wheel,) = dist.glob("cavmerge-*.whl")
    with zipfile.ZipFile(wheel) as z:
        shipped = set(z.namelist())
    for name in packaged.names():
        assert f"cavmerge/scenarios/{name}.toml" in shipped, name
    assert "cavmerge/scenarios/proof_of_concept_arrivals.csv" in shipped
    assert any(n.startswith("cavmerge/policies/") and n.endswith(".zip") for n in shipped)

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", venv], check=True, timeout=300)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               capture_output=True, text=True, check=True).stdout.strip())  # fmt: skip
    # the other dependencies: this environment's site-packages (its .pth files, the editable
    # cavmerge's among them, are not processed for a path added this way)
    (site / "deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    p = subprocess.run(
        [sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "-q", wheel],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr

    work = tmp_path / "work"  # outside the checkout, no git repository above it
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = subprocess.run(
        [py, "-c", "import cavmerge, cavmerge.scenarios as s; print(cavmerge.__file__); print(s.HERE)"],
        capture_output=True, text=True, cwd=work, env=env, check=True,
    ).stdout.split()  # fmt: skip
    assert all(Path(w).is_relative_to(venv) for w in where), where

    exe = str(venv / "bin" / "cavmerge")
    p = subprocess.run([exe, "--version"], capture_output=True, text=True, cwd=work, env=env)
    assert p.stdout == f"cavmerge {cavmerge.__version__}\n", p.stdout + p.stderr  # no checkout: no commit
    p = subprocess.run([exe, "run", "tiny", "--out", work / "tiny", "--quiet"], capture_output=True, text=True,
                       cwd=work, env=env, timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "tiny" in p.stdout and (work / "tiny" / "run.json").is_file()
    meta = json.loads((work / "tiny" / "run.json").read_text())
    assert meta["scenario"]["name"] == "tiny" and meta["git_commit"] == ""
    p = subprocess.run([exe, "check", "paper"], capture_output=True, text=True, cwd=work, env=env)
    assert p.returncode == 0 and json.loads(p.stdout)["name"] == "paper", p.stderr

    api = """
import cavmerge
tiny = cavmerge.run_scenario("tiny", controller="aggressive", seed=2, out="api_tiny")
run = cavmerge.run_scenario("paper", seed=0, out="api_paper")  # 50 CAVs, ~15 s
print(len(tiny.vehicles), tiny.summary_row["controller"], run.meta["scenario"]["name"], len(run.vehicles))
"""
    p = subprocess.run([py, "-c", api], capture_output=True, text=True, cwd=work, env=env, timeout=600)
    assert p.returncode == 0, p.stderr
    n_tiny, controller, name, n_paper = p.stdout.split()
    assert int(n_tiny) >= 6 and controller == "aggressive" and name == "paper" and int(n_paper) >= 50
