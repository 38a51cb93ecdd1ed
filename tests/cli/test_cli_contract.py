"""Issue 11 class 9: the stderr contract of every subcommand - bad input exits 2 with exactly one line on stderr,
nothing on stdout, no traceback; NaN / inf never reach a command's body; every numeric option has a range
(typer's own `min` / `max`: checked at parse time and printed in --help), and values outside it are parse errors."""

from __future__ import annotations

import contextlib
import io
import typing

import pytest
import typer.main
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from endoar.cli.entry_points import _command, app, main


def _leaves(command, path=()):
    if hasattr(command, "commands"):
        for name, sub in command.commands.items():
            yield from _leaves(sub, (*path, name))
    else:
        yield path, command


def _numeric_options():
    out = []
    for path, command in _leaves(typer.main.get_command(app)):
        for param in command.params:
            annotation = getattr(param.type_descriptor, "annotation", None)
            if annotation in (float, int, typing.Optional[float], typing.Optional[int]) and param.opts[0].startswith("--"):
                out.append((path, param.opts[0], annotation in (float, typing.Optional[float])))
    return out


NUMERIC = _numeric_options()


def run_cli(*args) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([*map(str, args)])
    return code, out.getvalue(), err.getvalue()


def _one_line_exit_2(code, out, err, what) -> None:
    lines = err.strip().splitlines()
    assert code == 2, (what, code, err)
    assert out == "" and len(lines) == 1 and lines[0].startswith("endoar: error: "), (what, err)
    assert "Traceback" not in err and "internal error" not in err, (what, err)


def test_every_subcommand_has_been_found():
    commands = {" ".join(p) for p, _ in _leaves(typer.main.get_command(app))}
    assert {"calibrate pivot", "ar live", "fusion run", "record", "serve", "plan import"} <= commands
    assert len(NUMERIC) >= 90  # every numeric option of every command is fuzzed below


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=st.sampled_from(NUMERIC), value=st.sampled_from(["nan", "inf", "-inf", "NaN", "1e999"]))
def test_nan_and_inf_exit_2_with_one_line(case, value):
    path, option, is_float = case
    code, out, err = run_cli(*path, option, value)
    _one_line_exit_2(code, out, err, (path, option, value))
    if is_float:
        assert option in err or "Missing" in err  # names the option (or a required one that is missing)


@pytest.mark.parametrize("argv", [
    ["calibrate", "pivot", "{empty}"],
    ["calibrate", "temporal", "--reference", "{empty}", "--moving", "{empty}"],
    ["register", "points", "--fixed", "{empty}", "--moving", "{empty}"],
    ["calibrate", "pivot", "{dir}"],
    ["twin", "render", "--mesh", "{empty}", "--camera", "{empty}", "--pose", "{empty}", "--out", "{dir}"],
])
def test_empty_files_give_one_line_not_warnings(argv, tmp_path):
    (tmp_path / "empty.txt").write_text("")
    (tmp_path / "d").mkdir()
    args = [a.format(empty=tmp_path / "empty.txt", dir=tmp_path / "d") for a in argv]
    code, out, err = run_cli(*args)
    _one_line_exit_2(code, out, err, argv)


@pytest.mark.parametrize("case", NUMERIC, ids=[f"{' '.join(p)} {o}" for p, o, _ in NUMERIC])
def test_each_numeric_option_refuses_nan(case):
    path, option, _is_float = case
    _one_line_exit_2(*run_cli(*path, option, "nan"), (path, option))


# ---------------------------------------------------------------------------------------------- ranges (class 9)
#: Numeric options still without a range: stream.py and serve.py are being reworked elsewhere. Pending, not exempt:
#: an entry here may already have gained its range (then it is checked like any other below), but no option
#: outside this list may lack one.
PENDING_RANGES: set = set()  # every numeric option has its range now


def _numeric_params():
    """(path, option, param, is_float) for every numeric option of every subcommand, from the entry point's tree."""
    out = []
    for path, command in _leaves(_command()):
        for param in command.params:
            annotation = getattr(param.type_descriptor, "annotation", None)
            if annotation in (float, int) and param.opts[0].startswith("--") and not getattr(param, "count", False):
                out.append((path, param.opts[0], param, annotation is float))
    return out


NUMERIC_PARAMS = _numeric_params()


