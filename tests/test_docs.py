"""Every example in README.md and docs/ runs, against a tiny model exported once per session.

Each page's bash and Python blocks run in order in a folder of their own, as a reader following the page would
run them: `models/vit-b-32` there is the session's tiny model (random weights: machinery, not recognition),
`pot.png` a drawn frame, and every recording a block names (`*.mp4`, `*.bag`, `*.mcap`, `bags/`) is made before
the block runs, long enough for the times the page names. A block shown as a file the reader writes carries
`<!-- file: NAME -->` right before its fence and is written there first. A block that cannot run here carries
`<!-- not-run: REASON -->` right before its fence; the reason is required, and the block's `cookstate` command
lines are still parsed by cookstate's own argument parser, so they cannot drift either.
(mktestdocs runs blocks, but has no markers, no working folder and no block positions: hence this collector.)
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted(p for p in (ROOT / "docs").rglob("*.md") if "hooks" not in p.parts)]
FENCE = re.compile(r"^(?P<indent> *)```(?P<lang>\S*)\s*$")
MARKER = re.compile(r"^\s*<!--\s*(?P<kind>[\w-]+)\s*:\s*(?P<value>.*?)\s*-->\s*$")
LANGUAGES = {"bash", "python", "toml", "text"}  # every fence names one: no example escapes by having none
RUNS = {"bash", "python"}
RECORDING = re.compile(r"(?<![\w/.$~-])((?:[\w-]+/)*[\w-]+\.(?:mp4|avi|mkv|bag|mcap))\b")
VIDEO_FPS = 10


@dataclass
class Block:
    page: Path
    line: int  # of the opening fence, 1-based
    lang: str
    source: str
    not_run: str | None = None
    file: str | None = None

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def blocks(page: Path) -> list[Block]:
    """The fenced blocks of a page, each with the marker on the last non-blank line before its fence."""
    lines = page.read_text(encoding="utf-8").splitlines()
    found, number = [], 0
    while number < len(lines):
        opening = FENCE.match(lines[number])
        if not opening:
            number += 1
            continue
        indent = opening["indent"]
        end = next(
            (n for n in range(number + 1, len(lines)) if lines[n].strip() == "```" and lines[n].startswith(indent)),
            None,
        )
        assert end is not None, f"{page.relative_to(ROOT)}:{number + 1}: a code fence that never closes"
        source = "\n".join(line[len(indent) :] for line in lines[number + 1 : end]) + "\n"
        block = Block(page, number + 1, opening["lang"], source)
        before = next((lines[n] for n in range(number - 1, -1, -1) if lines[n].strip()), "")
        marker = MARKER.match(before)
        if marker:
            setattr(block, marker["kind"].replace("-", "_"), marker["value"])
        found.append(block)
        number = end + 1
    return found


def all_blocks() -> list[Block]:
    return [block for page in PAGES for block in blocks(page)]


def markers(page: Path) -> list[tuple[int, str, str]]:
    return [
        (number, m["kind"], m["value"])
        for number, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1)
        if (m := MARKER.match(line)) and m["kind"] in ("not-run", "file")
    ]


def test_every_block_names_a_known_language():
    bad = [f"{b.where}: ```{b.lang}" for b in all_blocks() if b.lang not in LANGUAGES]
    assert not bad, f"fences must name one of {sorted(LANGUAGES)}: {bad}"


def test_markers_give_a_reason_and_sit_on_a_block():
    marked = {(b.page, b.line) for b in all_blocks()}
    for page in PAGES:
        lines = page.read_text(encoding="utf-8").splitlines()
        for number, kind, value in markers(page):
            where = f"{page.relative_to(ROOT)}:{number}"
            fence = next((n for n in range(number, len(lines)) if lines[n].strip()), None)
            assert fence is not None and (page, fence + 1) in marked, f"{where}: a {kind} marker with no block after it"
            if kind == "not-run":
                assert len(value.split()) >= 3, f"{where}: a not-run marker must say why it cannot run here"
            else:
                assert re.fullmatch(r"[\w./-]+", value), f"{where}: a file marker names one relative path"


def test_not_run_marks_only_blocks_that_would_run():
    bad = [b.where for b in all_blocks() if b.not_run is not None and b.lang not in RUNS]
    assert not bad, f"not-run markers on blocks that are never run: {bad}"


def test_toml_blocks_are_valid_toml():
    for block in all_blocks():
        if block.lang == "toml":
            try:
                tomllib.loads(block.source)
            except tomllib.TOMLDecodeError as exc:
                pytest.fail(f"{block.where}: {exc}")


def shell_commands(source: str) -> list[str]:
    """The block's command lines, continuations joined, comments and blank lines left out."""
    joined = re.sub(r"\\\n", " ", source)
    commands = []
    for line in joined.splitlines():
        for part in re.split(r"\s(?:&&|\|\||;|&)\s|\s&$", line):
            words = shlex.split(part, comments=True)
            if words:
                commands.append(words)
    return commands


