"""Every command's --help shows what each option does and the default it takes."""
import argparse

import pytest

from soil_dem.experiments.cli import build_parser


def _commands():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sorted(sub.choices.items())


@pytest.mark.parametrize("name,parser", _commands(), ids=[n for n, _ in _commands()])
def test_every_option_has_help_and_shows_its_default(name, parser):
    text = parser.format_help()
    for action in parser._actions:
        if not action.option_strings or action.help == argparse.SUPPRESS or action.dest == "help":
            continue
        assert action.help, f"soil-dem {name} {action.option_strings[0]} has no help text"
        has_default = action.default not in (None, False, []) and not isinstance(action, argparse._StoreTrueAction)
        if has_default:
            shown = parser._get_formatter()._get_help_string(action) or ""
            assert "default" in shown, f"soil-dem {name} {action.option_strings[0]}: help does not show its default"
    assert "usage: soil-dem" in text or f"usage: {parser.prog}" in text
