"""The paper's experiment as commands, on videos the tests encode with OpenCV."""

from __future__ import annotations

import csv
import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import cli_in_process, make_video

from cookstate.runtime.stored.seriescsv import read_series

REGIONS = ["--region", "entire=20,10,280,220", "--region", "contents=100,70,120,100"]
PROMPTS = ["--prompt", "vaporization:a", "--prompt", "vaporization:b", "--prompt", "melting:b"]


def exact_sma(values, window=10):
    """Independent trailing mean with an exactly rounded sum, so ties at the threshold are decided exactly."""
    return [
        math.fsum(values[max(0, i - window + 1) : i + 1]) / len(values[max(0, i - window + 1) : i + 1])
        for i in range(len(values))
    ]


def read_rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("videos")
    return {
        "ref": make_video(folder / "ref.avi", seconds=4.0, fps=30, seed=1),
        "mp4": make_video(folder / "ref.mp4", seconds=2.0, fps=30, fourcc="mp4v", seed=2),
        "same": make_video(folder / "same.avi", seconds=3.0, fps=30, seed=3),
        "other": make_video(folder / "other.avi", seconds=5.0, fps=25, seed=4),
        "long": make_video(folder / "long.avi", seconds=60.0, fps=30, seed=5, noise_fields=30),
    }


