"""docs/reference.md is generated from the code (tools/gen_reference.py), so it cannot drift:
the checked-in page must be what the generator writes now, every key and column it lists has a
description in the code, and the column tables name exactly the columns the writers write."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cavmerge.cli import build_parser
from cavmerge.config import Scenario
from cavmerge.run import metrics, steplog
from cavmerge.study import sweep
from tests.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]
GEN = ROOT / "tools" / "gen_reference.py"
PAGE = ROOT / "docs" / "reference.md"


def _generator():
    return load_script(GEN, "gen_reference")


def test_the_checked_in_reference_is_what_the_code_generates():
    assert PAGE.read_text() == _generator().page(), (
        "docs/reference.md differs from the code: run `python tools/gen_reference.py` and commit it"
    )


def test_every_key_has_a_description_in_the_code():
    assert "no description in the code" not in _generator().page()


@pytest.mark.parametrize(
    ("columns", "docs"),
    [
        (metrics.VEHICLE_COLUMNS, metrics.VEHICLE_COLUMN_DOCS),
        (metrics.SUMMARY_COLUMNS, metrics.SUMMARY_COLUMN_DOCS),
        (steplog.STEP_COLUMNS, steplog.STEP_COLUMN_DOCS),
        (("cell_id", "<grid keys>", *sweep.STATUS_COLUMNS), sweep.CELL_COLUMN_DOCS),
    ],
)
def test_the_column_tables_name_exactly_the_written_columns(columns, docs):
    assert tuple(docs) == tuple(columns)
    assert all(unit and meaning for unit, meaning in docs.values())


def _keys(model: type, prefix: str = "") -> list[str]:
    out = []
    for name, field in model.model_fields.items():
        sub = field.annotation
        if isinstance(sub, type) and hasattr(sub, "model_fields"):
            out += _keys(sub, f"{prefix}{name}.")
        else:
            out.append(f"{prefix}{name}")
    return out


def test_every_scenario_key_column_and_flag_is_on_the_page():
    page = PAGE.read_text()
    keys = _keys(Scenario)
    assert "mpc.barrier_backoff" in keys and len(keys) > 40
    assert [k for k in keys if f"| `{k}` |" not in page] == []
    columns = {
        *metrics.VEHICLE_COLUMNS,
        *metrics.SUMMARY_COLUMNS,
        *steplog.STEP_COLUMNS,
        *sweep.STATUS_COLUMNS,
    }
    assert [c for c in columns if f"| `{c}` |" not in page] == []
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    flags = [
        (n, o)
        for n, p in sub.choices.items()
        for a in p._actions
        for o in a.option_strings
        if o != "-h" and o != "--help"
    ]
    assert len(flags) >= 25
    for name, opt in flags:
        section = page.split(f"### `cavmerge {name}`", 1)[1].split("\n### ", 1)[0]
        assert f"`{opt}" in section or f", {opt}" in section, (name, opt)


def test_a_changed_description_makes_the_check_fail(tmp_path, monkeypatch):
    gen = _generator()
    page = tmp_path / "reference.md"
    monkeypatch.setattr(gen, "PAGE", page)
    monkeypatch.setattr(gen, "ROOT", tmp_path)
    assert gen.main([]) == 0 and gen.main(["--check"]) == 0
    monkeypatch.setitem(metrics.VEHICLE_COLUMN_DOCS, "half_u2", ("m²/s³", "a changed meaning"))
    assert gen.main(["--check"]) == 1
    assert "a changed meaning" in gen.page()


def test_the_check_command_runs():
    p = subprocess.run([sys.executable, GEN, "--check"], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr
