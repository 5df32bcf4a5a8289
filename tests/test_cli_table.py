"""The CLI is declared once (nbv.cli.COMMANDS): the parser has exactly its commands, and a new
command or flag is one row."""

from __future__ import annotations

import pytest

from conftest import parser_leaves


def test_the_parser_has_the_tables_commands_and_no_other():
    from nbv.cli import COMMANDS, GROUPS, build_parser

    leaves = dict(parser_leaves(build_parser()))
    assert list(leaves) == [c.name for c in COMMANDS]
    assert {c.name.split()[0] for c in COMMANDS if " " in c.name} == set(GROUPS)
    for c in COMMANDS:  # each command's --help starts with its one line
        assert leaves[c.name].description == c.help


def test_a_new_flag_is_one_arg_in_its_row(monkeypatch: pytest.MonkeyPatch):
    import dataclasses

    from nbv import cli

    rows = list(cli.COMMANDS)
    at = next(i for i, c in enumerate(rows) if c.name == "report")
    rows[at] = dataclasses.replace(
        rows[at], args=(*rows[at].args, cli.arg("--toy", type=int, default=3, help="a toy flag"))
    )
    monkeypatch.setattr(cli, "COMMANDS", tuple(rows))
    args = cli.build_parser().parse_args(["report", "--run", "r", "--toy", "5"])
    assert args.toy == 5 and args.handler is cli.cmd_report
    assert "a toy flag" in dict(parser_leaves(cli.build_parser()))["report"].format_help()
