"""Whether two SB3 model zips (checkpoints of `cavmerge train`, a shipped ``policy.zip``) hold
the same networks, tensor by tensor and bit for bit (``torch.equal``): the reproduction check
of a training rerun (docs/results.md). The zips' own bytes differ (their metadata); this
compares what a policy computes with. Prints ONE line of JSON; exit 0 if identical, 1 if not,
2 for a file that is not such a zip.

    .venv/bin/python studies/same_policy.py A.zip B.zip
"""

from __future__ import annotations

import io
import json
import sys
import zipfile
from pathlib import Path


def tensors(path: Path) -> dict:
    """The ``policy.pth`` state dict of an SB3 model zip."""
    import torch

    with zipfile.ZipFile(path) as z:
        return torch.load(io.BytesIO(z.read("policy.pth")), map_location="cpu", weights_only=True)


def compare(a: Path, b: Path) -> dict:
    import torch

    ta, tb = tensors(a), tensors(b)
    common = sorted(set(ta) & set(tb))
    differ = [k for k in common if not (ta[k].shape == tb[k].shape and torch.equal(ta[k], tb[k]))]
    only = sorted(set(ta) ^ set(tb))
    return {"a": str(a), "b": str(b), "tensors": len(common), "differ": differ, "only_in_one": only,
            "identical": not differ and not only}  # fmt: skip


def main() -> None:
    if len(sys.argv) != 3:
        print("usage: same_policy.py A.zip B.zip", file=sys.stderr)
        raise SystemExit(2)
    a, b = Path(sys.argv[1]), Path(sys.argv[2])
    for p in (a, b):
        try:
            with zipfile.ZipFile(p) as z:
                z.getinfo("policy.pth")
        except (OSError, zipfile.BadZipFile, KeyError):
            print(f"same_policy.py: {p}: not an SB3 model zip (no policy.pth)", file=sys.stderr)
            raise SystemExit(2) from None
    out = compare(a, b)
    print(json.dumps(out))
    raise SystemExit(0 if out["identical"] else 1)


if __name__ == "__main__":
    main()
