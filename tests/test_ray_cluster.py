"""A real Ray cluster: `ray start --head` on 127.0.0.1, a sweep by address, `ray stop`.

This is the README's recipe "On a Ray cluster", on one machine and loopback only (its
"On one machine" block): a token file named by ``RAY_AUTH_TOKEN_PATH`` (Ray >= 2.5x
starts with token authentication on, ``RAY_AUTH_MODE=token``), ``ray start --head`` with
``--node-ip-address 127.0.0.1`` and ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` (without it Ray
replaces 127.0.0.1 by the machine's outward address: `ray._private.services.
resolve_ip_for_localhost`), free ports and ``--temp-dir`` under the test's tmp dir; then
``cavmerge sweep --backend ray --ray-address 127.0.0.1:PORT``, whose cells must equal the
local pool's, then ``ray stop`` and the session folders removed.

``ray stop`` stops every Ray process of the machine. Where a Ray that is not this test's
runs beside it (another developer's test session on a shared machine), the test stops
only its own cluster's processes (those whose command line names its temp dir, and their
children) instead; either way it checks that none of them is left.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from tests.test_sweep import TINY, read, values

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
RAY = BIN / "ray"

SWEEP = """
base = "{base}"
name = "cluster"

[overrides]
demand.n_vehicles = 3

[grid]
controller = ["aggressive", "conservative"]
seed = [0, 1]
"""


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line) of every live process (Linux /proc; zombies,
    which have exited and wait only for their parent to read their status, left out)."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state, ppid = (d / "stat").read_text().rsplit(")", 1)[1].split()[:2]
        except (OSError, ValueError, IndexError):
            continue
        if state != "Z":
            out[int(d.name)] = (int(ppid), cmd)
    return out


def _ray_processes(temp_dir: Path) -> tuple[set[int], set[int]]:
    """(this cluster's processes: those naming ``temp_dir`` and their descendants, the
    machine's other Ray processes)."""
    procs = _processes()
    ours = {pid for pid, (_, cmd) in procs.items() if str(temp_dir) in cmd}
    grew = True
    while grew:
        more = {pid for pid, (ppid, _) in procs.items() if ppid in ours} - ours
        ours |= more
        grew = bool(more)
    others = {
        pid
        for pid, (_, cmd) in procs.items()
        if pid not in ours and ("/ray/core/src/ray/" in cmd or cmd.startswith("ray::"))
    }
    return ours, others


def _signal(pids: set[int], sig: signal.Signals) -> None:
    for pid in pids:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass


def _wait_gone(temp_dir: Path, seconds: float) -> set[int]:
    deadline = time.monotonic() + seconds
    while (left := _ray_processes(temp_dir)[0]) and time.monotonic() < deadline:
        time.sleep(0.5)
    return left


def _stop(env: dict[str, str], temp_dir: Path) -> str:
    """`ray stop` (or, beside another Ray, what it does for this cluster's processes alone:
    SIGTERM, then SIGKILL to those still there after a grace period); fails if any is left."""
    ours, others = _ray_processes(temp_dir)
    if others:
        _signal(ours, signal.SIGTERM)
        how = "SIGTERM, then SIGKILL, to its own processes (another Ray runs on this machine)"
        _signal(_wait_gone(temp_dir, 20), signal.SIGKILL)
    else:
        subprocess.run([str(RAY), "stop"], env=env, capture_output=True, text=True, timeout=120, check=True)
        how = "ray stop"
    left = _wait_gone(temp_dir, 15)
    if left:
        _signal(left, signal.SIGKILL)  # no stray cluster after a failure
    assert not left, f"Ray processes left after {how}: {sorted(left)}"
    return how


def test_sweep_on_a_real_cluster_equals_the_local_pool(tmp_path_factory):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'cavmerge[study]')")
    if not RAY.is_file():
        pytest.skip(f"the ray command is not in {BIN}")
    # a short folder: Ray's unix sockets (<temp>/session_<date>_<pid>/sockets/plasma_store,
    # 62 characters after <temp> for a 7-digit pid) must stay under 107 characters; under a
    # long $TMPDIR the cluster's folder goes to one of its own in /tmp, removed below
    base = tmp_path_factory.mktemp("rc")
    temp_dir = base / "ray"
    if len(str(temp_dir)) + 62 > 107:
        temp_dir = Path(tempfile.mkdtemp(prefix="rc", dir="/tmp")) / "ray"
    token = base / "auth_token"
    token.write_text(secrets.token_hex(32) + "\n")
    token.chmod(0o600)
    gcs, client, dashboard, metrics = _free_ports(4)
    env = {
        **os.environ,
        "RAY_AUTH_TOKEN_PATH": str(token),  # ray start, its workers and the driver read the token here
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",  # loopback: 127.0.0.1 stays 127.0.0.1
        "RAY_USAGE_STATS_ENABLED": "0",
    }
    env.pop("RAY_ADDRESS", None)
    sweep = base / "cluster.toml"
    sweep.write_text(SWEEP.format(base=TINY))
    address = f"127.0.0.1:{gcs}"
    start = [
        str(RAY), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(gcs),
        "--ray-client-server-port", str(client), "--dashboard-port", str(dashboard),
        "--metrics-export-port", str(metrics), "--include-dashboard", "false",
        "--num-cpus", "2", "--temp-dir", str(temp_dir), "--disable-usage-stats",
    ]  # fmt: skip
    try:
        p = subprocess.run(start, env=env, capture_output=True, text=True, timeout=180, cwd=base)
        assert p.returncode == 0, p.stdout + p.stderr
        ours, _ = _ray_processes(temp_dir)
        assert ours, "ray start reported success but no process of its cluster runs"
        listening = subprocess.run(["ss", "-Htlnp"], capture_output=True, text=True, check=False).stdout
        wide = [
            line
            for line in listening.splitlines()
            if any(f"pid={pid}," in line for pid in ours)
            and line.split()[3].rsplit(":", 1)[0] not in ("127.0.0.1", "[::ffff:127.0.0.1]", "[::1]")
        ]
        assert not wide, f"the cluster listens beyond 127.0.0.1: {wide}"

        cavmerge = [str(BIN / "cavmerge"), "sweep", str(sweep), "--quiet"]
        on_cluster = subprocess.run(
            [*cavmerge, "--out", str(base / "cluster"), "--backend", "ray", "--ray-address", address],
            env=env, capture_output=True, text=True, timeout=600, cwd=base,
        )  # fmt: skip
        assert on_cluster.returncode == 0, on_cluster.stderr
        assert "4 ok, 0 failed" in on_cluster.stdout
        sessions = [d for d in temp_dir.iterdir() if d.name.startswith("session_2")]
        assert sessions, "the sweep ran, but not in this cluster's session folder"
    finally:
        how = _stop(env, temp_dir)
        shutil.rmtree(temp_dir, ignore_errors=True)
        if temp_dir.parent != base:
            shutil.rmtree(temp_dir.parent, ignore_errors=True)
    assert not temp_dir.exists()

    local = subprocess.run(
        [*cavmerge, "--out", str(base / "local"), "--backend", "local", "--workers", "2"],
        env=env, capture_output=True, text=True, timeout=600, cwd=base,
    )  # fmt: skip
    assert local.returncode == 0, local.stderr
    cluster_rows, local_rows = read(base / "cluster" / "cells.csv"), read(base / "local" / "cells.csv")
    assert len(cluster_rows) == 4 and all(r["status"] == "ok" for r in cluster_rows)
    assert values(cluster_rows) == values(local_rows), f"cluster and local cells differ (stopped by {how})"
    shutil.rmtree(base)
