"""MkDocs hook: the command reference is cookstate's own argparse help, rendered at build time.

A page holding the line `<!-- cli-reference -->` gets, in its place, one section per subcommand of
`cookstate.cli.build_parser()` with that subcommand's `--help` text, so the reference says what the
installed parser accepts and cannot drift from it. The same text is what `cookstate COMMAND --help` prints
(at a fixed width of 100 columns here, for a stable page).
"""

from __future__ import annotations

import argparse

MARKER = "<!-- cli-reference -->"
WIDTH = 100


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """Each subcommand's parser, in the order `cookstate --help` lists them."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise ValueError("the cookstate parser has no subcommands")


def summaries(parser: argparse.ArgumentParser) -> dict[str, str]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return {choice.dest: choice.help or "" for choice in action._choices_actions}
    return {}


def help_text(parser: argparse.ArgumentParser) -> str:
    parser.formatter_class = lambda prog: argparse.HelpFormatter(prog, width=WIDTH)
    return parser.format_help()


def render() -> str:
    from cookstate.cli import build_parser

    parser = build_parser()
    out = []
    helps = summaries(parser)
    for name, sub in subcommands(parser).items():
        out += [f"### `cookstate {name}`", "", helps.get(name, ""), "", "```text", help_text(sub).rstrip(), "```", ""]
    return "\n".join(out)


def on_page_markdown(markdown: str, page, config, files) -> str:
    if MARKER not in markdown:
        return markdown
    return markdown.replace(MARKER, render())
