"""A flag that does nothing for the inputs given is refused, naming it, rather than silently dropped: `select` and
`detect` on a stored run or series get the flags of commands that encode a video (issue 31's class of fault)."""

from __future__ import annotations

import json

import pytest
from conftest import cli_in_process, make_video
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

VIDEO_ONLY = {  # flag -> its arguments, for select and detect on a stored run
    "--int8": [],
    "--require-int8": [],
    "--max-pixels": ["1000"],
    "--live": [],
    "--topic": ["/camera"],
    "--out": ["elsewhere"],
    "--timeout": ["5"],
    "--overwrite": [],
}


@pytest.fixture(scope="module")
def stored(tmp_path_factory, tiny_folder):
    """A stored run of the tiny model and a recognizer calibrated on it."""
    folder = tmp_path_factory.mktemp("flags")
    video = make_video(folder / "ref.avi", seconds=3.0, fps=10, seed=7)
    run = folder / "run"
    result = cli_in_process("run", tiny_folder, video, "--region", "pot=40,30,240,180", "--prompt", "vaporization:a",
                 "--out", run)  # fmt: skip
    assert result.returncode == 0, result.stderr
    recognizer = folder / "boil.json"
    result = cli_in_process("calibrate", run, "--at", "1.5", "--region", "pot", "--out", recognizer)
    assert result.returncode == 0, result.stderr
    return {"folder": folder, "video": video, "run": run, "recognizer": recognizer, "model": tiny_folder}


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flags=st.lists(st.sampled_from(sorted(VIDEO_ONLY)), min_size=1, max_size=3, unique=True))
def test_detect_on_a_stored_run_refuses_every_flag_of_a_video(stored, flags):
    elsewhere = str(stored["folder"] / "elsewhere")
    extra = [part if part != "elsewhere" else elsewhere for flag in flags for part in (flag, *VIDEO_ONLY[flag])]
    if "--live" in flags:  # --live makes the input a camera or stream, which a folder is not
        extra.remove("--live")
        flags = [f for f in flags if f != "--live"]
        if not flags:
            return
    result = cli_in_process("detect", stored["recognizer"], stored["run"], *extra)
    assert result.returncode == 2, result.stderr
    assert all(flag in result.stderr for flag in flags) and "drop" in result.stderr
    assert not (stored["folder"] / "elsewhere").exists()


def test_detect_takes_a_run_folder_as_its_series(stored):
    by_folder = cli_in_process("detect", stored["recognizer"], stored["run"], "--json")
    by_file = cli_in_process("detect", stored["recognizer"], stored["run"] / "series.csv", "--json")
    assert by_folder.returncode in (0, 1) and by_folder.returncode == by_file.returncode, by_folder.stderr
    assert json.loads(by_folder.stdout) == json.loads(by_file.stdout)
    for flag, value in (("--model", str(stored["model"])), ("--rate", "5"), ("--threads", "1")):
        refused = cli_in_process("detect", stored["recognizer"], stored["run"], flag, value)
        assert refused.returncode == 2 and f"{flag} applies to detect on a video" in refused.stderr, refused.stderr


def test_select_refuses_what_does_nothing_for_its_inputs(stored):
    run, video, model = stored["run"], stored["video"], stored["model"]
    cases = [
        ([run, "--int8"], "--int8 applies to select MODEL_DIR VIDEO"),
        ([run, "--rate", "5", "--prompt", "vaporization:a"], "--rate applies to select MODEL_DIR VIDEO"),
        ([run, "--region", "pot=0,0,10,10"], "--region applies to select MODEL_DIR VIDEO"),
        ([run, "--text-int8"], "--text-int8 screens candidate sentences on stored runs"),
        ([model, video, "--out", stored["folder"] / "scored", "--text-int8"], "--text-int8 screens candidates"),
    ]
    for args, message in cases:
        result = cli_in_process("select", *args)
        assert result.returncode == 2 and message in result.stderr, (args, result.stderr)
    assert not (stored["folder"] / "scored").exists()
    # what does apply still works
    assert (
        cli_in_process(
            "select", run, "--positive", "Boiling water", "--negative", "Still water", "--text-int8"
        ).returncode
        == 0
    )


@settings(max_examples=40, deadline=None)
@given(at=st.floats(allow_nan=False, allow_infinity=False))
def test_a_number_written_any_way_python_writes_it_is_a_number_not_a_flag(at):
    """`calibrate --at -1e-85` was read as a flag by Python 3.11's argparse ("expected one argument"), so the
    method's own check of the time, which names it, never ran. Any float as Python writes it parses as itself."""
    from cookstate.cli import build_parser

    for written in (repr(at), f"{at:e}", f"{at:E}"):
        args = build_parser().parse_args(["calibrate", "series.csv", "--at", written, "--region", "a", "--out", "r"])
        assert args.at == float(written)


def test_a_negative_annotated_time_gets_the_methods_error_naming_it(stored):
    for at in ("-1e-85", "-0.5"):
        result = cli_in_process(
            "calibrate", stored["run"], "--at", at, "--region", "pot", "--out", stored["run"].parent / "neg.json"
        )
        assert result.returncode == 2 and "expected one argument" not in result.stderr, result.stderr
        assert "--at" in result.stderr or "annotated" in result.stderr, result.stderr
