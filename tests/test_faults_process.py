"""Processes that write results, as systemd or roslaunch run them: one writer per folder, SIGTERM/SIGHUP,
output paths that cannot be written, arguments that make no sense. Signals go to real subprocesses."""

from __future__ import annotations

import csv
import json
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest
from conftest import cli, make_video

from cookstate.cli import main

PROMPTS = ["--prompt", "melting:b", "--prompt", "maillard:b"]
REGIONS = ["--region", "a=0,0,100,100", "--region", "b=50,50,100,60"]
PER_FRAME = 4  # rows per sample: 2 regions x 2 prompts


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("videos")
    return {
        # long enough that a run is still scoring while a test starts a second process beside it
        "long": make_video(folder / "long.avi", seconds=300.0, fps=10, size=(160, 120), seed=7, noise_fields=30),
        "short": make_video(folder / "short.avi", seconds=2.0, fps=10, size=(160, 120), seed=8),
    }


# A video file opened with --live, delivered at 30 frames/s as a camera delivers them
CAMERA_SPEED = """
import time
from cookstate.runtime.frames.sources import VideoSource
_grab = VideoSource._grab
VideoSource._grab = lambda self: (time.sleep(1 / 30), _grab(self))[1]
"""


def start(*args, camera: bool = False) -> subprocess.Popen:
    """`cookstate ARGS` as its own process, so that it really receives the signals a test sends."""
    code = f"import sys\nfrom cookstate.cli import main\nsys.exit(main({list(map(str, args))!r}))"
    code = (CAMERA_SPEED if camera else "") + code
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(condition, process: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if process.poll() is not None:
            raise AssertionError(f"the process ended first ({process.returncode}): {process.stderr.read()}")
        if time.monotonic() > deadline:
            raise AssertionError("timed out waiting")
        time.sleep(0.02)


def run_meta(out: Path) -> dict:
    return json.loads((out / "run.json").read_text())


def scoring(out: Path, rows: int = 40):
    """True once the run in `out` says "running" and has written `rows` rows."""

    def check() -> bool:
        try:
            return run_meta(out)["status"] == "running" and (out / "series.csv").read_text().count("\n") > rows
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            return False

    return check


def whole_rows(out: Path) -> list[list[str]]:
    """series.csv's rows, asserting it holds only whole, well-formed rows (no NULs, no interleaving)."""
    data = (out / "series.csv").read_bytes()
    assert b"\x00" not in data and data.endswith(b"\n")
    rows = list(csv.reader(data.decode("utf-8").splitlines()))
    assert rows[0] == ["t", "region", "prompt", "p_pos", "sma"]
    for row in rows[1:]:
        assert len(row) == 5 and row[1] in ("a", "b") and row[2] in ("melting:b", "maillard:b"), row
        [float(row[i]) for i in (0, 3, 4)]
    times = [float(r[0]) for r in rows[1::PER_FRAME]]
    assert times == sorted(times) and len(set(times)) == len(times)  # one writer: each frame once, in order
    return rows[1:]


def assert_interrupted(process: subprocess.Popen, out: Path) -> None:
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    rows = whole_rows(out)
    meta = run_meta(out)
    assert meta["status"] == "interrupted" and meta["samples"] * PER_FRAME == len(rows) > 0


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.kill()
        process.wait()


# -- one writer per output folder ------------------------------------------------------------------
def test_a_second_writer_is_refused_while_the_first_runs(tiny_folder, videos, tmp_path):
    out = tmp_path / "run"
    first = start("run", tiny_folder, videos["long"], *REGIONS, *PROMPTS, "--out", out)
    try:
        wait_for(scoring(out), first)
        for extra in ([], ["--overwrite"]):  # --overwrite replaces a finished run, never a running one
            second = cli("run", tiny_folder, videos["short"], *REGIONS, *PROMPTS, "--out", out, *extra)
            assert second.returncode == 2, second.stderr
            assert f"{out} is being written by another cookstate process (pid {first.pid})" in second.stderr
        assert first.poll() is None and run_meta(out)["status"] == "running"
        first.send_signal(signal.SIGTERM)
        assert_interrupted(first, out)
    finally:
        stop(first)


def test_a_killed_run_leaves_no_stuck_lock(tiny_folder, videos, tmp_path):
    out = tmp_path / "run"
    first = start("run", tiny_folder, videos["long"], *REGIONS, *PROMPTS, "--out", out)
    try:
        wait_for(scoring(out), first)
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
    finally:
        stop(first)
    assert run_meta(out)["status"] == "running"  # nothing could record the end of a SIGKILLed run
    again = cli("run", tiny_folder, videos["short"], *REGIONS, *PROMPTS, "--out", out)
    assert again.returncode == 2 and "killed before it finished" in again.stderr and "--overwrite" in again.stderr
    again = cli("run", tiny_folder, videos["short"], *REGIONS, *PROMPTS, "--out", out, "--overwrite")
    assert again.returncode == 0, again.stderr
    assert run_meta(out)["status"] == "complete" and len(whole_rows(out)) == 20 * PER_FRAME


def test_a_finished_run_is_not_replaced_without_overwrite(tiny_folder, videos, tmp_path):
    out = tmp_path / "run"
    assert cli("run", tiny_folder, videos["short"], *REGIONS, *PROMPTS, "--out", out).returncode == 0
    before = (out / "series.csv").read_bytes(), (out / "run.json").read_bytes()
    recognizer = tmp_path / "r.json"
    assert cli("calibrate", out, "--at", "1.0", "--region", "a", "--out", recognizer).returncode == 0
    for command in (
        ["run", tiny_folder, videos["short"], *PROMPTS, "--out", out],
        ["select", tiny_folder, videos["short"], *REGIONS, *PROMPTS, "--out", out],
        ["detect", recognizer, videos["short"], "--out", out],
    ):
        result = cli(*command)
        assert result.returncode == 2, (command, result.stderr)
        assert f"{out} already holds a run (complete); pass --overwrite" in result.stderr
        assert ((out / "series.csv").read_bytes(), (out / "run.json").read_bytes()) == before
    result = cli("run", tiny_folder, videos["short"], "--prompt", "melting:b", "--out", out, "--overwrite")
    assert result.returncode == 0, result.stderr
    assert run_meta(out)["prompts"].keys() == {"melting:b"} and run_meta(out)["regions"].keys() == {"full"}


# -- signals -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_end_a_run_as_ctrl_c_does(tiny_folder, videos, tmp_path, signum):
    out = tmp_path / "run"
    process = start("run", tiny_folder, videos["long"], *REGIONS, *PROMPTS, "--out", out)
    try:
        wait_for(scoring(out), process)
        process.send_signal(signum)
        assert_interrupted(process, out)
    finally:
        stop(process)


def test_sigterm_ends_detect_live_and_evaluate(tiny_folder, videos, tmp_path):
    short = tmp_path / "short-run"
    assert cli("run", tiny_folder, videos["short"], *REGIONS, *PROMPTS, "--out", short).returncode == 0
    never = tmp_path / "never.json"
    assert (
        cli("calibrate", short, "--at", "1.0", "--region", "a", "--prompt", "melting:b", "--out", never).returncode == 0
    )
    never.write_text(json.dumps(dict(json.loads(never.read_text()), threshold=2.0)))  # a P never reaches 2
    out = tmp_path / "live"
    process = start("detect", never, videos["long"], "--live", "--out", out, camera=True)
    try:
        wait_for(scoring(out, rows=5), process)
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=60)
        assert process.returncode == 130 and "Traceback" not in stderr, stderr
        assert run_meta(out)["status"] == "interrupted"
        assert run_meta(out)["samples"] == len((out / "series.csv").read_text().splitlines()) - 1
    finally:
        stop(process)

    plan = tmp_path / "plan.toml"
    plan.write_text(
        f'model = "{tiny_folder}"\nprompts = ["melting:b", "maillard:b"]\n'
        "[regions]\na = [0, 0, 100, 100]\nb = [50, 50, 100, 60]\n"
        f'[reference]\nvideo = "{videos["long"]}"\nannotated = 100.0\n'
        f'[[unknown]]\nvideo = "{videos["short"]}"\nannotated = 1.0\n'
    )
    out = tmp_path / "eval"
    process = start("evaluate", plan, "--out", out)
    try:
        wait_for(scoring(out / "reference"), process)
        process.send_signal(signal.SIGTERM)
        assert_interrupted(process, out / "reference")
    finally:
        stop(process)


