"""Write docs/reference.md from the code: every scenario key, sweep-file key and training
config key (the pydantic models' fields and descriptions), every column of vehicles.csv,
summary.csv, steps.csv and cells.csv (the ``*_COLUMN_DOCS`` tables beside their column
tuples) and every flag of the CLI (the argparse parser of ``cavmerge``).

    python tools/gen_reference.py            # writes docs/reference.md
    python tools/gen_reference.py --check    # exit 1 if docs/reference.md is out of date

tests/test_reference.py fails when the checked-in page differs from what this writes, so the
page cannot drift from the code: change a description in the code, then rerun this.
"""

from __future__ import annotations

import argparse
import math
import sys
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import annotated_types as at
from pydantic import BaseModel
from pydantic_core import PydanticUndefined

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "reference.md"
COMMAND = "python tools/gen_reference.py"

# unit of a key from its name's suffix (the project's convention: units in the key names)
_SUFFIX_UNITS = (
    ("_mps2", "m/s²"),
    ("_mps", "m/s"),
    ("_vps", "veh/s"),
    ("_s2", "s²"),
    ("_rad", "rad"),
    ("_ms", "ms"),
    ("_m", "m"),
    ("_s", "s"),
)


def _unit(key: str) -> str:
    return next((u for suffix, u in _SUFFIX_UNITS if key.endswith(suffix)), "–")