def cookstate_invocations() -> list[tuple[str, list[str]]]:
    found = []
    for block in all_blocks():
        if block.lang != "bash":
            continue
        for words in shell_commands(block.source):
            # `/cookstate` alone is the node's ROS name (`ros2 param set /cookstate ...`), not a path to the command
            command = (
                i for i, w in enumerate(words) if w == "cookstate" or (w.endswith("/cookstate") and w != "/cookstate")
            )
            at = next(command, None)
            if at is not None and not (at > 0 and words[at - 1] in ("install", "import")):
                found.append((block.where, words[at + 1 :]))
    return found


def test_every_cookstate_command_line_parses():
    """Run or not, each `cookstate ...` line in the docs is one cookstate's parser accepts (ROS remaps split off
    as the command line splits them), so a renamed flag or a wrong argument shape fails here."""
    from cookstate.cli import build_parser
    from cookstate.cli.node_commands import split_ros_arguments

    invocations = cookstate_invocations()
    assert len(invocations) > 20
    for where, argv in invocations:
        argv, _ = split_ros_arguments(argv)
        try:
            build_parser().parse_args(argv)
        except SystemExit:
            pytest.fail(f"{where}: `cookstate {shlex.join(argv)}` does not parse (see the error above)")


def subparsers() -> dict[str, argparse.ArgumentParser]:
    from cookstate.cli import build_parser

    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


FLAG_ACTIONS = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._HelpAction)


def test_every_option_says_its_default():
    """The generated reference is each command's --help: an option with a default must say it there (calibrate's
    --window used to be silent), unless it is a plain flag or required."""
    silent = []
    for name, parser in subparsers().items():
        for action in parser._actions:
            if not action.option_strings or isinstance(action, FLAG_ACTIONS) or action.required:
                continue
            if action.default is None or action.default == argparse.SUPPRESS:
                continue
            if "default" not in (action.help or ""):
                silent.append(f"{name} {'/'.join(action.option_strings)} (default {action.default!r})")
    assert not silent, f"options whose help does not state their default: {silent}"


def test_commands_reading_a_series_name_both_forms():
    """`plot` and `calibrate` read a stored run's folder or its series.csv (seriesfile.read_series takes either);
    their help says so, and the docs' examples run `plot` on a folder."""
    for name in ("plot", "calibrate"):
        usage = subparsers()[name].format_usage()
        assert "RUN_DIR|SERIES_CSV" in usage, f"{name}'s usage does not name both forms: {usage}"


def apt_packages(text: str) -> list[set[str]]:
    joined = re.sub(r"\\\n", " ", text)
    found = []
    for match in re.finditer(r"apt-get install ([^\n>|&;`]*)", joined):
        found.append({word for word in match[1].split() if not word.startswith("-")})
    return found


def test_the_docs_apt_list_is_ci_s():
    (ci,) = apt_packages((ROOT / ".ci" / "run").read_text())
    lists = [(page, packages) for page in PAGES for packages in apt_packages(page.read_text(encoding="utf-8"))]
    assert lists, "the docs name no apt-get install line"
    for page, packages in lists:
        assert packages == ci, (
            f"{page.relative_to(ROOT)}: apt list differs from .ci/run's: "
            f"missing {sorted(ci - packages)}, extra {sorted(packages - ci)}"
        )