@pytest.mark.parametrize("second", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_a_second_signal_right_behind_the_first_does_not_leave_running(tiny_folder, videos, tmp_path, second):
    out = tmp_path / "run"
    process = start("run", tiny_folder, videos["long"], *REGIONS, *PROMPTS, "--out", out)
    try:
        wait_for(scoring(out), process)
        process.send_signal(signal.SIGTERM)
        process.send_signal(second)  # arrives while the first is handled: during or before the clean-up
        assert_interrupted(process, out)
    finally:
        stop(process)


def _catches(pid: int, signum: int) -> bool:
    """Whether the process has a handler installed for the signal (bit in /proc/PID/status SigCgt)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    mask = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:")), 16)
    return bool(mask >> (signum - 1) & 1)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_during_start_up_exits_quietly(tiny_folder, videos, tmp_path, signum):
    out = tmp_path / "run"
    process = start("run", tiny_folder, videos["long"], *REGIONS, *PROMPTS, "--out", out)
    try:
        # as soon as cookstate's main() has its handlers: it is parsing arguments or loading the model
        wait_for(lambda: _catches(process.pid, signum), process, timeout=60)
        process.send_signal(signum)
        _, stderr = process.communicate(timeout=60)
    finally:
        stop(process)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert not out.exists()  # it was still starting: nothing written


def test_the_command_line_imports_only_light_modules_before_its_handlers():
    """What `import cookstate.cli` loads runs before main() installs the SIGTERM/SIGHUP handlers, so every command
    module's top imports only light modules; numpy, OpenCV, onnxruntime and Pillow (~0.2 s) come inside a command.
    Building the parser, which every command does, reaches no OpenCV, onnxruntime or Pillow either: a warm `select`
    needs none of them (tune's parser once reached OpenCV and onnxruntime for one default)."""
    code = (
        "import sys\nimport cookstate.cli\nheavy = {'numpy', 'cv2', 'onnxruntime', 'PIL', 'tqdm'}\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & heavy))\n"
        "cookstate.cli.build_parser()\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'cv2', 'onnxruntime', 'PIL'}))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    on_import, with_parser = result.stdout.split()
    assert on_import == "[]", f"importing cookstate.cli loaded {on_import}"
    assert with_parser == "[]", f"building the parser loaded {with_parser}"


# -- output paths ------------------------------------------------------------------------------------
@pytest.fixture
def bad_outs(tmp_path):
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder")
    return {
        "is a file": a_file,
        "under a file": a_file / "out",
        "read-only": Path("/proc/cookstate-no-such-folder/out"),  # root ignores chmod; nothing is created in /proc
    }


def writing_commands(tmp_path, out):
    """Each command that writes, with `out` where it writes and a model folder that does not exist: an --out
    refused before the model loads gets its own error, not the missing model's."""
    nowhere, video, series = tmp_path / "no-model", tmp_path / "v.avi", tmp_path / "series.csv"
    recognizer, plan = tmp_path / "r.json", tmp_path / "plan.toml"
    return {
        "run": ["run", nowhere, video, "--prompt", "melting:b", "--out", out],
        "detect": ["detect", recognizer, video, "--model", nowhere, "--out", out],
        "select": ["select", nowhere, video, "--out", out],
        "evaluate": ["evaluate", plan, "--model", nowhere, "--out", out],
        "export": ["export", "--model", "ViT-B-32", "--pretrained", "none", "--out", out],
        "embed": ["embed", out, "--prompts", tmp_path / "p.toml"],
        "calibrate": ["calibrate", series, "--at", "1", "--region", "a", "--out", out],
        "plot": ["plot", series, "--out", out],
    }


@pytest.mark.parametrize("fault", ["is a file", "under a file", "read-only"])
def test_an_output_that_cannot_be_written_is_refused_before_work(tmp_path, bad_outs, fault, capsys):
    out = bad_outs[fault]
    for name, command in writing_commands(tmp_path, out).items():
        if fault == "is a file" and name in ("calibrate", "plot"):
            continue  # these write a file: an existing one is replaced (a folder is refused, below)
        assert main(list(map(str, command))) == 2, name
        error = capsys.readouterr().err
        assert error.startswith("cookstate: error: ") and str(out) in error and "no-model" not in error, (name, error)
        assert error.count("\n") == 1
    assert bad_outs["is a file"].read_text() == "not a folder"


def test_a_file_output_that_is_a_folder_is_refused_and_a_missing_parent_is_made(tiny_folder, videos, tmp_path, capsys):
    folder = tmp_path / "a-folder"
    folder.mkdir()
    for name in ("calibrate", "plot"):
        assert main(list(map(str, writing_commands(tmp_path, folder)[name]))) == 2
        assert f"{folder} is a folder; give a file" in capsys.readouterr().err
        # an existing file that cannot be opened for writing, even by root
        assert main(list(map(str, writing_commands(tmp_path, "/proc/version")[name]))) == 2
        assert "--out /proc/version cannot be written" in capsys.readouterr().err
    deep = tmp_path / "new" / "deeper" / "out"
    assert main(list(map(str, writing_commands(tmp_path, deep)["run"]))) == 2  # the missing model, now
    assert "no-model" in capsys.readouterr().err and not (tmp_path / "new").exists()
    result = cli("run", tiny_folder, videos["short"], "--prompt", "melting:b", "--out", deep)
    assert result.returncode == 0, result.stderr  # mkdir -p, as users expect
    assert run_meta(deep)["status"] == "complete"


# -- arguments that make no sense --------------------------------------------------------------------
@pytest.mark.parametrize(
    "flag, value",
    [
        ("--timeout", "-1"),
        ("--timeout", "nan"),
        ("--timeout", "0"),
        ("--rate", "nan"),
        ("--rate", "inf"),
        ("--rate", "-10"),
        ("--window", "0"),
        ("--window", "2.5"),
        ("--threads", "0"),
    ],
)
def test_numeric_arguments_are_checked_at_parse_time(tmp_path, flag, value, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_:
        main(["run", str(tmp_path / "no-model"), "v.avi", "--prompt", "melting:b", "--out", str(out), flag, value])
    assert exit_.value.code == 2
    error = capsys.readouterr().err
    assert f"argument {flag}: must be a" in error and repr(value) in error and not out.exists()


@pytest.mark.parametrize(
    "command",
    [
        ["calibrate", "s.csv", "--at", "nan", "--region", "a", "--out", "r.json"],
        ["detect", "r.json", "v.avi", "--ignore-first", "-1"],
        ["detect", "r.json", "v.avi", "--rate", "inf"],
        ["plot", "s.csv", "--annotated", "inf", "--out", "p.png"],
        ["score", "m", "x.png", "--threads", "-2"],
        ["embed", "m", "--prompts", "p.toml", "--threads", "nan"],
    ],
)
def test_other_commands_check_their_numbers_too(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(command)
    assert exit_.value.code == 2 and "must be a" in capsys.readouterr().err


def test_score_refuses_an_unknown_prompt_and_duplicate_regions_once(tiny_folder, photos, capsys):
    images = [str(p) for p in photos[:3]]
    assert main(["score", str(tiny_folder), *images, "--prompt", "melting:b", "--prompt", "nope:x"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("nope:x") == 1 and captured.err.count("\n") == 1
    regions = ["--region", "pot=0,0,50,50", "--region", "pot=10,10,50,50"]
    assert main(["score", str(tiny_folder), *images, "--prompt", "melting:b", *regions]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "unique" in captured.err and captured.err.count("\n") == 1


def test_a_still_image_is_not_a_video(tiny_folder, photos, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(tiny_folder), str(photos[0]), "--prompt", "melting:b", "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert f"{photos[0]} is a still image, not a video; use `cookstate score`" in error and not out.exists()


def test_an_implausible_frame_rate_without_timestamps_is_refused(tiny_folder, videos, tmp_path, capsys):
    # the AVI header says 3,000,000 fps; its frames carry no timestamps of their own, so every one would
    # fall at t = 0 and a 2 s video would give one sample
    data = bytearray(videos["short"].read_bytes())
    strh, avih = data.find(b"strh"), data.find(b"avih")
    data[strh + 28 : strh + 36] = struct.pack("<II", 1, 3_000_000)  # dwScale, dwRate
    data[avih + 8 : avih + 12] = struct.pack("<I", 0)  # dwMicroSecPerFrame
    fast = tmp_path / "fast.avi"
    fast.write_bytes(bytes(data))
    assert cv2.VideoCapture(str(fast)).get(cv2.CAP_PROP_FPS) == 3_000_000  # the fault really is in the file
    out = tmp_path / "out"
    assert main(["run", str(tiny_folder), str(fast), "--prompt", "melting:b", "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert "fast.avi has no usable frame timestamps" in error and "3e+06 fps" in error and not out.exists()
    assert main(["run", str(tiny_folder), str(videos["short"]), "--prompt", "melting:b", "--out", str(out)]) == 0
    assert run_meta(out)["samples"] == 20


def test_a_signal_inside_uninterrupted_work_waits_for_its_end():
    """The run loop writes a frame and counts it inside `uninterrupted()`: a SIGTERM that lands between the
    two (seen once in CI: run.json said 10 samples, series.csv held 11 frames) is raised after both."""
    import os

    from cookstate.runtime.base.signals import interrupt_on_termination, run_to_end, uninterrupted

    done = []
    with interrupt_on_termination():
        with pytest.raises(KeyboardInterrupt):
            with uninterrupted():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)  # the handler runs here, and holds the signal
                done.append("written")
                done.append("counted")
        assert done == ["written", "counted"]
        assert run_to_end(lambda: done.append("cleaned up")) is False  # it was raised, not left held

        with uninterrupted():  # no signal: nothing is raised, and signals are live again after
            done.append("quiet")
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
        run_to_end(lambda: None)

        with pytest.raises(ValueError):  # the work fails with a signal held: the clean-up reports it
            with uninterrupted():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)
                raise ValueError("disk full")
        assert run_to_end(lambda: done.append("cleaned up after the failure")) is True
    assert done[-1] == "cleaned up after the failure"


@pytest.mark.parametrize("instant", ["after the crossing is scored", "while sample_took judges threads"])
def test_what_detect_reports_is_what_the_files_say_whatever_instant_a_signal_comes(
    tiny_folder, videos, tmp_path, monkeypatch, capsys, instant
):
    """A signal (a KeyboardInterrupt raised where its handler would) between the sample that crosses the
    threshold and its record, or in the thread judging just after it (sample_took): detect's answer and run.json's
    events name the same samples, and series.csv holds the crossing frame exactly when an event names it."""
    from cookstate.runtime.method.recognizer import Watcher
    from cookstate.runtime.towers.framepath import Model

    short = tmp_path / "short-run"
    assert cli("run", tiny_folder, videos["short"], *REGIONS, *PROMPTS, "--out", short).returncode == 0
    at_once = tmp_path / "at-once.json"
    assert (
        cli("calibrate", short, "--at", "0", "--region", "a", "--prompt", "melting:b", "--out", at_once).returncode == 0
    )
    # fires on a first sample (full_window off: by default it would wait for a window of 10)
    at_once.write_text(json.dumps(dict(json.loads(at_once.read_text()), threshold=0.0, full_window=False)))

    feed = Watcher.feed

    def feed_then(self, t, image):
        events = feed(self, t, image)
        if events and instant == "after the crossing is scored":
            raise KeyboardInterrupt("SIGTERM")
        if events:
            time.sleep(0.15)  # this sample is late (a tick is 0.1 s): the run loop reports it
        return events

    def sample_took(self, seconds, say=None):
        raise KeyboardInterrupt("SIGTERM")

    from cookstate.runtime.frames.sources import VideoSource

    grab = VideoSource._grab
    monkeypatch.setattr(VideoSource, "_grab", lambda self: (time.sleep(1 / 30), grab(self))[1])  # camera speed
    monkeypatch.setattr(Watcher, "feed", feed_then)
    monkeypatch.setattr(Model, "sample_took", sample_took)
    out = tmp_path / "detect"
    live = ["--live"] if instant == "while sample_took judges threads" else []  # only live runs report samples
    code = main(["detect", str(at_once), str(videos["short"]), *live, "--out", str(out), "--json"])
    reported = json.loads(capsys.readouterr().out)
    meta = run_meta(out)
    times = {round(float(row["t"]), 6) for row in csv.DictReader(open(out / "series.csv", newline=""))}
    assert meta["status"] == "interrupted" and meta["samples"] == len(times)
    assert reported["detected"] == bool(meta["events"]) and code == (0 if meta["events"] else 130)
    if meta["events"]:
        assert reported["t"] == meta["events"][0]["t"] and round(meta["events"][0]["t"], 6) in times
    else:
        assert reported["t"] is None and times == set()  # the crossing was the first sample: not written


@pytest.fixture
def small_disk(tmp_path):
    """A 1.2 MB filesystem of the test's own (tmpfs), unmounted afterwards."""
    mount = tmp_path / "disk"
    mount.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1200k", "tmpfs", str(mount)], check=True)
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_disk_that_fills_mid_run_ends_it_as_error_with_whole_frames_and_a_run_json(tiny_folder, videos, small_disk):
    """It used to leave run.json at "running" with 0 samples and series.csv cut inside a frame, with only
    'No space left on device' naming no file."""
    out = small_disk / "run"
    result = cli("run", tiny_folder, videos["long"], *REGIONS, *PROMPTS, "--out", out)
    assert result.returncode == 1, result.stderr
    meta = run_meta(out)
    assert meta["status"] == "error" and "No space left on device" in meta["error"]
    assert str(out / "series.csv") in meta["error"] or str(out / "embeddings.f32") in meta["error"]
    rows = whole_rows(out)
    assert len(rows) % PER_FRAME == 0 and meta["samples"] == len(rows) // PER_FRAME > 0
    from cookstate.runtime.stored.embeddingfile import Embeddings

    assert Embeddings.load(out).array.shape[0] == meta["samples"]
    assert not (out / ".run.json.reserve").exists()


def test_no_space_at_all_is_refused_before_the_model_loads(tiny_folder, videos, small_disk):
    filler = small_disk / "filler"
    with open(filler, "wb", buffering=0) as handle:
        try:
            while True:
                handle.write(b"\0" * 4096)
        except OSError:
            pass  # full
    result = cli("run", tiny_folder, videos["short"], *REGIONS, *PROMPTS, "--out", small_disk / "run")
    assert result.returncode == 2 and "no space left" in result.stderr and str(small_disk) in result.stderr
    assert not (small_disk / "run").exists()


def test_an_interrupt_that_an_import_wrapped_is_still_an_interrupt(monkeypatch):
    """CI: a SIGTERM while numpy's class bodies ran came out as "RuntimeError: Error calling __set_name__", its
    cause the KeyboardInterrupt, and the command died with a traceback (exit 1) instead of exiting 130 quietly."""
    import cookstate.cli as cli_module

    def wrapped():
        raise RuntimeError("Error calling __set_name__") from KeyboardInterrupt("SIGTERM")

    monkeypatch.setattr(cli_module, "build_parser", wrapped)
    assert cli_module.main(["run", "x"]) == 130
    assert cli_module.main(["ros2", "x"]) == 0

    def unrelated():
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise RuntimeError("a fault of its own, raised while handling an interrupt") from None

    monkeypatch.setattr(cli_module, "build_parser", unrelated)
    with pytest.raises(RuntimeError, match="a fault of its own"):
        cli_module.main(["run", "x"])