def _cell(text: object) -> str:
    """Text for one Markdown table cell (pipes escaped)."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def _value(v: Any) -> str:
    """A default as it would be written in TOML."""
    if v is None:
        return "none"
    if isinstance(v, BaseModel):
        return "(a table, below)"
    if isinstance(v, bool):
        return "`true`" if v else "`false`"
    if isinstance(v, str):
        return f'`"{v}"`'
    if isinstance(v, float) and math.isclose(v, math.pi / 4):
        return "`π/4`"
    if isinstance(v, (tuple, list)):
        return "`[" + ", ".join(f'"{x}"' if isinstance(x, str) else repr(x) for x in v) + "]`"
    if isinstance(v, dict):
        return "`{}`" if not v else f"`{v}`"
    return f"`{v!r}`"


def _literal_choices(tp: Any) -> tuple[Any, ...] | None:
    if typing.get_origin(tp) is typing.Literal:
        return typing.get_args(tp)
    return None


def _allowed(field: Any) -> str:
    extra = field.json_schema_extra
    if isinstance(extra, dict) and "allowed" in extra:
        return str(extra["allowed"])
    tp = field.annotation
    choices = _literal_choices(tp)
    if choices:
        return ", ".join(f'`"{c}"`' for c in choices)
    if typing.get_origin(tp) is tuple:
        inner = _literal_choices(typing.get_args(tp)[0])
        if inner:
            return "a list of " + ", ".join(f'`"{c}"`' for c in inner) + ", each at most once"
    bounds = []
    for m in field.metadata:
        for cls, attr, sign in (
            (at.Ge, "ge", ">="),
            (at.Gt, "gt", ">"),
            (at.Le, "le", "<="),
            (at.Lt, "lt", "<"),
        ):
            if isinstance(m, cls):
                bounds.append(f"{sign} {getattr(m, attr)}")
        if isinstance(m, at.MinLen) and m.min_length:
            bounds.append(f"at least {m.min_length} long")
        if isinstance(m, at.MaxLen):
            bounds.append(f"at most {m.max_length} long")
    kind = {bool: "bool", int: "integer", float: "number", str: "string"}.get(tp, "")
    if tp is not None and "Path" in str(tp):
        kind = "a path (relative to the file)"
    return ", ".join(x for x in (kind, *bounds) if x) or "–"


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, BaseModel)


def _default(field: Any) -> Any:
    if field.default is PydanticUndefined:
        return field.default_factory() if field.default_factory else PydanticUndefined
    return field.default


def _model_tables(
    model: type[BaseModel], title: str, prefix: str = "", instance: BaseModel | None = None
) -> Iterator[str]:
    """One Markdown table of ``model``'s plain keys, then one per nested model (depth first).
    ``instance``: the model as a file without the table resolves it (its defaults, e.g. a
    road's radius, come from the table above it)."""
    plain = {n: f for n, f in model.model_fields.items() if not _is_model(f.annotation)}
    nested = {n: f for n, f in model.model_fields.items() if _is_model(f.annotation)}
    doc = " ".join((model.__doc__ or "").split()).replace("``", "`")
    yield f"### {title}\n"
    if doc:
        yield f"{doc}\n"
    if plain:
        yield "| key | unit | default | allowed | meaning |"
        yield "|---|---|---|---|---|"
        for name, f in plain.items():
            default = getattr(instance, name) if instance is not None else _default(f)
            default_text = "(required)" if default is PydanticUndefined else _value(default)
            missing = "**no description in the code**"
            yield (
                f"| `{prefix}{name}` | {_cell(_unit(name))} | {_cell(default_text)} | "
                f"{_cell(_allowed(f))} | {_cell(f.description or missing)} |"
            )
        yield ""
    for name, f in nested.items():
        sub = getattr(instance, name) if instance is not None else None
        yield from _model_tables(f.annotation, f"`[{prefix}{name}]`", f"{prefix}{name}.", sub)


def _columns(title: str, intro: str, docs: dict[str, tuple[str, str]]) -> Iterator[str]:
    yield f"### {title}\n"
    yield f"{intro}\n"
    yield "| column | unit | meaning |"
    yield "|---|---|---|"
    for col, (unit, meaning) in docs.items():
        name = col if col.startswith("<") else f"`{col}`"
        yield f"| {name} | {_cell(unit)} | {_cell(meaning)} |"
    yield ""


def _flag(action: argparse.Action) -> str:
    if not action.option_strings:
        return f"`{action.metavar or action.dest.upper()}`"
    names = ", ".join(action.option_strings)
    if action.nargs == 0:
        return f"`{names}`"
    if action.choices:
        return f"`{names} " + "\\|".join(str(c) for c in action.choices) + "`"
    metavar = action.metavar or action.dest.upper()
    more = " ..." if action.nargs in ("+", "*") else ""
    return f"`{names} {metavar}{more}`"


def _arg_default(action: argparse.Action) -> str:
    if not action.option_strings:
        return "(required)" if action.nargs is None else "(optional)"
    if action.required:
        return "(required)"
    if action.nargs == 0 or action.default in (None, argparse.SUPPRESS):
        return "–"
    return _value(action.default)


def _cli(parser: argparse.ArgumentParser) -> Iterator[str]:
    yield "### `cavmerge`\n"
    yield "| flag | default | meaning |"
    yield "|---|---|---|"
    subs = None
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            subs = a
        elif not isinstance(a, argparse._HelpAction):
            yield f"| {_flag(a)} | {_arg_default(a)} | {_cell(a.help or '')} |"
    yield ""
    assert subs is not None
    yield from _subcommands("cavmerge", subs)


def _subcommands(prefix: str, subs: argparse._SubParsersAction) -> Iterator[str]:
    """A section per subcommand (and per subcommand of one, ``cavmerge policy select``)."""
    helps = {c.dest: c.help for c in subs._choices_actions}
    for name, sub in subs.choices.items():
        yield f"### `{prefix} {name}`\n"
        yield f"{helps.get(name, '')}\n"
        nested = [a for a in sub._actions if isinstance(a, argparse._SubParsersAction)]
        actions = [a for a in sub._actions if not isinstance(a, argparse._HelpAction) and a not in nested]
        if not actions and not nested:
            yield "No arguments.\n"
            continue
        if actions:
            yield "| argument | default | meaning |"
            yield "|---|---|---|"
            for a in actions:
                yield f"| {_flag(a)} | {_arg_default(a)} | {_cell(a.help or '')} |"
            yield ""
        for inner in nested:
            yield f"Subcommands: {', '.join(f'`{n}`' for n in inner.choices)}.\n"
            yield from _subcommands(f"{prefix} {name}", inner)


def page() -> str:
    """The text of docs/reference.md as the code describes it now."""
    from cavmerge.cli import build_parser
    from cavmerge.config import Scenario
    from cavmerge.env.settings import HandEnvConfig, StudyEnvConfig
    from cavmerge.rl.train_config import TrainConfig
    from cavmerge.run import metrics, steplog
    from cavmerge.study import sweep
    from cavmerge.study.sweep import SweepFile

    out = [
        "# Reference: scenario keys, CSV columns, CLI flags",
        "",
        f"<!-- Generated by `{COMMAND}` from the code; do not edit by hand. -->",
        "",
        f"Generated from the code by `{COMMAND}` (the descriptions live beside the",
        "declarations: the pydantic models of `cavmerge/config.py`, `cavmerge/study/sweep.py` and",
        "`cavmerge/rl/train.py`, the `*_COLUMN_DOCS` tables of `cavmerge/run/metrics.py`,",
        "`cavmerge/run/steplog.py` and `cavmerge/study/sweep.py`, the argparse help of `cavmerge/cli.py`",
        "and `cavmerge/rl/cli.py`); `tests/test_reference.py` fails when this page differs from",
        "what the generator writes now. How to use them: docs/usage.md.",
        "",
        "## Scenario keys",
        "",
        "A scenario is one TOML file (`scenarios/paper.toml`, `scenarios/tiny.toml`); `cavmerge",
        "check FILE` prints it resolved. Every key is optional (the default applies). Unknown keys",
        "are refused, and every problem is one error line naming the file, the key, the value and",
        "what is allowed (exit code 2). Paths (`demand.arrivals_csv`) resolve relative to the",
        "scenario file, never the working directory. Units are in the key names (the unit column",
        "reads them from the suffix; other units are in the meaning, in brackets).",
        "",
    ]
    out += _model_tables(Scenario, "Top level", instance=Scenario())
    out += ["## Sweep file keys", ""]
    out += [
        "Beside these a sweep file's `[overrides]`, `[grid]` and `[zip]` hold dotted scenario keys",
        "(`controller` and `seed` are the scenario's own top-level keys); docs/usage.md has an example.",
        "",
    ]
    out += _model_tables(SweepFile, "A sweep file")
    out += ["## Training config keys", ""]
    out += [
        "A training config (`cavmerge train CONFIG`, `configs/train_sac*.toml`; `cavmerge train",
        "CONFIG --check` prints it resolved). Every default is the shipped policy's design",
        "(`cavmerge/policies/sac/`). Its `[env]` table holds the training env's settings",
        '(`cavmerge/env/settings.py`; docs/usage.md, "RL"): `episodes` picks the env, and with it',
        "the keys of one of the two tables below (a key of the other env is refused).",
        "",
    ]
    out += _model_tables(TrainConfig, "A training config", instance=TrainConfig())
    out += _model_tables(StudyEnvConfig, '`[env]` with `episodes = "study"` (the default)', "env.")
    out += _model_tables(HandEnvConfig, '`[env]` with `episodes = "hand"`', "env.")
    out += ["## CSV columns", ""]
    out += [
        "In the CSVs booleans are `0`/`1`, floats are written in their shortest round-trip form,",
        "and a missing value is `nan`. Identical scenario + seed give identical CSVs, except the",
        "timing columns (`solve_ms`, `solve_ms_median`, `solve_ms_p95`, `wall_s`, `cell_wall_s`).",
        "",
    ]
    out += _columns(
        "`vehicles.csv`",
        "One row per vehicle that left the CZ, the first `demand.n_vehicles` of them (CAVs and "
        "human-driven); `cavmerge.run.metrics.VEHICLE_COLUMNS`.",
        metrics.VEHICLE_COLUMN_DOCS,
    )
    out += _columns(
        "`summary.csv`",
        "One row for the run: means and sample standard deviations (ddof 1, as `cavmerge table`) "
        "over the CAVs that left the CZ, `nan` values left out; `cavmerge.run.metrics.SUMMARY_COLUMNS`.",
        metrics.SUMMARY_COLUMN_DOCS,
    )
    out += _columns(
        "`steps.csv`",
        "Only with `--steps`: one row per vehicle-step, the state at `time_s` and the input held "
        "until the next step; `cavmerge.run.steplog.STEP_COLUMNS`.",
        steplog.STEP_COLUMN_DOCS,
    )
    out += _columns(
        "`cells.csv`",
        "A sweep folder's table, one row per cell in grid order (`cavmerge.study.sweep.cells_columns`): "
        "these columns, then those of `summary.csv` (the grid's `controller`/`seed` not repeated). "
        "A failed cell's summary columns are `nan` (except `controller` and `seed`).",
        sweep.CELL_COLUMN_DOCS,
    )
    out += ["## CLI flags", ""]
    out += [
        "`cavmerge [-v] COMMAND ...`; exit codes 0 success, 2 bad input, 130 interrupted, 143",
        "SIGTERM, 141 closed stdout (docs/reliability.md).",
        "",
    ]
    out += _cli(build_parser())
    return "\n".join(out).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if docs/reference.md is out of date")
    args = ap.parse_args(argv)
    text = page()
    if args.check:
        if not PAGE.exists() or PAGE.read_text() != text:
            print(f"{PAGE.relative_to(ROOT)} is out of date: run {COMMAND}", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text)
    print(f"wrote {PAGE.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