def test_readme_is_short_and_its_test_command_is_ci_s():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) <= 200
    commands = [words for b in blocks(ROOT / "README.md") if b.lang == "bash" for words in shell_commands(b.source)]
    assert ["bash", "test.sh"] in commands, "the README's two commands include `bash test.sh`"
    assert ["bash", "test.sh"] in shell_commands((ROOT / ".ci" / "run").read_text()), ".ci/run runs the README's test"


# --- running the examples -------------------------------------------------------------------------------------


def file_blocks() -> dict[str, Block]:
    """The files the docs show a reader writing (`<!-- file: NAME -->`), by name: one name, one file."""
    files: dict[str, Block] = {}
    for block in all_blocks():
        if block.file:
            assert block.file not in files, f"{block.where}: {block.file} is shown at {files[block.file].where} too"
            files[block.file] = block
    return files


def page_seconds(page: Path) -> float:
    """Recordings as long as the latest time the page, or a file it uses, names (annotated times), plus some."""
    text = page.read_text(encoding="utf-8")
    text += "".join(b.source for name, b in file_blocks().items() if name in text)
    times = [float(t) for t in re.findall(r"(?:--at|--annotated|annotated\s*=)\s*([0-9]+(?:\.[0-9]+)?)", text)]
    return max(times, default=5.0) + 5.0


