"""`cookstate lab`: the prompt lab's page, driven in a real browser (Debian's Chromium, through Playwright), its
numbers compared with the commands' (rescore, select, calibrate, detect), and its guards attacked over HTTP."""

from __future__ import annotations

import http.client
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import cli, cli_in_process, make_video
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from labpage import REGIONS, LabServer, add_pair, click_reference_at, rescored

from cookstate.runtime.stored.seriescsv import read_series
from cookstate.runtime.towers.prompts import PromptPair

pytest_plugins = ("labpage",)  # the page's fixtures: the model, its runs, the server, the browser


# -- the page -------------------------------------------------------------------------------------------
def test_a_new_sentence_draws_rescores_curves_on_every_recording(page, lab_runs, tmp_path):
    runs, _ = lab_runs
    assert "RANDOM WEIGHTS" in page.get_by_test_id("random-weights").inner_text()  # tiny: random, said loudly
    assert page.get_by_test_id("recording").count() == 3
    assert [page.get_by_test_id("recording").nth(i).get_attribute("data-run") for i in range(3)] == [
        r.name for r in runs
    ]
    page.evaluate(  # the progress indicator: shown while the text tower and the scoring run, hidden after
        """() => new MutationObserver(() => { if (!document.getElementById('busy').hidden) window.busySeen = true; })
            .observe(document.getElementById('busy'), {attributes: true})"""
    )
    label = add_pair(page)
    assert page.evaluate("window.busySeen") is True and page.get_by_test_id("busy").is_hidden()
    assert float(page.get_by_test_id("timing").get_attribute("data-text-tower-ms")) > 0  # new sentences: embedded
    curves = page.locator(f'[data-testid=curve][data-prompt="{label}"]')
    assert curves.count() == 3 * 2  # every recording x region
    for run in runs:
        expected = read_series(rescored(run, tmp_path / run.name))
        for region in ("entire", "contents"):
            curve = page.locator(
                f'[data-testid=curve][data-run="{run.name}"][data-region="{region}"][data-prompt="{label}"]'
            )
            shown = curve.evaluate("element => element.values")
            series = expected.get(region, label)
            assert shown["t"] == list(series.t)  # exact: float64 through JSON, no rounding anywhere
            assert shown["p_pos"] == list(series.p_pos)
            assert shown["sma"] == list(series.sma)
    assert float(page.get_by_test_id("timing").get_attribute("data-ms")) > 0