@pytest.fixture(scope="module")
def ref_run(tiny_folder, videos, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "ref"
    result = cli_in_process("run", tiny_folder, videos["ref"], *REGIONS, *PROMPTS, "--out", out)
    assert result.returncode == 0, result.stderr
    return out


@pytest.mark.parametrize("video", ["ref", "mp4"])
def test_run_samples_a_30fps_video_at_10hz(tiny_folder, videos, tmp_path, video, ref_run):
    out = ref_run if video == "ref" else tmp_path / "run"
    if video != "ref":
        assert cli_in_process("run", tiny_folder, videos[video], *REGIONS, *PROMPTS, "--out", out).returncode == 0
    seconds = 4.0 if video == "ref" else 2.0
    rows = read_rows(out / "series.csv")
    assert list(rows[0]) == ["t", "region", "prompt", "p_pos", "sma"]
    assert len(rows) == int(seconds * 10) * 2 * 3
    times = sorted({float(r["t"]) for r in rows})
    assert np.allclose(times, np.arange(int(seconds * 10)) / 10, atol=1e-6)
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "complete" and meta["samples"] == int(seconds * 10)
    assert meta["regions"] == {"entire": [20, 10, 280, 220], "contents": [100, 70, 120, 100]}


def test_run_twice_gives_the_same_csv(tiny_folder, videos, ref_run, tmp_path):
    assert (
        cli_in_process("run", tiny_folder, videos["ref"], *REGIONS, *PROMPTS, "--out", tmp_path / "again").returncode
        == 0
    )
    assert (tmp_path / "again" / "series.csv").read_bytes() == (ref_run / "series.csv").read_bytes()


def test_rate_follows_timestamps_not_frame_counts(tiny_folder, videos, tmp_path):
    result = cli_in_process(
        "run", tiny_folder, videos["other"], "--prompt", "melting:b", "--rate", "4", "--out", tmp_path / "r"
    )
    assert result.returncode == 0, result.stderr
    times = [float(r["t"]) for r in read_rows(tmp_path / "r" / "series.csv")]
    # 25 fps, 5 s, 4 Hz: for each tick k/4 s, the first frame whose timestamp is at or after it
    frame_times = np.arange(125) / 25
    expected = [frame_times[np.argmax(frame_times >= k / 4 - 1e-9)] for k in range(20)]
    assert np.allclose(times, expected, atol=1e-6)
    assert times[:3] == pytest.approx([0.0, 0.28, 0.52])


def test_sma_column_is_the_trailing_mean_of_p_pos(ref_run):
    table = read_series(ref_run / "series.csv")
    for series in table.series.values():
        expected = [np.mean(series.p_pos[max(0, i - 9) : i + 1]) for i in range(len(series.p_pos))]
        assert np.allclose(series.sma, expected, atol=1e-12)


def test_truncated_video_gives_a_clear_error_and_the_csv_of_what_was_read(tiny_folder, videos, tmp_path):
    data = videos["ref"].read_bytes()
    truncated = tmp_path / "truncated.avi"
    truncated.write_bytes(data[: len(data) // 2])
    result = cli_in_process("run", tiny_folder, truncated, *PROMPTS, "--out", tmp_path / "t")
    assert result.returncode == 1
    assert "truncated.avi" in result.stderr and "truncated or damaged" in result.stderr
    table = read_series(tmp_path / "t" / "series.csv")
    samples = len(next(iter(table.series.values())).t)
    assert 5 <= samples < 40
    assert json.loads((tmp_path / "t" / "run.json").read_text())["status"] == "error"


def test_unreadable_video_and_bad_region_fail_before_any_work(tiny_folder, videos, tmp_path):
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"\x00" * 5000)
    result = cli_in_process("run", tiny_folder, garbage, *PROMPTS, "--out", tmp_path / "g")
    assert result.returncode == 2 and "garbage.mp4" in result.stderr
    result = cli_in_process(
        "run", tiny_folder, videos["ref"], "--region", "pot=200,100,300,300", *PROMPTS, "--out", tmp_path / "b"
    )
    assert result.returncode == 2 and "region 'pot'" in result.stderr and "320x240" in result.stderr
    assert not (tmp_path / "b").exists()
    result = cli_in_process("run", tiny_folder, videos["ref"], "--prompt", "nope:x", "--out", tmp_path / "p")
    assert result.returncode == 2 and "nope:x" in result.stderr and not (tmp_path / "p").exists()


def test_a_camera_index_without_live_is_a_missing_file_not_a_type_error(tmp_path, monkeypatch):
    from cookstate.runtime.base.errors import CookstateError
    from cookstate.runtime.frames.sources import VideoSource, open_source

    monkeypatch.chdir(tmp_path)  # no file named "0" here
    for make in (VideoSource, open_source):
        with pytest.raises(CookstateError, match="video 0 does not exist"):
            make(0)


def test_ctrl_c_leaves_a_valid_csv(tiny_folder, videos, tmp_path):
    out = tmp_path / "interrupted"
    code = (
        "import sys\nfrom cookstate.cli import main\n"
        f"sys.exit(main(['run', {str(tiny_folder)!r}, {str(videos['long'])!r}, '--prompt', 'melting:b', "
        f"'--prompt', 'maillard:b', '--region', 'a=0,0,100,100', '--region', 'b=50,50,200,150', '--out', {str(out)!r}]))"
    )
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if (out / "series.csv").exists() and len((out / "series.csv").read_text().splitlines()) > 40:
            break
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    rows = read_rows(out / "series.csv")
    assert 40 <= len(rows) < 2400 and len(rows) % 4 == 0  # whole frames: 2 regions x 2 prompts each
    assert (out / "series.csv").read_text().endswith("\n")
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "interrupted" and meta["samples"] * 4 == len(rows)


def test_select_ranks_by_least_squares_slope(ref_run):
    result = cli_in_process("select", ref_run / "series.csv", "--json")
    assert result.returncode == 0, result.stderr
    ranking = json.loads(result.stdout)
    table = read_series(ref_run / "series.csv")
    expected = {(s.region, s.prompt): np.polyfit(s.t, s.p_pos, 1)[0] for s in table.series.values()}
    assert {(r["region"], r["prompt"]) for r in ranking} == set(expected)
    for row in ranking:
        assert row["slope"] == pytest.approx(expected[(row["region"], row["prompt"])], rel=1e-7, abs=1e-12)
    assert [r["slope"] for r in ranking] == sorted((r["slope"] for r in ranking), reverse=True)
    text = cli_in_process("select", ref_run / "series.csv").stdout
    assert text.count("<- best") == 2 and "random weights" not in text  # checkpoint weights: semantic


def test_calibrate_detect_agree_with_the_definitions(ref_run, videos, tiny_folder, tmp_path):
    recognizer_path = tmp_path / "r.json"
    result = cli_in_process(
        "calibrate",
        ref_run / "series.csv",
        "--at",
        "2.25",
        "--region",
        "entire",
        "--prompt",
        "vaporization:b",
        "--out",
        recognizer_path,
    )
    assert result.returncode == 0, result.stderr
    recognizer = json.loads(recognizer_path.read_text())
    rows = [r for r in read_rows(ref_run / "series.csv") if r["region"] == "entire" and r["prompt"] == "vaporization:b"]
    t = [float(r["t"]) for r in rows]
    p = [float(r["p_pos"]) for r in rows]
    loop_sma = exact_sma(p)
    at = max(i for i, tt in enumerate(t) if tt <= 2.25)
    assert recognizer["threshold"] == loop_sma[at]
    assert (recognizer["region"], recognizer["prompt"], recognizer["window"], recognizer["discrete"]) == (
        "entire",
        "vaporization:b",
        10,
        False,
    )
    # a detection needs a full window: from the 10th sample on
    expected = next((tt for i, (tt, s) in enumerate(zip(t, loop_sma)) if i >= 9 and s >= recognizer["threshold"]), None)

    from_csv = cli_in_process("detect", recognizer_path, ref_run / "series.csv", "--json")
    assert from_csv.returncode == 0, from_csv.stderr
    answer = json.loads(from_csv.stdout)
    assert answer["detected"] is True and answer["t"] == pytest.approx(expected)

    from_video = cli_in_process("detect", recognizer_path, videos["ref"], "--json")  # model folder from the recognizer
    assert from_video.returncode == 0, from_video.stderr
    assert json.loads(from_video.stdout)["t"] == pytest.approx(expected)

    never = dict(recognizer, threshold=2.0)
    (tmp_path / "never.json").write_text(json.dumps(never))
    result = cli_in_process("detect", tmp_path / "never.json", ref_run / "series.csv", "--json")
    assert result.returncode == 1 and json.loads(result.stdout) == {"detected": False, "t": None, "semantic": True}


def test_calibrate_defaults_to_the_best_prompt_and_supports_discrete(ref_run, tmp_path):
    assert (
        cli_in_process(
            "calibrate", ref_run, "--at", "1.0", "--region", "contents", "--out", tmp_path / "b.json"
        ).returncode
        == 0
    )
    best = [r for r in json.loads(cli_in_process("select", ref_run, "--json").stdout) if r["region"] == "contents"][0]
    assert json.loads((tmp_path / "b.json").read_text())["prompt"] == best["prompt"]
    assert (
        cli_in_process(
            "calibrate",
            ref_run,
            "--at",
            "1.0",
            "--region",
            "contents",
            "--prompt",
            "melting:b",
            "--discrete",
            "--out",
            tmp_path / "d.json",
        ).returncode
        == 0
    )
    rows = [r for r in read_rows(ref_run / "series.csv") if r["region"] == "contents" and r["prompt"] == "melting:b"]
    raw_at = [float(r["p_pos"]) for r in rows if float(r["t"]) <= 1.0][-1]
    assert json.loads((tmp_path / "d.json").read_text())["threshold"] == raw_at


def test_evaluate_prints_the_papers_table(tiny_folder, videos, tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text(f"""
model = "{tiny_folder}"
prompts = ["vaporization:a", "vaporization:b"]
[regions]
entire = [20, 10, 280, 220]
contents = [100, 70, 120, 100]
[reference]
video = "{videos["ref"]}"
annotated = 2.0
[[unknown]]
name = "same power"
video = "{videos["same"]}"
annotated = 1.5
[[unknown]]
name = "different power"
video = "{videos["other"]}"
annotated = 3.0
""")
    result = cli_in_process("evaluate", plan, "--out", tmp_path / "eval", "--json")
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout)
    assert len(rows) == 4  # 2 regions x 2 unknown videos
    reference = read_series(tmp_path / "eval" / "reference" / "series.csv")
    for row in rows:
        ref = reference.get(row["region"], row["prompt"])
        slopes = {
            s.prompt: np.polyfit(s.t, s.p_pos, 1)[0] for s in reference.series.values() if s.region == row["region"]
        }
        assert row["prompt"] == max(slopes, key=slopes.get)
        index = max(i for i, tt in enumerate(ref.t) if tt <= 2.0)
        assert row["threshold"] == exact_sma(list(ref.p_pos))[index]
        folder = "unknown-1" if row["video"] == "same power" else "unknown-2"
        unknown = read_series(tmp_path / "eval" / folder / "series.csv").get(row["region"], row["prompt"])
        sma = exact_sma(list(unknown.p_pos))
        # a detection needs a full window: from the 10th sample on
        detected = next((tt for i, (tt, s) in enumerate(zip(unknown.t, sma)) if i >= 9 and s >= row["threshold"]), None)
        assert row["detected"] == pytest.approx(detected) if detected is not None else row["detected"] is None
        if detected is not None:
            assert row["diff"] == pytest.approx(abs(detected - row["annotated"]))
    table = cli_in_process("evaluate", plan, "--out", tmp_path / "eval")  # second time reuses the series
    assert table.returncode == 0 and "scoring" not in table.stderr
    assert "same power Diff (s)" in table.stdout and "different power Diff (s)" in table.stdout


def test_plot_writes_the_figure_and_flags_random_weights(ref_run, tmp_path):
    import shutil

    import cv2

    assert (
        cli_in_process(
            "calibrate", ref_run, "--at", "2.0", "--region", "entire", "--out", tmp_path / "r.json"
        ).returncode
        == 0
    )

    def plot(run, name):
        result = cli_in_process(
            "plot", run / "series.csv", "--recognizer", tmp_path / "r.json", "--out", tmp_path / name
        )
        assert result.returncode == 0, result.stderr
        image = cv2.imread(str(tmp_path / name))
        title = image[:30, 100:800]  # the band above the axes
        return image, ((title[:, :, 2] > 150) & (title[:, :, 1] < 90) & (title[:, :, 0] < 90)).sum()

    image, red = plot(ref_run, "semantic.png")
    assert image.shape[:2] == (550, 1320)  # 12 x 5 in at 110 dpi: the curves plus the two frames beside them
    assert red == 0
    random_run = tmp_path / "random-run"
    shutil.copytree(ref_run, random_run)
    meta = json.loads((random_run / "run.json").read_text())
    (random_run / "run.json").write_text(json.dumps(dict(meta, semantic=False)))
    _, red = plot(random_run, "random.png")
    assert red > 50  # the red "RANDOM WEIGHTS: not a semantic result" title


@pytest.fixture
def camera_speed(monkeypatch):
    """A video file opened with --live, delivered at 30 frames/s like a camera (timestamps are wall-clock)."""
    from cookstate.runtime.frames.sources import VideoSource

    grab = VideoSource._grab

    def paced(self):
        time.sleep(1 / 30)
        return grab(self)

    monkeypatch.setattr(VideoSource, "_grab", paced)


def test_detect_live_prints_the_event_and_exits(ref_run, videos, tmp_path, camera_speed, capsys):
    from cookstate.cli import main

    low = tmp_path / "low.json"
    assert (
        main(
            [
                "calibrate",
                str(ref_run),
                "--at",
                "0.0",
                "--region",
                "entire",
                "--prompt",
                "vaporization:b",
                "--out",
                str(low),
            ]
        )
        == 0
    )
    low.write_text(json.dumps(dict(json.loads(low.read_text()), threshold=0.0)))  # reached at once
    capsys.readouterr()
    assert main(["detect", str(low), str(videos["long"]), "--live", "--timeout", "60"]) == 0
    assert capsys.readouterr().out.startswith("event: vaporization:b in entire changed at t=")


def test_detect_live_times_out_with_a_nonzero_exit(ref_run, videos, tmp_path, camera_speed, capsys):
    from cookstate.cli import main

    never = tmp_path / "never.json"
    assert main(["calibrate", str(ref_run), "--at", "0.0", "--region", "entire", "--out", str(never)]) == 0
    never.write_text(json.dumps(dict(json.loads(never.read_text()), threshold=2.0)))  # never reached
    capsys.readouterr()
    started = time.monotonic()
    assert main(["detect", str(never), str(videos["long"]), "--live", "--timeout", "1.5", "--json"]) == 3
    assert json.loads(capsys.readouterr().out)["detected"] is False
    assert 1.5 <= time.monotonic() - started < 20


def test_a_live_stream_that_stops_is_an_error_with_the_csv_kept(tiny_folder, videos, tmp_path, camera_speed, capsys):
    """A 4 s clip delivered at 30 frames/s like a camera, then nothing: the run scored it at 10 Hz while it
    came (a live source decodes only the frames its scorer waits for, so frames must arrive over time)."""
    from cookstate.cli import main

    code = main(
        ["run", str(tiny_folder), str(videos["ref"]), "--live", "--prompt", "melting:b", "--out", str(tmp_path / "s")]
    )
    assert code == 1 and "stopped delivering frames" in capsys.readouterr().err
    t = next(iter(read_series(tmp_path / "s" / "series.csv").series.values())).t
    # at most one sample per 10 Hz tick of the time the clip took to arrive (more than 4 s on a busy machine),
    # and most of the clip's 40 ticks scored; a frame up to 0.3 of a tick before a tick is on it (CameraTicks)
    assert 30 <= len(t) <= int((t[-1] + 0.03) * 10) + 1


def test_select_scores_a_video_directly(tiny_folder, videos, tmp_path, ref_run):
    result = cli_in_process(
        "select", tiny_folder, videos["ref"], *REGIONS, *PROMPTS, "--out", tmp_path / "sel", "--json"
    )
    assert result.returncode == 0, result.stderr
    direct = json.loads(result.stdout)
    from_csv = json.loads(cli_in_process("select", ref_run / "series.csv", "--json").stdout)
    assert direct == from_csv  # same video, same model: the same ranking, to the last digit


def test_run_with_recognizer_and_prompts_records_all_of_them(tiny_folder, videos, ref_run, tmp_path):
    assert (
        cli_in_process(
            "calibrate",
            ref_run,
            "--at",
            "1.0",
            "--region",
            "entire",
            "--prompt",
            "vaporization:b",
            "--out",
            tmp_path / "r.json",
        ).returncode
        == 0
    )
    result = cli_in_process(
        "run",
        tiny_folder,
        videos["same"],
        "--recognizer",
        tmp_path / "r.json",
        "--prompt",
        "melting:b",
        "--region",
        "contents=100,70,120,100",
        "--out",
        tmp_path / "both",
    )
    assert result.returncode == 0, result.stderr
    table = read_series(tmp_path / "both")
    assert set(table.series) == {
        ("contents", "melting:b"),
        ("contents", "vaporization:b"),
        ("entire", "melting:b"),
        ("entire", "vaporization:b"),
    }
    recognizer = json.loads((tmp_path / "r.json").read_text())
    series = table.get("entire", "vaporization:b")
    expected = next((t for t, s in zip(series.t, exact_sma(list(series.p_pos))) if s >= recognizer["threshold"]), None)
    events = json.loads((tmp_path / "both" / "run.json").read_text())["events"]
    assert [e["t"] for e in events] == ([expected] if expected is not None else [])
    assert recognizer["rate_hz"] == 10.0


def test_bad_recognizer_and_plan_files_give_clear_errors(ref_run, tmp_path, videos):
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps(
            {
                "model": None,
                "region": "entire",
                "prompt": "melting:b",
                "window": 10,
                "threshold": "high",
                "discrete": False,
            }
        )
    )
    result = cli_in_process("detect", bad, ref_run / "series.csv")
    assert result.returncode == 2 and "bad.json" in result.stderr and "threshold" in result.stderr
    plan = tmp_path / "plan.toml"
    plan.write_text(
        f'prompts = ["melting:b"]\nregions = [1, 2]\n[reference]\nvideo = "{videos["ref"]}"\nannotated = 1\n'
    )
    result = cli_in_process("evaluate", plan, "--out", tmp_path / "e")
    assert result.returncode == 2 and "plan.toml" in result.stderr and "Traceback" not in result.stderr
    plan.write_text(
        f'prompts = ["melting:b"]\n[regions]\nall = [0, 0, 100, 100]\n[reference]\nvideo = "{videos["ref"]}"\n'
        f'annotated = 1\n[[unknown]]\nvideo = "a/x.avi"\nannotated = 1\n[[unknown]]\nvideo = "b/x.avi"\n'
        "annotated = 2\n"
    )
    result = cli_in_process("evaluate", plan, "--out", tmp_path / "e")
    assert result.returncode == 2 and "distinct names" in result.stderr


def test_a_recognizer_calibrated_at_half_a_hertz_sets_the_rate_and_warns_at_another(tiny_folder, tmp_path):
    """calibrate records the reference's rate (0.5 Hz); detect and run take it by default (no warning); at
    --rate 1, on a video or on a series scored at 1 Hz, they warn that the window then spans another time."""
    video = make_video(tmp_path / "slow.avi", seconds=12.0, fps=10, seed=5)
    common = ["--region", "entire=20,10,280,220", "--prompt", "melting:b"]
    for rate in ("0.5", "1"):
        scored = cli_in_process("run", tiny_folder, video, *common, "--rate", rate, "--out", tmp_path / f"at{rate}")
        assert scored.returncode == 0, scored.stderr
    recognizer = tmp_path / "slow.json"
    made = cli_in_process(
        "calibrate",
        tmp_path / "at0.5" / "series.csv",
        "--at",
        "6",
        "--window",
        "2",
        "--region",
        "entire",
        "--out",
        recognizer,
    )
    assert made.returncode == 0, made.stderr
    assert json.loads(recognizer.read_text())["rate_hz"] == 0.5

    default = cli_in_process("detect", recognizer, video, "--json")
    assert "calibrated at" not in default.stderr, default.stderr
    run_default = cli_in_process("run", tiny_folder, video, "--recognizer", recognizer, "--out", tmp_path / "r0")
    assert run_default.returncode in (0, 1) and "calibrated at" not in run_default.stderr, run_default.stderr
    assert json.loads((tmp_path / "r0" / "run.json").read_text())["rate_hz"] == 0.5  # the recogniser's rate
    said = "was calibrated at 0.5 Hz, where its window of 2 samples spans 4 s; --rate 1 samples at 1 Hz, where it spans 2 s"
    for args in (
        ("detect", recognizer, video, "--rate", "1", "--json"),
        ("run", tiny_folder, video, "--recognizer", recognizer, "--rate", "1", "--out", tmp_path / "r1"),
    ):
        result = cli_in_process(*args)
        assert f"WARNING: the recognizer for 'melting:b' on entire {said}" in result.stderr, result.stderr
    stored = cli_in_process("detect", recognizer, tmp_path / "at1" / "series.csv")
    assert "samples at 1 Hz, where it spans 2 s" in stored.stderr and "the series" in stored.stderr, stored.stderr


def test_a_live_run_slower_than_its_pace_warns_and_records_it(tiny_folder, videos, tmp_path, camera_speed, capsys):
    """A camera at 30 frames/s sampled at 30 Hz by an encoder that takes 0.1 s (a slow robot PC): the run says,
    on stderr, that it falls behind, with the rate it scored and what its SMA window then spans, and run.json
    records it. The SMA stays 10 samples: the warning is what keeps the late event from being silent."""
    from cookstate.cli import main
    from cookstate.runtime.towers.framepath import Model

    encode = Model.encode

    def slow(self, *args, **kwargs):
        time.sleep(0.1)
        return encode(self, *args, **kwargs)

    Model.encode = slow
    try:
        out = tmp_path / "slow"
        code = main(
            ["run", str(tiny_folder), str(videos["long"]), "--live", "--rate", "30", "--prompt", "melting:b",
             "--timeout", "9", "--out", str(out)]
        )  # fmt: skip
    finally:
        Model.encode = encode
    err = capsys.readouterr().err
    assert code == 0 and "frames (timeout)" in err, err  # it ran until --timeout
    warned = [line for line in err.splitlines() if "falling behind: scored" in line]
    assert len(warned) == 1 and "Hz of 30 Hz" in warned[0] and "not 0.333 s: events come late" in warned[0], err
    pace = json.loads((out / "run.json").read_text())["pace"]
    assert pace["behind_warnings"] == 1 and pace["behind"] and pace["rate_hz"] == 30.0, pace
    assert 0 < pace["slowest_scored_hz"] <= 10.0 and pace["last_warning"] in warned[0], pace
