"""`cookstate lab` as a designer lives in it (issue 39): what is saved is what is shown, a refused or cleared
time leaves no numbers, each recording keeps its time, a hidden prompt is never the one calibrated, the page's
saved file is `calibrate`'s on a `rescore` for every time and window, a reload restores the session, charts that
can be read, and the docs' screenshot."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from conftest import cli, cli_in_process
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from labpage import NEGATIVE, POSITIVE, LabServer, add_pair, click_reference_at, rescored

pytest_plugins = ("labpage",)  # the page's fixtures: the model, its runs, the server, the browser


# -- issue 39: saved is shown, refusals clear, times belong to their recording ------------------------------
def _type_at(page, value: str) -> None:
    page.get_by_test_id("at").fill(value)
    page.get_by_test_id("at").dispatch_event("change")


def _threshold_shown(page) -> str:
    return page.get_by_test_id("threshold").get_attribute("data-value")


def test_a_cleared_time_saves_nothing_and_says_so_at_the_button(page, lab_out):
    add_pair(page)
    click_reference_at(page, 0.7)
    _type_at(page, "")
    page.wait_for_function("document.getElementById('threshold').dataset.value === ''")  # no stale threshold
    before = set(lab_out.rglob("*"))
    page.get_by_test_id("save-name").fill("cleared.json")
    page.get_by_test_id("save").click()
    page.wait_for_selector("[data-testid=save-error]:not([hidden])")
    assert "annotated time" in page.get_by_test_id("save-error").inner_text()
    assert set(lab_out.rglob("*")) == before and not (lab_out / "cleared.json").exists()


def test_a_time_past_the_end_is_refused_as_calibrate_refuses_it(page, lab_runs, tmp_path):
    runs, _ = lab_runs
    label = add_pair(page)
    _type_at(page, "100")
    page.wait_for_selector("[data-testid=moment-error]:not([hidden])")
    assert "after the end of the reference" in page.get_by_test_id("moment-error").inner_text()
    assert _threshold_shown(page) == ""
    result = cli("calibrate", rescored(runs[0], tmp_path / "r"), "--at", "100", "--region", "entire",
                 "--prompt", label, "--out", tmp_path / "x.json")  # fmt: skip
    assert result.returncode == 2 and "after the end of the reference" in result.stderr
    assert not (tmp_path / "x.json").exists()


def test_a_refused_time_leaves_no_old_numbers(page):
    add_pair(page)
    click_reference_at(page, 0.7)
    assert _threshold_shown(page) != "" and page.get_by_test_id("result").count() == 3
    _type_at(page, "-5")
    page.wait_for_selector("[data-testid=moment-error]:not([hidden])")
    assert _threshold_shown(page) == "" and page.get_by_test_id("threshold").inner_text() == "–"
    assert page.get_by_test_id("result").count() == 0
    assert page.evaluate("window.cookstateLab.moment") is None


def test_switching_the_reference_keeps_each_recordings_own_time(page):
    add_pair(page)
    _type_at(page, "1.5")
    page.wait_for_function("document.getElementById('threshold').dataset.value !== ''")
    page.get_by_test_id("reference").select_option("1")
    page.wait_for_function("document.getElementById('threshold').dataset.value === ''")
    assert page.get_by_test_id("at").input_value() == ""  # not the other recording's 1.5
    first = page.locator('[data-testid=recording][data-index="0"]').get_by_test_id("annotated")
    assert first.input_value() == "1.5" and first.is_enabled()  # kept as that recording's annotated time
    page.get_by_test_id("reference").select_option("0")
    assert page.get_by_test_id("at").input_value() == "1.5"


def test_a_hidden_prompt_is_neither_calibrated_nor_saved(page, lab_out):
    label = add_pair(page)
    click_reference_at(page, 0.7)
    page.locator(f'[data-testid=hide][data-prompt="{label}"]').click()
    options = page.locator("#prompt option").evaluate_all("options => options.map(o => o.value)")
    assert label not in options
    assert page.get_by_test_id("prompt").input_value() != label
    page.get_by_test_id("save-name").fill("hidden.json")
    page.get_by_test_id("save").click()
    page.wait_for_function(
        "document.querySelector('[data-testid=saved]').textContent !== ''"
        " || !document.querySelector('[data-testid=save-error]').hidden"
    )
    saved = lab_out / "hidden.json"
    assert not saved.exists() or json.loads(saved.read_text())["prompt"] != label


def test_the_runs_own_prompts_are_shown_at_load_and_the_frame_draws_the_pages_series(page, server, lab_runs, tmp_path):
    options = page.locator("#prompt option").evaluate_all("options => options.map(o => o.value)")
    assert options == ["vaporization:b"]  # what the runs were recorded with, drawn at once
    assert page.locator('[data-testid=curve][data-prompt="vaporization:b"]').count() == 3 * 2
    # the frame panel draws the page's series (the chosen prompt on the chosen region), or boxes alone
    import cv2
    import numpy as np

    from cookstate.lab.labstate import Lab

    runs, candidates = lab_runs
    lab = Lab(runs, tmp_path, None, [candidates])
    assert lab.stored_prompts == ["vaporization:b"]
    status, bare, _ = server.request("GET", "/api/frame?run=0&t=1.0")
    status_with, drawn, _ = server.request("GET", "/api/frame?run=0&t=1.0&prompt=vaporization:b&region=contents")
    assert status == 200 and status_with == 200
    bare_image = cv2.imdecode(np.frombuffer(bare, np.uint8), cv2.IMREAD_COLOR)
    drawn_image = cv2.imdecode(np.frombuffer(drawn, np.uint8), cv2.IMREAD_COLOR)
    assert bare_image.shape != drawn_image.shape or not np.array_equal(bare_image, drawn_image)
    from cookstate.runtime.view.debugview import drawing_of_series

    drawing = drawing_of_series(lab.curves("vaporization:b")[0], 1.0, keys=[("contents", "vaporization:b")])
    assert [view.region for view in drawing.series] == ["contents"] and len(drawing.series) == 1
    assert drawing_of_series(lab.stored[0], 1.0, keys=[]).series == ()


def test_detect_runs_a_recogniser_saved_from_the_page_on_a_stored_run(page, lab_runs, lab_out, tmp_path):
    runs, _ = lab_runs
    label = add_pair(page)
    page.get_by_test_id("region").select_option("entire")
    click_reference_at(page, 0.7)
    page.get_by_test_id("save-name").fill("for-detect.json")
    page.get_by_test_id("save").click()
    page.wait_for_function("document.querySelector('[data-testid=saved]').textContent !== ''")
    saved = lab_out / "for-detect.json"
    for index, run in enumerate(runs):
        result = cli("detect", saved, run, "--json")  # the run's folder: its sentences scored from embeddings
        assert result.returncode in (0, 1), result.stderr
        by_rescore = cli("detect", saved, rescored(run, tmp_path / f"r{index}"), "--json")
        assert by_rescore.returncode == result.returncode, by_rescore.stderr
        detected = json.loads(result.stdout.strip().splitlines()[-1])["t"]
        assert detected == json.loads(by_rescore.stdout.strip().splitlines()[-1])["t"]
        assert detected == page.evaluate(f"window.cookstateLab.moment.detections[{index}].detected")
    assert label == json.loads(saved.read_text())["prompt"]


def test_a_reload_restores_the_pairs_times_reference_and_window(page):
    label = add_pair(page)
    page.get_by_test_id("window").fill("5")
    page.get_by_test_id("window").dispatch_event("change")
    page.get_by_test_id("full-window").uncheck()
    _type_at(page, "1.5")
    page.wait_for_function("document.getElementById('threshold').dataset.value !== ''")
    threshold = _threshold_shown(page)
    page.reload()
    page.wait_for_selector("body[data-ready=true]")
    page.wait_for_function("document.getElementById('threshold').dataset.value !== ''")
    assert page.get_by_test_id("at").input_value() == "1.5" and page.get_by_test_id("window").input_value() == "5"
    assert not page.get_by_test_id("full-window").is_checked()
    assert page.get_by_test_id("prompt").input_value() == label and _threshold_shown(page) == threshold
    chip = page.locator(f'[data-testid=chip][data-prompt="{label}"]')
    assert POSITIVE in chip.inner_text() and NEGATIVE in chip.inner_text()  # both sentences, told apart


@pytest.fixture(scope="module")
def lab_and_rescored(lab_runs, lab_model, tmp_path_factory):
    """The Python API under the page over the three runs, a pair added, and `rescore` of that pair on the
    reference: what `calibrate` is given on the command line."""
    from cookstate.lab.labstate import Lab

    runs, candidates = lab_runs
    out = tmp_path_factory.mktemp("hypothesis-out")
    lab = Lab(runs, out, lab_model, [candidates])
    label = lab.add_pair(POSITIVE, NEGATIVE)
    rescored_series = rescored(runs[0], tmp_path_factory.mktemp("rescored") / "reference")
    return lab, label, rescored_series, runs[0] / "series.csv"


SAVES = iter(range(10**6))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    at=st.floats(-0.5, 3.5, allow_nan=False) | st.sampled_from([0.0, 0.9, 2.9, 2.95, 3.0]),
    window=st.integers(1, 40),
    full_window=st.booleans(),
    region=st.sampled_from(["entire", "contents"]),
    own_prompt=st.booleans(),
)
@example(at=100.0, window=10, full_window=True, region="entire", own_prompt=False)  # issue 39 item 2
def test_the_pages_file_is_calibrates_on_a_rescore_for_every_time_and_window(
    lab_and_rescored, at, window, full_window, region, own_prompt
):
    """Done when of issue 39: the page's saved file equals `calibrate --at T --window W` on a rescore of the
    same pair, byte for byte, for every time and window the page takes; a time it refuses, calibrate refuses."""
    from cookstate.runtime.base.errors import CookstateError

    lab, label, rescored_series, own_series = lab_and_rescored
    prompt, series = ("vaporization:b", own_series) if own_prompt else (label, rescored_series)
    number = next(SAVES)
    by_calibrate = lab.out_dir / f"calibrate-{number}.json"
    result = cli_in_process(
        "calibrate", series, f"--at={at!r}", "--region", region, "--prompt", prompt, "--window", str(window),
        *([] if full_window else ["--no-full-window"]), "--out", by_calibrate,
    )  # fmt: skip
    try:
        saved = lab.save(prompt, region, at, f"page-{number}.json", window=window, full_window=full_window)
    except CookstateError as refused:
        assert result.returncode == 2 and str(refused) in result.stderr, (str(refused), result.stderr)
        return
    assert result.returncode == 0, result.stderr
    assert saved.read_bytes() == by_calibrate.read_bytes()


def test_the_charts_fit_their_values_and_the_calibrated_prompt_stands_out(page, lab_runs, lab_out, tmp_path):
    runs, _ = lab_runs
    label = add_pair(page)
    page.get_by_test_id("region").select_option("contents")
    page.get_by_test_id("prompt").select_option(label)
    _type_at(page, "0.2")  # before the first full window of 10 samples: the warning, in the page's own terms
    page.wait_for_function("document.getElementById('threshold').dataset.value !== ''")
    warnings = page.get_by_test_id("warnings").inner_text()
    assert "untick 'full window'" in warnings and "--" not in warnings
    page.get_by_test_id("window").fill("3")
    page.get_by_test_id("window").dispatch_event("change")  # the curves scored again with it
    page.get_by_test_id("full-window").uncheck()
    page.wait_for_function("document.getElementById('busy').hidden")
    at = click_reference_at(page, 0.6)
    assert page.get_by_test_id("at").input_value() == f"{at:.2f}".rstrip("0").rstrip(".")  # the CLI's precision
    page.wait_for_function("!document.getElementById('warnings').textContent.includes('full window')")
    chart = page.locator('[data-testid=recording][data-index="0"] [data-testid=chart]')
    low, high = float(chart.get_attribute("data-y-min")), float(chart.get_attribute("data-y-max"))
    drawn = page.evaluate(
        "[...document.querySelectorAll('[data-testid=recording][data-index=\"0\"] [data-testid=curve]')]"
        ".flatMap(c => [...c.values.p_pos, ...c.values.sma])"
    )
    assert low < min(drawn) and max(drawn) < high and high - low < 1.2 * (max(drawn) - min(drawn)) + 0.011
    calibrated = page.locator("[data-testid=recording][data-index='0'] [data-testid=curve].calibrated")
    assert calibrated.count() == 1 and calibrated.get_attribute("data-prompt") == label
    assert calibrated.get_attribute("data-region") == "contents"
    page.get_by_test_id("save-name").fill("window3.json")
    page.get_by_test_id("save").click()
    page.wait_for_function("document.querySelector('[data-testid=saved]').textContent !== ''")
    by_calibrate = lab_out / "window3-by-calibrate.json"
    result = cli("calibrate", rescored(runs[0], tmp_path / "r"), "--at", repr(at), "--region", "contents",
                 "--prompt", label, "--window", "3", "--no-full-window", "--out", by_calibrate)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert (lab_out / "window3.json").read_bytes() == by_calibrate.read_bytes()
    diff = page.locator("[data-testid=result][data-run=reference] [data-testid=diff]").inner_text()
    row = page.evaluate("window.cookstateLab.moment.detections[0]")
    assert diff == ("NA" if row["diff"] is None else f"{row['diff']:+.2f}")  # signed, the CLI's precision


SCALES = "[0, 1].map(i => window.cookstateLab.charts[i]).map(c => [c.scales.x.min, c.scales.x.max, c.scales.y.min, c.scales.y.max])"


def test_a_zoom_survives_the_charts_being_built_again_until_its_reset(page):
    """A designer zooms into a recording, then hides a prompt or picks another region: the charts are built again,
    and the zoom used to go with them. It stays until that chart's "reset zoom", which fits that chart alone."""
    add_pair(page)
    other = add_pair(page, "Bubbles rise in the pot", "Still water in the pot")
    fitted = page.evaluate(SCALES)
    over = page.locator('[data-testid=recording][data-index="0"] .u-over')
    box = over.bounding_box()
    left, top = box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.2
    page.mouse.move(left, top)
    page.mouse.down()
    page.mouse.move(left + box["width"] * 0.3, top + box["height"] * 0.5, steps=8)
    page.mouse.up()
    zoomed = page.evaluate(SCALES)
    assert zoomed[1] == fitted[1]  # only the chart dragged on
    x_min, x_max, y_min, y_max = zoomed[0]
    assert fitted[0][0] < x_min < x_max < fitted[0][1] and y_max - y_min < fitted[0][3] - fitted[0][2], (fitted, zoomed)
    page.locator(f'[data-testid=hide][data-prompt="{other}"]').click()  # the charts are built again
    page.wait_for_function(f"!document.querySelector('[data-testid=chip][data-prompt=\"{other}\"]')")
    page.get_by_test_id("region").select_option("contents")  # and again
    page.wait_for_function("window.cookstateLab.drawnFor.endsWith('|contents')")
    kept = page.evaluate(SCALES)
    assert kept[0] == zoomed[0], (zoomed, kept)
    page.locator('[data-testid=recording][data-index="0"] [data-testid=reset-zoom]').click()
    reset = page.evaluate(SCALES)
    assert reset[0][:2] == fitted[0][:2] and reset[0][3] - reset[0][2] > y_max - y_min, (fitted, reset)


