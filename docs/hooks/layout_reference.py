"""MkDocs hook: the code's layout, rendered at build time from the code itself.

A page holding the line `<!-- layout-reference -->` gets, in its place, the layers that lint.sh enforces (read from
pyproject.toml's import-linter contract) and, for each package, its docstring (what it holds and may import) and
its modules with the first line of each one's docstring. So the page says what the tree is and cannot drift from it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import tomllib

MARKER = "<!-- layout-reference -->"
REPO = Path(__file__).resolve().parents[2]
FOLDERS = {"cookstate.cli": "cli", "cookstate.runtime": "runtime", "cookstate.lab": "lab",
           "cookstate.export": "export", "cookstate.plot": "plot", "cookstate.embeddings": "embeddings"}  # fmt: skip


def _docstring(path: Path) -> str:
    return ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""


def _first_sentence(doc: str) -> str:
    paragraph = " ".join(doc.split("\n\n")[0].split())
    end = paragraph.find(". ")
    return paragraph if end < 0 else paragraph[: end + 1]


def _folder(package: str) -> Path:
    top = ".".join(package.split(".")[:2])
    return REPO / FOLDERS[top] / Path(*package.split(".")[2:])


def _package(package: str) -> list[str]:
    folder = _folder(package)
    out = [f"### `{package}`", "", _docstring(folder / "__init__.py"), ""]
    modules = sorted(p for p in folder.glob("*.py") if p.stem not in ("__init__", "__main__"))
    out += [f"- `{p.stem}`: {_first_sentence(_docstring(p))}" for p in modules]
    return [*out, ""]


def render() -> str:
    config = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["importlinter"]
    layers = next(c for c in config["contracts"] if c["type"] == "layers")["layers"]
    out = ["| layer, top first | may import |", "|---|---|"]
    for number, layer in enumerate(layers):
        below = ", ".join(f"`{name.strip()}`" for row in layers[number + 1 :] for name in row.split("|"))
        names = " · ".join(f"`{name.strip()}`" for name in layer.split("|"))
        out.append(f"| {names} | {below or 'the standard library and third-party packages only'} |")
    out.append("")
    for layer in layers:
        for package in (name.strip() for name in layer.split("|")):
            out += _package(package)
    return "\n".join(out)


def on_page_markdown(markdown: str, page, config, files) -> str:
    if MARKER not in markdown:
        return markdown
    return markdown.replace(MARKER, render())
