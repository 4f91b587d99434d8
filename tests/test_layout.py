"""The house shows its architecture, and a machine keeps it so: sizes, names, and lint.sh's import contracts."""

from __future__ import annotations

import ast
import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("cli", "runtime", "export", "lab", "plot", "embeddings")  # the folders installed as cookstate.*
MAX_MODULE_LINES = 700
MAX_FUNCTION_LINES = 120


def _modules() -> list[Path]:
    return sorted(p for folder in PACKAGES for p in (REPO / folder).rglob("*.py") if "__pycache__" not in p.parts)


def _data_table_lines(tree: ast.Module) -> int:
    """Lines of module-level assignments of a literal table (dict, list, tuple, set): data, not code."""
    tables = (ast.Dict, ast.List, ast.Tuple, ast.Set)
    return sum(
        node.end_lineno - node.lineno + 1
        for node in tree.body
        if isinstance(node, (ast.Assign, ast.AnnAssign)) and isinstance(node.value, tables)
    )


def test_no_module_over_700_lines_and_no_function_over_120():
    too_long = []
    for path in _modules():
        source = path.read_text(encoding="utf-8")
        tree = ast.parse(source)
        lines = source.count("\n") - _data_table_lines(tree)
        if lines > MAX_MODULE_LINES:
            too_long.append(f"{path.relative_to(REPO)}: {lines} lines")
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    too_long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name}(): {length} lines")
    assert not too_long, "\n".join(too_long)


def test_no_two_module_names_differ_only_by_a_suffix():
    """series/seriesfile, sample/sampling, text/textside: one name inside another reads as the same thing."""
    stems = sorted({p.stem for p in _modules() if p.stem not in ("__init__", "__main__")})
    alike = [(a, b) for a in stems for b in stems if a != b and b.startswith(a)]
    assert not alike, alike


def test_every_sub_package_says_what_it_holds_and_may_import():
    inits = [*(REPO / "runtime").glob("*/__init__.py"), *(REPO / f / "__init__.py" for f in PACKAGES if f != "runtime")]
    for init in sorted(inits):
        doc = ast.get_docstring(ast.parse(init.read_text(encoding="utf-8"))) or ""
        if init.parent.name == "data":
            continue
        assert "May import" in doc, f"{init.relative_to(REPO)} does not say what it may import"


def _copy_of_the_tree(tmp_path: Path) -> Path:
    """The files lint.sh reads, in a folder of their own, with the project's .venv beside them."""
    copy = tmp_path / "repo"
    for folder in PACKAGES:
        shutil.copytree(REPO / folder, copy / folder, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "lint.sh"):
        shutil.copy2(REPO / name, copy / name)
    (copy / ".venv").symlink_to(REPO / ".venv")
    return copy


def _append(path: Path, text: str) -> None:
    path.write_text(path.read_text(encoding="utf-8") + text, encoding="utf-8")


def test_lint_sh_fails_on_an_upward_import_and_on_a_lazy_import_cycle(tmp_path):
    copy = _copy_of_the_tree(tmp_path)
    # upward: the bottom layer reaches into the stored runs
    _append(copy / "runtime/base/limits.py", "\nfrom ..stored import outfolder as _outfolder  # noqa: E402, F401\n")
    # a cycle hidden in a function: runrecord -> corpus, while corpus imports runrecord at the top
    _append(
        copy / "runtime/stored/runrecord.py",
        "\n\ndef _lazy():\n    from .corpus import pairs_in\n\n    return pairs_in\n",
    )
    ran = subprocess.run(["bash", "lint.sh"], cwd=copy, capture_output=True, text=True, timeout=600)
    said = ran.stdout + ran.stderr
    assert ran.returncode != 0, said
    assert "frames in BROKEN" in said.replace("\n", " "), said  # the layers contract's name ends so
    assert "runtime.base.limits -> cookstate.runtime.stored.outfolder" in said, said
    assert "No cycles are allowed in cookstate.runtime.stored" in said, said
    assert ".runrecord -> .corpus" in said or ".corpus -> .runrecord" in said, said