def test_a_sentence_cut_at_the_context_is_said_beside_it(page):
    long = "a pot of water " + " ".join(f"bubble{k}" for k in range(90))  # past 77 tokens
    label = add_pair(page, long, "Calm water in a pot")
    said = page.get_by_test_id("cut-warnings").inner_text()
    assert "is cut at the" in said and "-token context" in said and "Calm water" not in said
    chip = page.locator(f'[data-testid=chip][data-prompt="{label}"]')
    assert chip.get_by_test_id("cut").count() == 1
    add_pair(page, "Short and plain", "Calm water in a pot")
    assert page.get_by_test_id("cut-warnings").inner_text() == ""


def test_a_detection_at_the_first_sample_that_may_fire_is_marked(lab_and_rescored):
    """'detected at 0.92 s' on every recording, with no hint why (issue 39 item 15): a detection at the first
    full window is one where the SMA starts at or above the threshold, and the page says so."""
    lab, label, _, _ = lab_and_rescored
    t = lab.runs[0].t
    first = lab.moment(label, "entire", float(t[0]), window=1, full_window=False).detections[0]
    assert first["detected"] == float(t[0]) and first["at_first_sample"] is True
    for row in lab.moment(label, "entire", float(t[-1]), window=3).detections:
        assert row["at_first_sample"] == (row["detected"] == float(lab.runs[row["run"]].t[2]))


