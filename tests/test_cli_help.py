"""Every command's --help is complete: each subcommand has a description or help line and
every option and argument says what it is."""

from __future__ import annotations

import argparse

import pytest


def _walk(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from _walk(child, (*path, name))


def _parsers():
    from bone_eval.cli import build_parser
    from usacq.cli import _build_parser

    out = [(("usacq", *p), sp) for p, sp in _walk(_build_parser())]
    out += [(("bone-eval", *p), sp) for p, sp in _walk(build_parser())]
    return out


PARSERS = _parsers()


@pytest.mark.parametrize("path, parser", PARSERS, ids=[" ".join(p) for p, _ in PARSERS])
def test_every_option_has_help(path, parser):
    missing = [
        "/".join(a.option_strings) or a.dest
        for a in parser._actions
        if not isinstance(a, argparse._HelpAction | argparse._SubParsersAction)
        and not (a.help and a.help.strip())
    ]
    assert not missing, f"{' '.join(path)}: no help text for {', '.join(missing)}"


@pytest.mark.parametrize("path, parser", PARSERS, ids=[" ".join(p) for p, _ in PARSERS])
def test_every_command_says_what_it_does(path, parser):
    assert (parser.description or "").strip(), f"{' '.join(path)}: no description"
    # the help renders (no broken %-format in a help string)
    assert parser.format_help()


def test_every_protocol_option_offers_the_protocols():
    """The command lines spell the protocols out (parsing must not import the
    estimators); they are normal_align's, all of them."""
    from normal_align.procedure import PROTOCOLS

    offered = {
        " ".join(path): a.choices
        for path, parser in PARSERS
        for a in parser._actions
        if "--protocol" in a.option_strings
    }
    assert {"usacq align", "usacq sweep", "usacq demo"} <= set(offered)
    for where, choices in offered.items():
        assert list(choices) == list(PROTOCOLS), where
