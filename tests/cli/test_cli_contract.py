"""Issue 11 class 9: the stderr contract of every subcommand - bad input exits 2 with exactly one line on stderr,
nothing on stdout, no traceback; NaN / inf never reach a command's body."""

from __future__ import annotations

import contextlib
import io
import typing

import pytest
import typer.main
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from endoar.cli.entry_points import app, main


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