def _just_outside(bound, is_float: bool, below: bool):
    """The nearest value outside an inclusive bound: bound -+ 1 for ints, a relative 1e-6 (at least 1e-9) for floats."""
    step = max(abs(float(bound)) * 1e-6, 1e-9) if is_float else 1
    return bound - step if below else bound + step


def _bound_cases(which: str):
    cases = []
    for path, option, param, is_float in NUMERIC_PARAMS:
        bound = getattr(param, which)
        if bound is not None:
            cases.append((path, option, bound, is_float))
    return cases


BELOW_MIN = _bound_cases("min")
ABOVE_MAX = _bound_cases("max")


def _ids(cases):
    return [f"{' '.join(p)} {o}" for p, o, *_ in cases]


@pytest.fixture
def no_command_body(monkeypatch):
    """Every leaf command's body replaced by a failure: the range tests must end in the parser."""
    def body(*args, **kwargs):
        raise AssertionError("a command body ran: the value passed the parser")

    for _path, command in _leaves(_command()):
        monkeypatch.setattr(command, "callback", body)


def test_every_numeric_option_has_a_range():
    missing = sorted(f"{' '.join(p)} {o}" for p, o, param, _ in NUMERIC_PARAMS
                     if param.min is None and param.max is None and (" ".join(p), o) not in PENDING_RANGES)
    assert not missing, f"numeric options without min / max: {missing}"
    known = {(" ".join(p), o) for p, o, _, _ in NUMERIC_PARAMS}
    assert PENDING_RANGES <= known, f"stale PENDING_RANGES entries: {sorted(PENDING_RANGES - known)}"
    assert len(NUMERIC_PARAMS) - len(PENDING_RANGES) >= 80 and len(BELOW_MIN) >= 80


def test_every_default_lies_in_its_range():
    outside = []
    for path, option, param, _ in NUMERIC_PARAMS:
        d = param.default
        if isinstance(d, (int, float)) and not isinstance(d, bool):
            if (param.min is not None and d < param.min) or (param.max is not None and d > param.max):
                outside.append((" ".join(path), option, d, param.min, param.max))
    assert not outside


@pytest.mark.parametrize("case", BELOW_MIN, ids=_ids(BELOW_MIN))
def test_exception_below_min_exits_2_naming_the_option(case, no_command_body):
    path, option, bound, is_float = case
    value = _just_outside(bound, is_float, below=True)
    code, out, err = run_cli(*path, option, repr(value) if is_float else value)
    _one_line_exit_2(code, out, err, (path, option, value))
    assert f"'{option}'" in err and "greater than or equal" in err, (path, option, value, err)


@pytest.mark.parametrize("case", ABOVE_MAX, ids=_ids(ABOVE_MAX))
def test_exception_above_max_exits_2_naming_the_option(case, no_command_body):
    path, option, bound, is_float = case
    value = _just_outside(bound, is_float, below=False)
    code, out, err = run_cli(*path, option, repr(value) if is_float else value)
    _one_line_exit_2(code, out, err, (path, option, value))
    assert f"'{option}'" in err and "less than or equal" in err, (path, option, value, err)


@pytest.mark.parametrize("case", BELOW_MIN, ids=_ids(BELOW_MIN))
def test_feature_the_bounds_themselves_pass_the_parser(case, no_command_body):
    """min and max are inclusive: they reach the (replaced) body, or stop at an unrelated required option."""
    path, option, bound, _ = case
    code, out, err = run_cli(*path, option, bound)
    assert "a command body ran" in err or "Missing" in err, (path, option, bound, err)


def test_feature_ranges_are_written_in_help(capsys, monkeypatch):
    """--help prints each range next to its option (typer's `[min<=x<=max]`)."""
    monkeypatch.setenv("COLUMNS", "400")  # one table row per option: no range wrapped over two lines
    for path in sorted({p for p, *_ in BELOW_MIN + ABOVE_MAX}):
        assert main([*path, "--help"]) == 0
        text = " ".join(capsys.readouterr().out.split())
        for p, option, param, _ in NUMERIC_PARAMS:
            if p == path and (param.min is not None or param.max is not None):
                lo = "" if param.min is None else f"{param.min}<="
                hi = "" if param.max is None else f"<={param.max}"
                assert f"{lo}x{hi}" in text, (path, option, text[:400])
