"""Usage errors of every sub-command: one line on stderr naming the command and the problem, exit 2."""

from __future__ import annotations

import argparse

import pytest

from finepose.cli import build_parser, main


def _leaf_commands(parser: argparse.ArgumentParser, prefix=()):
    """Every runnable command path (("demo",), ("rrbc", "fit"), ...) of the parser tree."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prefix
        return
    for name, p in subs[0].choices.items():
        yield from _leaf_commands(p, prefix + (name,))


COMMANDS = sorted(set(_leaf_commands(build_parser())))


def test_every_command_found():
    assert ("demo",) in COMMANDS and ("rrbc", "fit") in COMMANDS and len(COMMANDS) >= 15


@pytest.mark.parametrize("words", COMMANDS, ids=[" ".join(w) for w in COMMANDS])
def test_unknown_option_is_one_line(words, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*words, "--no-such-option-xyz"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    # the problem named: the unknown option, or (first) a missing required argument
    assert "error:" in lines[0] and ("--no-such-option-xyz" in lines[0] or "required" in lines[0]), err
    assert "usage:" not in err


@pytest.mark.parametrize("argv, words", [
    (["demo", "--seed", "abc"], ["finepose demo", "--seed", "'abc'"]),
    (["demo", "--rig", "x"], ["finepose demo", "--rig", "two-camera"]),
    (["rrbc", "fit"], ["finepose rrbc fit", "required", "POSES_CSV"]),
    (["nosuch"], ["finepose:", "invalid choice", "'nosuch'"]),
])
def test_usage_error_names_command_and_problem(argv, words, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err


def test_help_still_works(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["rrbc", "fit", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: finepose rrbc fit") and "--out" in out