DOCS = Path(__file__).resolve().parent.parent / "docs"


def test_the_docs_screenshot_shows_fitted_axes_and_both_sentences(browser, lab_runs, lab_model, tmp_path):
    """docs/lab.png, at a fixed size, from folders of neutral names (models/tiny-random, runs/NAME: what the page
    header and the panels show), written into docs/ only where COOKSTATE_DOCS_PICTURES=1 (beside the test's
    files otherwise), as tests/test_overlay.py makes the debug view's pictures."""
    runs, candidates = lab_runs
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "tiny-random").symlink_to(lab_model)
    (tmp_path / "runs").mkdir()
    for run in runs:
        (tmp_path / "runs" / run.name).symlink_to(run)
    shutil.copy(candidates, tmp_path / "candidates.toml")
    names = [f"runs/{run.name}" for run in runs]
    server = LabServer(["lab", *names, "--model", "models/tiny-random", "--prompts", "candidates.toml",
                        "--out", "recognizers", "--port", "0"], cwd=tmp_path)  # fmt: skip
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    try:
        page = context.new_page()
        page.goto(server.url)
        page.wait_for_selector("body[data-ready=true]")
        label = add_pair(page)
        page.get_by_test_id("region").select_option("contents")
        page.get_by_test_id("prompt").select_option(label)
        click_reference_at(page, 0.6)
        third = page.locator('[data-testid=recording][data-run="third"]')
        third.get_by_test_id("annotated").fill("2.5")
        third.get_by_test_id("annotated").dispatch_event("change")
        page.wait_for_function(
            "window.cookstateLab.moment && window.cookstateLab.moment.detections[2].annotated === 2.5"
        )
        page.wait_for_function(
            "[...document.querySelectorAll('[data-testid=frame]')].every(image => image.naturalWidth > 0)"
        )
        assert "models/tiny-random" in page.locator("#model").inner_text() and str(tmp_path) not in page.content()
        chip = page.locator(f'[data-testid=chip][data-prompt="{label}"]').inner_text()
        assert POSITIVE in chip and NEGATIVE in chip  # both sentences, as the picture shows them
        chart = page.locator('[data-testid=recording][data-index="0"] [data-testid=chart]')
        assert float(chart.get_attribute("data-y-max")) - float(chart.get_attribute("data-y-min")) < 0.9  # fitted
        pictures = DOCS if os.environ.get("COOKSTATE_DOCS_PICTURES") == "1" else tmp_path
        shot = pictures / "lab.png"
        page.screenshot(path=str(shot), full_page=True)
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 20_000
    finally:
        context.close()
        server.stop()


def test_a_run_folder_deleted_while_the_page_is_open_is_said(lab_runs, lab_model, tmp_path):
    from cookstate.lab.labstate import Lab

    runs, _ = lab_runs
    copy = tmp_path / "copy"
    shutil.copytree(runs[1], copy)
    lab = Lab([runs[0], copy], tmp_path / "out", lab_model)
    label = lab.add_pair(POSITIVE, NEGATIVE)
    at = float(lab.runs[0].t[-1])
    assert not any("no longer exists" in w for w in lab.moment(label, "entire", at).warnings)
    shutil.rmtree(copy)
    said = [w for w in lab.moment(label, "entire", at).warnings if "no longer exists" in w]
    assert len(said) == 1 and str(copy) in said[0]