class Recordings:
    """Recordings made once per session per kind and length, then copied into each page's folder."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.made: dict[tuple, Path] = {}

    def frames(self, seconds: float):
        from cookstate.runtime.frames.drawnpot import draw_pot_frame

        count = int(round(seconds * VIDEO_FPS))
        rng = np.random.default_rng(0)
        # a few drawn pots, boiling harder as the recording goes on (drawing each frame would cost seconds)
        stills = [draw_pot_frame(6.0 + step / 2, rng) for step in range(8)]
        return [stills[index * len(stills) // count] for index in range(count)]

    def video(self, suffix: str, seconds: float) -> Path:
        key = ("video", suffix, seconds)
        if key not in self.made:
            path = self.folder / f"video-{seconds:g}{suffix}"
            fourcc = "mp4v" if suffix == ".mp4" else "MJPG"
            writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), VIDEO_FPS, (640, 480))
            assert writer.isOpened()
            for frame in self.frames(seconds):
                writer.write(frame)
            writer.release()
            self.made[key] = path
        return self.made[key]

    def bag(self, suffix: str, seconds: float, topic: str) -> Path:
        key = ("bag", suffix, seconds, topic)
        if key not in self.made:
            from bagmaker import EPOCH_NS, write_bag

            compressed = "jpeg" if topic.endswith("/compressed") else None  # as image_transport names it
            frames = [(EPOCH_NS + i * 1_000_000_000 // VIDEO_FPS, f) for i, f in enumerate(self.frames(seconds))]
            path = self.folder / f"bag-{len(self.made)}{suffix}"
            kind = "ros1" if suffix == ".bag" else "mcap-file"
            self.made[key] = write_bag(path, frames, kind=kind, topic=topic, compressed=compressed)
        return self.made[key]

    def place(self, name: str, into: Path, seconds: float, topic: str) -> None:
        target = into / name
        if target.exists():
            return
        target.parent.mkdir(parents=True, exist_ok=True)
        suffix = target.suffix
        made = self.bag(suffix, seconds, topic) if suffix in (".bag", ".mcap") else self.video(suffix, seconds)
        shutil.copyfile(made, target)


@pytest.fixture(scope="session")
def recordings(tmp_path_factory) -> Recordings:
    return Recordings(tmp_path_factory.mktemp("docs-recordings"))


def recordings_named(block: Block) -> list[str]:
    """The recordings a block reads, itself or through a file it names (a plan): every name with a recording's
    suffix that is not an output (--overlay)."""
    outputs = set(re.findall(r"--overlay\s+(\S+)", block.source))
    text = block.source + "".join(b.source for name, b in file_blocks().items() if name in block.source)
    names = [name for name in RECORDING.findall(text) if name not in outputs]
    if re.search(r"(?<![\w/])bags/", block.source):
        names += ["bags/pot-1.bag", "bags/pot-2.bag"]
    return list(dict.fromkeys(names))


def runnable_pages() -> list[Path]:
    return [p for p in PAGES if any(b.lang in RUNS and b.not_run is None for b in blocks(p))]


@pytest.mark.parametrize("page", runnable_pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_examples_run(page, tmp_path, tiny_folder, recordings, monkeypatch):
    work = tmp_path / "work"
    shutil.copytree(tiny_folder, work / "models" / "vit-b-32")
    from cookstate.runtime.frames.drawnpot import draw_pot_frame

    cv2.imwrite(str(work / "pot.png"), draw_pot_frame(8.0, np.random.default_rng(1)))
    page_blocks = blocks(page)
    for name, block in file_blocks().items():
        (work / name).parent.mkdir(parents=True, exist_ok=True)
        (work / name).write_text(block.source, encoding="utf-8")
    seconds = page_seconds(page)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    monkeypatch.chdir(work)
    namespace: dict = {"__name__": "__main__"}
    for block in page_blocks:
        if block.lang not in RUNS or block.not_run is not None:
            continue
        topics = re.findall(r"--topic\s+(\S+)", block.source)
        for name in recordings_named(block):
            recordings.place(name, work, seconds, topics[0] if topics else "/camera/rgb/image_rect_color")
        if block.lang == "bash":
            result = subprocess.run(
                ["bash", "-euo", "pipefail", "-c", block.source],
                cwd=work,
                env=env,
                capture_output=True,
                text=True,
                timeout=600,
            )
            assert result.returncode == 0, (
                f"{block.where}: the example exits {result.returncode}\n{block.source}\n"
                f"stdout:\n{result.stdout[-3000:]}\nstderr:\n{result.stderr[-3000:]}"
            )
        else:
            # compiled at its own lines of its page, so a traceback points into the page
            exec(compile("\n" * block.line + block.source, str(block.page), "exec"), namespace)


def test_the_command_reference_is_the_parser_s_help():
    """docs/hooks/cli_reference.py renders every subcommand's --help into the reference page: each subcommand
    appears with the options its parser has (a flag renamed in the code is renamed on the page)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("cli_reference", ROOT / "docs" / "hooks" / "cli_reference.py")
    hook = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hook)
    page = (ROOT / "docs" / "reference" / "commands.md").read_text(encoding="utf-8")
    assert hook.MARKER in page
    rendered = hook.on_page_markdown(page, None, None, None)
    assert hook.MARKER not in rendered
    for name, parser in subparsers().items():
        section = rendered.split(f"### `cookstate {name}`", 1)[1].split("### `cookstate ", 1)[0]
        for action in parser._actions:
            for option in action.option_strings:
                assert option in section, f"{option} of {name} is missing from the rendered reference"
    calibrate = rendered.split("### `cookstate calibrate`", 1)[1].split("### `cookstate ", 1)[0]
    assert "RUN_DIR|SERIES_CSV" in calibrate and "(default 10)" in calibrate


def test_readme_links_point_at_files_that_exist():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", readme)
    assert links
    missing = [link for link in links if "://" not in link and not (ROOT / link).exists()]
    assert not missing, f"README links to files that do not exist: {missing}"


def test_the_docs_development_extras_are_setup_dev_s():
    """Where the docs name the development install (the extras with `dev`), it is the one setup-dev.sh runs:
    .venv's, or .venv-ros2's (the extras with `ros2`: ROS 2's wheels, in a venv of their own)."""
    main, ros2 = re.findall(r'"\.\[([\w,]+)\]"', (ROOT / "setup-dev.sh").read_text())
    assert "ros2" in ros2.split(",") and "ros2" not in main.split(",")
    named = [
        (page, extras)
        for page in PAGES
        for extras in re.findall(r'"\.\[([\w,]+)\]"', page.read_text(encoding="utf-8"))
        if "dev" in extras.split(",")
    ]
    assert named
    for page, extras in named:
        installed = ros2 if "ros2" in extras.split(",") else main
        assert set(extras.split(",")) == set(installed.split(",")), f"{page.relative_to(ROOT)}: .[{extras}]"
