"""studies/same_policy.py: two model zips compared tensor by tensor (the rerun check)."""

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "studies" / "same_policy.py"
SHIPPED = ROOT / "cavmerge" / "policies" / "sac" / "policy.zip"


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True, timeout=120
    )


def test_a_copy_is_identical_a_changed_tensor_is_not_and_a_bad_file_is_refused(tmp_path: Path) -> None:
    import io

    import torch

    copy = tmp_path / "copy.zip"
    with zipfile.ZipFile(SHIPPED) as src, zipfile.ZipFile(copy, "w") as dst:
        for item in src.infolist():  # the same members, re-written (other zip bytes)
            dst.writestr(item.filename, src.read(item.filename))
    p = _run(SHIPPED, copy)
    assert p.returncode == 0 and json.loads(p.stdout)["identical"], p.stderr
    changed = tmp_path / "changed.zip"
    with zipfile.ZipFile(SHIPPED) as src, zipfile.ZipFile(changed, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "policy.pth":
                sd = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
                key = sorted(sd)[0]
                sd[key] = sd[key].clone()
                sd[key].view(-1)[0] += 1e-7  # one value of one tensor
                buf = io.BytesIO()
                torch.save(sd, buf)
                data = buf.getvalue()
            dst.writestr(item.filename, data)
    p = _run(SHIPPED, changed)
    out = json.loads(p.stdout)
    assert p.returncode == 1 and not out["identical"] and out["differ"] == [sorted(out["differ"])[0]]
    (tmp_path / "x.zip").write_text("not a zip")
    p = _run(SHIPPED, tmp_path / "x.zip")
    assert p.returncode == 2 and "not an SB3 model zip" in p.stderr and "Traceback" not in p.stderr
