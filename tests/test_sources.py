"""Every frame source through its one interface (framesource.FrameSource): a video file, a bag, a live MJPEG
stream and a robot program's own frames say the same things the same way (their frames on the ticks, how
they ended, what they skipped), and the modules that make frames lie on no import cycle."""

from __future__ import annotations

import ast
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from bagmaker import video_frames, write_bag
from conftest import make_video

import cookstate.runtime
from benchmarks.mjpeg import MjpegServer
from cookstate.runtime.frames.framesource import COMPLETE, TIMED_OUT, FrameSource, SampledFrame, failed
from cookstate.runtime.frames.sources import open_source
from cookstate.runtime.frames.ticks import ON_TICK_SHARE_OF_FRAME

RUNTIME = Path(cookstate.runtime.__file__).parent
# the modules frames pass through, from a source to a row of series.csv or a ROS message
FRAME_PATH = {
    "frames.framesource", "frames.ticks", "frames.sources", "frames.bags", "frames.rosimage", "frames.decode",
    "stored.recording", "robot.monitor", "robot.ros1",
}  # fmt: skip


# -- the import graph --------------------------------------------------------------------------------------
def _runtime_modules() -> dict[str, Path]:
    """Every runtime module by its dotted name under cookstate.runtime ('frames.bags'); packages by theirs."""
    found = {}
    for path in RUNTIME.rglob("*.py"):
        parts = path.relative_to(RUNTIME).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _imported_modules(name: str, path: Path, modules: set[str]) -> set[str]:
    """The runtime modules `path` (the module `name`) imports anywhere, inside functions too (where the old cycle
    hid), relative imports resolved against its package."""
    package = name.split(".")[:-1] if path.name != "__init__.py" else name.split(".")
    imported = set()
    for node in ast.walk(ast.parse(path.read_text())):
        targets = []
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                stem = ".".join([*base, *(node.module.split(".") if node.module else [])])
            elif (node.module or "").startswith("cookstate.runtime."):
                stem = (node.module or "").removeprefix("cookstate.runtime.")
            else:
                continue
            targets = [stem, *(f"{stem}.{alias.name}" if stem else alias.name for alias in node.names)]
        elif isinstance(node, ast.Import):
            targets = [a.name.removeprefix("cookstate.runtime.") for a in node.names]
        imported.update(target for target in targets if target in modules and target != name)
    return imported


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen: set[str] = set()
    stack = [start]
    while stack:
        for module in graph[stack.pop()] - seen:
            seen.add(module)
            stack.append(module)
    return seen


def test_no_module_on_the_frame_path_lies_on_an_import_cycle():
    modules = _runtime_modules()
    graph = {name: _imported_modules(name, path, set(modules)) for name, path in modules.items()}
    assert "frames.bags" in graph["frames.sources"] and "frames.sources" in graph["stored.corpus"]  # both kinds seen
    assert FRAME_PATH <= set(graph), FRAME_PATH - set(graph)
    on_a_cycle = {module for module in graph if module in _reachable(graph, module)}
    assert not on_a_cycle & FRAME_PATH, {m: sorted(graph[m]) for m in on_a_cycle}
    assert "frames.sources" not in _reachable(graph, "frames.bags")
    assert _reachable(graph, "frames.framesource") == set()  # the interface depends on no source


# -- every kind of source, through the interface -------------------------------------------------------------
SECONDS = 2.0


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    return make_video(tmp_path_factory.mktemp("sources") / "pot.avi", seconds=SECONDS, fps=30, seed=11)


@pytest.fixture(scope="module")
def bag(video, tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp("sources") / "pot.bag", video_frames(video), "ros1")