def test_clicking_a_time_gives_calibrates_threshold_and_the_detections(page, lab_runs, lab_out, tmp_path):
    runs, _ = lab_runs
    label = add_pair(page)
    page.get_by_test_id("region").select_option("contents")
    at = click_reference_at(page, 0.6)
    reference = read_series(rescored(runs[0], tmp_path / "reference"))
    assert at in list(reference.get("contents", label).t)  # a click picks a sample time, exactly
    recognizer = tmp_path / "calibrated.json"
    result = cli(
        "calibrate", tmp_path / "reference" / "series.csv", "--at", repr(at), "--region", "contents",
        "--prompt", label, "--window", "10", "--out", recognizer,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    threshold = json.loads(recognizer.read_text())["threshold"]
    assert float(page.get_by_test_id("threshold").get_attribute("data-value")) == threshold
    assert page.get_by_test_id("threshold").inner_text() == f"{threshold:.6f}"
    # each recording's detection is `detect`'s on its rescored series; the Diff where an annotated time is typed
    third = page.locator('[data-testid=recording][data-run="third"]')
    third.get_by_test_id("annotated").fill("1.5")
    third.get_by_test_id("annotated").dispatch_event("change")
    page.wait_for_function(
        "document.querySelector('[data-testid=result][data-run=third] [data-testid=diff]')?.textContent !== 'NA'"
        " || window.cookstateLab.moment.detections[2].detected === null"
    )
    for index, run in enumerate(runs):
        detect = cli("detect", recognizer, rescored(run, tmp_path / f"d{index}"), "--json")
        assert detect.returncode in (0, 1), detect.stderr
        detected = json.loads(detect.stdout.strip().splitlines()[-1])["t"]
        shown = page.evaluate(f"window.cookstateLab.moment.detections[{index}]")
        assert shown["detected"] == detected, (run.name, detect.stdout)
    row = page.evaluate("window.cookstateLab.moment.detections[2]")
    assert row["annotated"] == 1.5
    assert row["diff"] == (None if row["detected"] is None else row["detected"] - 1.5)  # signed: detected - annotated
    cell = page.locator("[data-testid=result][data-run=third] [data-testid=diff]").inner_text()
    assert cell == ("NA" if row["diff"] is None else f"{row['diff']:+.2f}")  # the command line's precision
    assert "random weights" in page.get_by_test_id("warnings").inner_text()  # calibrate's warning, as it prints it
    assert "random weights" in result.stderr


def test_save_writes_calibrates_file_byte_for_byte_under_out(page, lab_runs, lab_out, tmp_path):
    runs, _ = lab_runs
    label = add_pair(page)
    page.get_by_test_id("region").select_option("entire")
    at = click_reference_at(page, 0.8)
    page.get_by_test_id("save-name").fill("boil/pot.json")
    page.get_by_test_id("save").click()
    page.wait_for_function("document.querySelector('[data-testid=saved]').textContent !== ''")
    saved = Path(page.get_by_test_id("saved").inner_text())
    assert saved == lab_out / "boil" / "pot.json"
    expected = lab_out / "boil" / "by-calibrate.json"  # the same folder: model_dir is written relative to it
    result = cli(
        "calibrate", rescored(runs[0], tmp_path / "reference"), "--at", repr(at), "--region", "entire",
        "--prompt", label, "--window", "10", "--out", expected,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert saved.read_bytes() == expected.read_bytes()
    # again without overwrite: refused, the file kept; with it ticked: written
    before = saved.stat().st_mtime_ns
    page.get_by_test_id("save").click()
    page.wait_for_selector("[data-testid=save-error]:not([hidden])")  # beside the button, not a banner far off
    assert "exists" in page.get_by_test_id("save-error").inner_text() and saved.stat().st_mtime_ns == before
    page.get_by_test_id("overwrite").check()
    page.get_by_test_id("save").click()
    page.wait_for_function(f"document.querySelector('[data-testid=saved]').textContent === {str(saved)!r}")


def test_candidates_table_holds_selects_numbers_sorts_and_shows_a_row(page, lab_runs, lab_model):
    runs, candidates = lab_runs
    result = cli("select", *runs, "--model", lab_model, "--prompts", candidates, "--json")
    assert result.returncode == 0, result.stderr
    expected = json.loads(result.stdout)
    rows = page.get_by_test_id("candidate")
    assert rows.count() == len(expected) == 6
    for i, want in enumerate(expected):
        row = rows.nth(i)
        assert (row.get_attribute("data-region"), row.get_attribute("data-prompt")) == (want["region"], want["prompt"])
        assert row.locator("td").nth(2).inner_text() == f"{want['slope']:.6f}"
    page.locator("#candidates th[data-key=mean_slope]").click()  # highest mean first
    means = [float(rows.nth(i).locator("td").nth(3).inner_text()) for i in range(rows.count())]
    assert means == sorted(means, reverse=True)
    page.locator("#candidates th[data-key=mean_slope]").click()
    means = [float(rows.nth(i).locator("td").nth(3).inner_text()) for i in range(rows.count())]
    assert means == sorted(means)
    rows.nth(0).click()
    prompt = rows.nth(0).get_attribute("data-prompt")
    page.wait_for_selector(f'[data-testid=curve][data-prompt="{prompt}"]')
    assert page.locator(f'[data-testid=curve][data-prompt="{prompt}"]').count() == 6


def test_the_scrubber_shows_the_runs_frame_with_its_regions(page, server):
    page.wait_for_function(  # every recording shows its first frame at once
        "[...document.querySelectorAll('[data-testid=frame]')].every(image => image.naturalWidth > 0)"
    )
    card = page.locator('[data-testid=recording][data-index="1"]')
    first = card.get_by_test_id("frame").get_attribute("src")
    scrubber = card.get_by_test_id("scrubber")
    scrubber.fill("10")
    scrubber.dispatch_event("input")
    page.wait_for_function(
        f"document.querySelectorAll('[data-testid=frame]')[1].getAttribute('src') !== {first!r}"
        " && document.querySelectorAll('[data-testid=frame]')[1].complete"
    )
    assert card.get_by_test_id("frame-time").inner_text() == "t = 1.00 s"
    status, body, headers = server.request("GET", "/api/frame?run=1&t=1.0")
    assert status == 200 and headers["content-type"] == "image/jpeg" and body[:2] == b"\xff\xd8"
    import cv2
    import numpy as np

    image = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape[1] >= 640  # the debug view: the frame scaled up, its boxes, the panel under it


# -- the guards -----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "path",
    [
        "/static/../../pyproject.toml",
        "/static/..%2f..%2fpyproject.toml",
        "/static/%2e%2e/%2e%2e/etc/passwd",
        "/static/server.py",
        "/static//etc/passwd",
        "/../../../../etc/passwd",
        "/api/frame?run=../../etc/passwd&t=0",
        "/api/frame?run=-1&t=0",
        "/api/frame?run=3&t=0",
        "/api/frame?run=0&t=nan",
    ],
)
def test_no_request_path_reaches_the_filesystem(server, path):
    status, body, _ = server.request("GET", path)
    assert status in (400, 404), (path, status)
    assert b"root:" not in body and b"[project]" not in body and b"import" not in body


@pytest.mark.parametrize(
    "name", ["../evil.json", "/tmp/evil.json", "a/../../evil.json", "..", "x/./../../evil.json", "evil.txt", ""]
)
def test_save_writes_nowhere_but_under_out(server, lab_out, name):
    label = PromptPair.adhoc("Boiling water", "Still water").name
    status, _, _ = server.post("/api/curves", {"positive": "Boiling water", "negative": "Still water"})
    assert status == 200
    before = set(lab_out.parent.rglob("*"))
    status, body, _ = server.post(
        "/api/save", {"prompt": label, "region": "entire", "at": 1.0, "reference": 0, "name": name}
    )
    assert status == 400, body
    assert set(lab_out.parent.rglob("*")) == before and not Path("/tmp/evil.json").exists()


def test_a_link_inside_out_leading_out_is_not_followed(server, lab_out, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (lab_out / "link").symlink_to(outside)
    try:
        label = PromptPair.adhoc("Boiling water", "Still water").name
        server.post("/api/curves", {"positive": "Boiling water", "negative": "Still water"})
        status, body, _ = server.post(
            "/api/save", {"prompt": label, "region": "entire", "at": 1.0, "name": "link/evil.json"}
        )
        assert status == 400 and b"out of the output folder" in body
        assert list(outside.iterdir()) == []
    finally:
        (lab_out / "link").unlink()


def test_oversized_and_foreign_requests_are_refused(server):
    big = json.dumps({"positive": "a" * 100_000, "negative": "b"}).encode()
    status, body, _ = server.request("POST", "/api/curves", big, {"content-type": "application/json"})
    assert status == 413
    # chunked: no Content-Length to trust; the body is counted as it comes
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    connection.request(
        "POST", "/api/curves", body=iter([b"{" + b" " * 40_000] * 3), headers={"content-type": "application/json"},
        encode_chunked=True,
    )  # fmt: skip
    assert connection.getresponse().status == 413
    connection.close()
    status, _, _ = server.request("POST", "/api/curves", b"{}", {"content-type": "text/plain"})
    assert status == 415  # a form on another site cannot post JSON without asking first (CORS preflight)
    status, _, _ = server.request("GET", "/api/state", headers={"host": "evil.example:80"})
    assert status == 403  # DNS rebinding: a page of another name reaching 127.0.0.1
    long = "a" * 1001
    status, body, _ = server.post("/api/curves", {"positive": long, "negative": "b"})
    assert status == 400 and b"1001 characters" in body
    status, body, _ = server.post("/api/moment", {"prompt": "nope", "region": "entire", "at": 1.0})
    assert status == 400 and b"no prompt" in body


def test_off_loopback_every_request_needs_the_token(lab_runs, lab_model, tmp_path):
    runs, _ = lab_runs
    lab = LabServer(["lab", runs[0], "--model", lab_model, "--host", "0.0.0.0", "--out", tmp_path, "--port", "0"])
    try:
        assert lab.token is not None and len(lab.token) >= 40
        assert lab.request("GET", "/api/state")[0] == 403
        assert lab.request("GET", "/api/state?token=" + "x" * len(lab.token))[0] == 403
        assert lab.request("GET", "/api/state", headers={"x-cookstate-token": lab.token[:-1]})[0] == 403
        assert lab.request("GET", "/static/lab.js")[0] == 403
        status, _, headers = lab.request("GET", "/?token=" + lab.token)
        assert status == 200 and lab.token in headers.get("set-cookie", "")
        cookie = headers["set-cookie"].split(";")[0]
        assert lab.request("GET", "/api/state", headers={"cookie": cookie})[0] == 200
        assert lab.request("GET", "/api/state", headers={"x-cookstate-token": lab.token})[0] == 200
    finally:
        status, stderr = lab.stop()
    assert status == 130 and "Traceback" not in stderr, stderr  # SIGTERM ends it quietly, as every command: 130
    again = LabServer(["lab", runs[0], "--model", lab_model, "--host", "0.0.0.0", "--out", tmp_path, "--port", "0"])
    try:
        assert again.token != lab.token  # a fresh one each start
    finally:
        again.stop()


def test_a_browser_asking_for_a_favicon_gets_no_404(server):
    status, body, _ = server.request("GET", "/favicon.ico")
    assert status == 204 and body == b""  # none to show; a browser's console stays clean (issue 39)


def test_loopback_is_the_default_and_needs_no_token(server):
    assert server.host == "127.0.0.1" and server.token is None
    status, body, _ = server.request("GET", "/")
    assert status == 200 and b'data-testid="positive"' in body
    status, body, _ = server.request("GET", "/static/uPlot.iife.min.js")
    assert status == 200 and b"uPlot" in body  # served from the package: the page works offline


def test_lab_without_its_extra_names_the_extra(lab_runs, lab_model, tmp_path):
    runs, _ = lab_runs
    block = """
import sys

class _Missing:  # as an environment without the extra: `import uvicorn` finds no module
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('starlette', 'uvicorn'):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, _Missing())
"""
    code = (
        f"import sys\nfrom cookstate.cli import main\nsys.exit(main({['lab', str(runs[0]), '--out', str(tmp_path)]!r}))"
    )
    result = subprocess.run([sys.executable, "-c", block + "\n" + code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "pip install 'cookstate[lab]'" in result.stderr and "Traceback" not in result.stderr


def test_bad_runs_are_refused_before_serving(lab_runs, lab_model, tmp_path):
    runs, _ = lab_runs
    link = tmp_path / "link"
    link.symlink_to(runs[0])  # the same run by another path: `select`'s rule, by real path, refuses it
    result = cli("lab", runs[0], link, "--model", lab_model, "--out", tmp_path / "o", "--port", "0", timeout=120)
    assert result.returncode == 2 and "is given twice" in result.stderr
    result = cli("lab", tmp_path, "--model", lab_model, "--out", tmp_path / "o", "--port", "0")
    assert result.returncode == 2 and "not a stored run" in result.stderr


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    name=st.lists(
        st.sampled_from(["..", ".", "a", "b.json", "/", "\\\\", "link", "x.json", "\0", "é", " "]),
        min_size=1,
        max_size=6,
    ).map("".join)
)
def test_any_name_is_refused_or_lands_under_out(tmp_path, name):
    from cookstate.lab.labstate import output_path
    from cookstate.runtime.base.errors import CookstateError

    out = tmp_path / "out"
    (out / "inside").mkdir(parents=True, exist_ok=True)
    if not (out / "link").is_symlink():
        (out / "link").symlink_to(tmp_path)
    try:
        path = output_path(out, name)
    except CookstateError:
        return
    resolved = path.resolve()
    assert resolved.parent == out.resolve() or out.resolve() in resolved.parents
    assert path.name.endswith(".json") and not path.is_dir()


def test_a_candidates_file_the_model_refuses_fails_before_serving(lab_runs, lab_model, tmp_path):
    runs, _ = lab_runs
    clash = tmp_path / "clash.toml"
    clash.write_text('[vaporization]\nb = { positive = "Not the folder\'s sentence", negative = "Nor this" }\n')
    result = cli("lab", *runs, "--model", lab_model, "--prompts", clash, "--out", tmp_path / "o", "--port", "0")
    assert result.returncode == 2 and "vaporization:b" in result.stderr and "serving" not in result.stdout


# -- the Python API under the page ----------------------------------------------------------------------
def test_frames_come_from_the_recording_a_run_names_bags_included(lab_runs, lab_model, tmp_path):
    from bagmaker import video_frames, write_bag

    from cookstate.lab.labstate import Lab
    from cookstate.runtime.base.errors import CookstateError

    runs, _ = lab_runs
    video = tmp_path / "pot.avi"
    make_video(video, seconds=2.0, fps=30, seed=9)
    bag = write_bag(tmp_path / "pot_db3", video_frames(video), "db3")
    result = cli("run", lab_model, bag, *REGIONS, "--prompt", "vaporization:b", "--out", tmp_path / "bagrun")
    assert result.returncode == 0, result.stderr
    moved = tmp_path / "moved"
    shutil.copytree(runs[1], moved)
    lab = Lab([tmp_path / "bagrun", moved], tmp_path / "out", lab_model)
    assert lab.recording(0)[1] is None
    frame = lab.frame(0, 1.0)
    assert frame.ndim == 3 and frame.shape[1] >= 640  # the debug view of the bag's frame at 1.0 s
    # a run whose recording changed since: the reason, naming the file, and no frame of another recording
    source = Path(json.loads((moved / "run.json").read_text())["source_file"]["path"])
    saved = source.read_bytes()
    try:
        source.write_bytes(saved[: len(saved) // 2])
        fresh = Lab([moved], tmp_path / "out", lab_model)
        path, why = fresh.recording(0)
        assert why is not None and str(source) in why and "changed size" in why
        with pytest.raises(CookstateError, match="changed size"):
            fresh.frame(0, 0.5)
    finally:
        source.write_bytes(saved)
    with pytest.raises(CookstateError, match="no run"):
        lab.frame(5, 0.0)


# -- request bodies: one parser, 400 for whatever is malformed ------------------------------------------
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=8,
)
BODY_KEYS = ("prompt", "positive", "negative", "region", "at", "reference", "annotated", "name", "overwrite")
KNOWN_LABEL = PromptPair.adhoc("Boiling water", "Still water").name


def _bodies():
    fields = st.fixed_dictionaries(
        {},
        optional={key: JSON_VALUES for key in BODY_KEYS}
        | {"prompt": st.sampled_from([KNOWN_LABEL, "boil:plain"]) | JSON_VALUES}
        | {"region": st.sampled_from(["entire", "contents"]) | JSON_VALUES}
        | {"at": st.sampled_from([1.0, -1, 10**400]) | JSON_VALUES},
    )
    deep = st.tuples(st.sampled_from([b"[", b'{"a":', b'{"at":[']), st.integers(1, 12_000)).map(lambda p: p[0] * p[1])
    return st.one_of(fields.map(lambda d: json.dumps(d).encode()), JSON_VALUES.map(lambda v: json.dumps(v).encode()),
                     st.binary(max_size=64), deep)  # fmt: skip


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=st.sampled_from(["/api/curves", "/api/moment", "/api/save"]), body=_bodies())
@example(path="/api/curves", body=b"[" * 60_000)
@example(path="/api/moment", body=json.dumps({"prompt": KNOWN_LABEL, "region": [], "at": 1.0}).encode())
@example(path="/api/moment", body=json.dumps({"prompt": KNOWN_LABEL, "region": "entire", "at": 10**400}).encode())
def test_every_malformed_body_is_a_400_never_a_500(server, path, body):
    assert server.post("/api/curves", {"positive": "Boiling water", "negative": "Still water"})[0] == 200
    status, answer, _ = server.request("POST", path, body, {"content-type": "application/json"})
    too_big = len(body) > 64 * 1024  # the guard's 413, before any parser: 9363 x '{"at":[' is 65541 bytes
    assert status in ((413,) if too_big else (200, 400, 404, 409)), (path, body[:200], status, answer[:300])
    if status != 200:
        assert json.loads(answer)["error"]  # a message for the page's error banner


def test_concurrent_saves_of_one_name_give_one_file_and_409s(server, lab_out):
    from concurrent.futures import ThreadPoolExecutor

    assert server.post("/api/curves", {"positive": "Boiling water", "negative": "Still water"})[0] == 200
    for attempt in range(5):
        name = f"race/{attempt}.json"
        body = {"prompt": KNOWN_LABEL, "region": "entire", "at": 1.0 + attempt / 10, "name": name}
        with ThreadPoolExecutor(8) as pool:
            statuses = sorted(status for status, _, _ in pool.map(lambda _: server.post("/api/save", body), range(8)))
        assert statuses == [200] + [409] * 7, (name, statuses)  # one save per name; the others told it exists
        assert json.loads((lab_out / name).read_text())["annotated"] == body["at"]
    statuses = [server.post("/api/save", {**body, "overwrite": True, "at": 2.0})[0] for _ in range(2)]
    assert statuses == [200, 200] and json.loads((lab_out / name).read_text())["annotated"] == 2.0


def test_the_page_calibrates_as_calibrate_does_whatever_window_the_run_was_recorded_with(lab_runs, lab_model, tmp_path):
    """A run recorded with --window 5: the page's threshold is `calibrate RUN --at T`'s (its default window,
    the paper's 10), byte for byte; and the page's warnings are the commands' (a run at another rate)."""
    from cookstate.lab.labstate import Lab

    runs, _ = lab_runs
    video = make_video(tmp_path / "w5.avi", seconds=3.0, fps=30, seed=3)
    five = tmp_path / "five"
    result = cli_in_process("run", lab_model, video, *REGIONS, "--prompt", "vaporization:b", "--window", "5",
                            "--out", five)  # fmt: skip
    assert result.returncode == 0, result.stderr
    slow = tmp_path / "slow"  # the same recording sampled at 5 Hz
    result = cli_in_process("run", lab_model, video, *REGIONS, "--prompt", "vaporization:b", "--rate", "5",
                            "--out", slow)  # fmt: skip
    assert result.returncode == 0, result.stderr
    sentences = json.loads((five / "run.json").read_text())["prompts"]["vaporization:b"]
    own = tmp_path / "own.toml"  # the run's own prompt, as a candidate the page can pick
    own.write_text(f"[vaporization]\nb = {{ positive = {json.dumps(sentences['positive'])}, "
                   f"negative = {json.dumps(sentences['negative'])} }}\n")  # fmt: skip
    out = tmp_path / "out"
    lab = Lab([five, slow], out, lab_model, [own])
    at = float(lab.runs[0].t[20])
    saved = lab.save("vaporization:b", "entire", at, "page.json")
    by_calibrate = out / "calibrate.json"
    result = cli("calibrate", five, "--at", repr(at), "--region", "entire", "--out", by_calibrate)
    assert result.returncode == 0, result.stderr
    assert saved.read_bytes() == by_calibrate.read_bytes()  # the threshold to the bit, and every other field
    moment = lab.moment("vaporization:b", "entire", at)
    detect = cli("detect", by_calibrate, slow)
    rate_warnings = [w for w in moment.warnings if "Hz" in w]
    assert len(rate_warnings) == 1 and rate_warnings[0] in detect.stderr  # `detect`'s warning, word for word
    twin = tmp_path / "elsewhere" / "five"  # another run of the same folder name: two runs, shown by path
    shutil.copytree(five, twin)
    assert Lab([five, twin], out, lab_model).names == [str(five), str(twin)]


def test_a_slow_recording_check_does_not_hold_the_page(lab_runs, lab_model, tmp_path):
    """Lab.recording hashes a video whose mtime moved; meanwhile the page's other calls are answered."""
    import threading
    import time

    from cookstate.lab.labstate import Lab

    runs, _ = lab_runs
    run = tmp_path / "run"
    shutil.copytree(runs[0], run)
    video = tmp_path / "big.avi"
    with open(video, "wb") as handle:
        handle.truncate(3 << 30)  # 3 GiB, sparse: seconds of sha256, no disk
    meta = json.loads((run / "run.json").read_text())
    meta["source_file"] = {**meta["source_file"], "path": str(video), "size": 3 << 30, "mtime_ns": 1}
    (run / "run.json").write_text(json.dumps(meta))
    lab = Lab([run], tmp_path / "out", lab_model)
    label = lab.add_pair("Boiling water", "Still water")
    checking = threading.Thread(target=lab.recording, args=(0,))
    checking.start()
    time.sleep(0.3)
    started = time.perf_counter()
    lab.curves(label)
    answered = time.perf_counter() - started
    assert checking.is_alive(), "the second call waited for the hash (or the hash took under 0.3 s)"
    checking.join()
    assert answered < 1.0 and "changed content" in lab.recording(0)[1]