@pytest.mark.parametrize("kind", ["file", "bag", "live"])
def test_every_kind_of_source_tells_its_frames_ending_and_counts_alike(video, bag, kind):
    server = None
    if kind == "live":  # the video's frames, served as a camera would until it hangs up (the stream's end)
        server = MjpegServer([image for _, image in video_frames(video)], fps=30, end_after=SECONDS)
        server.__enter__()
    try:
        opened = time.monotonic()
        source = open_source({"file": video, "bag": bag, "live": server and server.url}[kind], 10.0, live=bool(server))
        with source:
            assert isinstance(source, FrameSource)
            assert (source.width, source.height, source.rate_hz, source.paced) == (320, 240, 10.0, kind == "live")
            samples = list(source.frames(until=time.monotonic() + 10))
            ending, stats, facts = source.ending, source.stats(), source.describe()
        source.close()  # a second close is harmless
    finally:
        if server is not None:
            server.__exit__(None, None, None)
    assert all(isinstance(s, SampledFrame) and s.image.shape == (240, 320, 3) for s in samples)
    times = [s.t for s in samples]
    assert times[0] == 0.0 and all(a < b for a, b in zip(times, times[1:]))
    # the tick a sample is on: a live frame may come up to its share of the 30 fps frame interval before it
    slack = ON_TICK_SHARE_OF_FRAME / 30 if kind == "live" else 1e-6
    ticks = [math.floor((t + slack) * 10) for t in times]
    assert all(a < b for a, b in zip(ticks, ticks[1:]))  # one frame per tick at most, whatever the source
    assert facts["video"] == source.name and facts["live"] == (kind == "live")
    if kind == "live":
        assert ending.status == "error" and ending.error == f"live source {server.url} stopped delivering frames"
        assert source.timeout_counts_from is not None and opened <= source.timeout_counts_from <= time.monotonic()
        assert set(stats) == {"first_sample_at"} and "source_file" not in facts  # a stream has no file to key by
        assert 10 <= len(samples) <= 22
    else:
        assert ending == COMPLETE and stats == {} and source.timeout_counts_from is None
        assert facts["source_file"]["path"] == str(Path(source.name).resolve())  # links and .. followed
        assert times == pytest.approx([k / 10 for k in range(20)], abs=1e-6)  # 30 fps at 10 Hz: every third frame
        assert [s.index for s in samples] == list(range(0, 60, 3))
    assert source.expected_samples() == (20 if kind == "file" else None)


def test_a_truncated_file_and_a_stalled_stream_say_how_they_ended(video, tmp_path):
    data = video.read_bytes()
    truncated = tmp_path / "truncated.avi"
    truncated.write_bytes(data[: len(data) // 2])
    with open_source(truncated, 10.0) as source:
        assert len(list(source.frames())) < 20
    assert source.ending.status == "error" and source.ending.error.startswith(f"video {truncated} ended after ")
    with MjpegServer([image for _, image in video_frames(video)], fps=30, stall_after=0.5) as camera:
        with open_source(camera.url, 10.0, live=True) as source:
            assert len(list(source.frames(until=time.monotonic() + 1.5))) >= 3
    assert source.ending == TIMED_OUT


# -- a robot program's own frames -------------------------------------------------------------------------
class ListOfFrames(FrameSource):
    """Images a robot program already has, one per tick: what the README's Python API shows."""

    def __init__(self, images: list[np.ndarray], rate_hz: float = 10.0, fails_after: int | None = None):
        self.name, self.rate_hz = "the arm camera", rate_hz
        self.height, self.width = images[0].shape[:2]
        self._images, self._fails_after = images, fails_after

    def frames(self, until=None):
        for index, image in enumerate(self._images):
            if index == self._fails_after:
                self.ending = failed("the arm camera was unplugged")
                return
            yield SampledFrame(t=index / self.rate_hz, index=index, image=image)


def test_a_programs_own_frames_run_through_record_series_as_a_video_of_them_does(tiny_folder, video, tmp_path):
    from cookstate.runtime.stored.recording import record_series
    from cookstate.runtime.towers.framepath import Model

    model = Model(tiny_folder)
    images = [image for _, image in video_frames(video)][::3]  # the frames the tick rule keeps of the video
    with open_source(video, 10.0) as source:
        from_video = record_series(model, source, [], ["melting:b"], tmp_path / "video")
    with ListOfFrames(images) as source:
        from_list = record_series(model, source, [], ["melting:b"], tmp_path / "list")
    assert (from_list.status, from_list.samples) == (from_video.status, from_video.samples) == ("complete", 20)
    assert (tmp_path / "list" / "series.csv").read_bytes() == (tmp_path / "video" / "series.csv").read_bytes()
    meta = json.loads((tmp_path / "list" / "run.json").read_text())
    assert (meta["video"], meta["live"], meta["status"]) == ("the arm camera", False, "complete")
    assert "source_file" not in meta and "undecodable" not in meta

    with ListOfFrames(images, fails_after=3) as source:
        broken = record_series(model, source, [], ["melting:b"], tmp_path / "broken")
    series = tmp_path / "broken" / "series.csv"
    assert (broken.status, broken.samples) == ("error", 3)
    assert broken.error == f"the arm camera was unplugged; {series} holds the 3 samples read"
    assert json.loads((tmp_path / "broken" / "run.json").read_text())["error"] == broken.error
