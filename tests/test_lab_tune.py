"""The prompt lab's Tune (issue 38, item 4): the page tunes with `cookstate tune`'s own function, saves its file
byte for byte, can be stopped, and draws the weights and both curves. Random-weight towers: the weights prove
the machinery, not recognition."""

from __future__ import annotations

import json
import threading

from conftest import cli_in_process
from labpage import LabServer, click_reference_at
from test_tune import ANNOTATED, planted  # noqa: F401  (planted: the module fixture of stored runs with a step)

from cookstate.runtime.method.recognizer import Recognizer

pytest_plugins = ("labpage",)  # the page's fixtures: the model, its runs, the server, the browser
REFERENCE, OTHER = "b", "a"  # the page's reference is the second run given: it goes first to the tuner


def _planted_lab(planted, out):  # noqa: F811
    runs = planted["runs"]
    return LabServer(["lab", runs[OTHER], runs[REFERENCE], "--prompts", planted["candidates"], "--out", out,
                      "--port", "0"])  # fmt: skip


def _tune_body(seed: int, generations: int = 30) -> dict:
    return {"region": "entire", "at": ANNOTATED[REFERENCE], "reference": 1, "annotated": {"0": ANNOTATED[OTHER]},
            "seed": seed, "generations": generations, "window": 10}  # fmt: skip


def test_tunes_saved_file_is_cookstate_tunes_byte_for_byte(planted, tmp_path):  # noqa: F811
    out = tmp_path / "out"
    server = _planted_lab(planted, out)
    try:
        status, answer, _ = server.post("/api/tune", _tune_body(seed=3))
        assert status == 200, answer
        tuned = json.loads(answer)
        status, saved, _ = server.post("/api/tune/save", {"number": tuned["number"], "name": "page.json"})
        assert status == 200, saved
        status, answer, _ = server.post("/api/tune", _tune_body(seed=4))  # another seed: another file
        assert status == 200, answer
        other = json.loads(answer)["number"]
        status, refused, _ = server.post("/api/tune/save", {"number": tuned["number"], "name": "old.json"})
        assert status == 400 and b"tune again" in refused  # only the tune shown is saved
        assert server.post("/api/tune/save", {"number": other, "name": "seed4.json"})[0] == 200
    finally:
        server.stop()
    runs = planted["runs"]
    ran = cli_in_process("tune", runs[REFERENCE], runs[OTHER], "--prompts", planted["candidates"],
                         "--at", f"{runs[REFERENCE]}={ANNOTATED[REFERENCE]}", "--at", f"{runs[OTHER]}={ANNOTATED[OTHER]}",
                         "--region", "entire", "--seed", "3", "--generations", "30", "--window", "10",
                         "--out", out / "cli.json")  # fmt: skip
    assert ran.returncode == 0, ran.stderr
    assert (out / "page.json").read_bytes() == (out / "cli.json").read_bytes()
    assert (out / "seed4.json").read_bytes() != (out / "cli.json").read_bytes()
    recognizer = Recognizer.load(out / "page.json")
    assert recognizer.ensemble is not None and len(recognizer.ensemble.members) == 6
    assert [m.prompt for m in recognizer.ensemble.members] == [w["prompt"] for w in tuned["weights"]]
    assert recognizer.threshold == tuned["threshold"]  # the threshold the page drew is the file's


def test_stop_keeps_the_best_weights_so_far(planted, tmp_path):  # noqa: F811
    server = _planted_lab(planted, tmp_path / "out")
    answers: list = []
    try:
        tuning = threading.Thread(target=lambda: answers.append(server.post("/api/tune", _tune_body(0, 10**6))))
        tuning.start()
        stopping = False
        for _ in range(200):  # until the tune holds the tuner: Stop says whether one ran
            status, answer, _ = server.post("/api/tune/stop", {})
            assert status == 200, answer
            if json.loads(answer)["stopping"]:
                stopping = True
                break
            tuning.join(0.05)
        tuning.join(60)
        assert stopping and not tuning.is_alive()
        status, answer, _ = answers[0]
        assert status == 200, answer
        tuned = json.loads(answer)
        assert tuned["interrupted"] is True
        assert any("keeping the best weights so far" in line for line in tuned["log"])
        assert server.post("/api/tune/save", {"number": tuned["number"], "name": "stopped.json"})[0] == 200
        assert json.loads(server.post("/api/tune/stop", {})[1])["stopping"] is False  # none runs now
    finally:
        server.stop()
    recognizer = Recognizer.load(tmp_path / "out" / "stopped.json")  # a whole, valid ensemble
    assert recognizer.ensemble is not None and len(recognizer.ensemble.members) == 6


def test_the_labs_other_requests_are_answered_while_cma_es_runs(planted, tmp_path):  # noqa: F811
    """A tune held the lab's lock through CMA-ES, so every other request of the page (a new pair's curves, a
    moment) waited for the whole tune. Here the tuner is held between two generations
    (where it reads its stop event) while the lab adds a pair, draws its curves and calibrates a moment."""
    from cookstate.lab.labstate import Lab
    from cookstate.lab.labtune import TuneRequest

    runs = planted["runs"]
    lab = Lab([runs[OTHER], runs[REFERENCE]], tmp_path / "out", prompts_files=[planted["candidates"]])
    in_cma_es, answered = threading.Event(), threading.Event()

    class HeldBetweenGenerations(threading.Event):
        def is_set(self) -> bool:
            in_cma_es.set()
            answered.wait(60)
            return super().is_set()

    lab.tuner.stop_event = HeldBetweenGenerations()
    request = TuneRequest("entire", ANNOTATED[REFERENCE], 1, {0: ANNOTATED[OTHER]}, 0, 30, 10)
    tuned: list = []
    tuning = threading.Thread(target=lambda: tuned.append(lab.tuner.tune(request)))
    tuning.start()
    assert in_cma_es.wait(60), "the tune never reached CMA-ES"
    page: list = []

    def other_requests() -> None:
        label = lab.add_pair("Golden onions", "Raw onions")
        page.append(lab.curves(label))
        page.append(lab.moment(label, "entire", ANNOTATED[REFERENCE], 1, {}, 10))

    asking = threading.Thread(target=other_requests, daemon=True)  # where it waits for the tune, it never ends
    asking.start()
    asking.join(30)
    done = not asking.is_alive()
    answered.set()
    tuning.join(60)
    assert done, "the lab's other requests waited for the tune"
    assert len(page[0]) == 2 and page[1].recognizer.threshold is not None  # both runs' curves; a moment
    assert not tuning.is_alive() and tuned and tuned[0]["interrupted"] is False


def test_tune_clicked_draws_the_weights_and_both_curves_on_every_recording(page, lab_runs, tmp_path):
    runs, _ = lab_runs
    click_reference_at(page, 0.5)
    page.get_by_test_id("tune-generations").fill("15")
    page.get_by_test_id("tune").click()
    page.wait_for_selector("[data-testid=tuned][data-number]")
    pairs = ["boil:plain", "boil:rolling", "butter:b"]  # labpage.CANDIDATES: the --prompts file the lab was given
    bars = page.locator("[data-testid=weight-bar]")
    assert bars.count() == 2 * len(pairs)  # a positive and a negative bar per candidate pair
    weights = {side: sum(float(bars.nth(i).get_attribute("data-weight")) for i in range(bars.count())
                         if bars.nth(i).get_attribute("data-side") == side) for side in ("positive", "negative")}  # fmt: skip
    assert abs(weights["positive"] - 1) < 1e-9 and abs(weights["negative"] - 1) < 1e-9
    widest = max(range(bars.count()), key=lambda i: float(bars.nth(i).get_attribute("data-weight")))
    assert bars.nth(widest).bounding_box()["width"] > 0
    best = page.get_by_test_id("tuned").get_attribute("data-best")
    assert best in pairs
    page.locator(f'[data-testid=candidate][data-prompt="{best}"][data-region=entire]').click()  # the pair shown
    page.wait_for_selector(f'[data-testid=curve][data-prompt="{best}"][data-region=entire]')
    page.screenshot(path=str(tmp_path / "tuned.png"), full_page=True)
    for index, run in enumerate(runs):
        card = page.locator(f'[data-testid=recording][data-index="{index}"]')
        drawn = {}
        for kind in ("ensemble", "pair"):
            curve = card.locator(f"[data-testid=tune-curve][data-kind={kind}]")
            assert curve.count() == 1, (run, kind)
            drawn[kind] = curve.evaluate("node => node.values")
        assert len(drawn["ensemble"]["sma"]) == len(drawn["pair"]["sma"]) == len(drawn["ensemble"]["t"]) > 0
        assert drawn["ensemble"]["sma"] != drawn["pair"]["sma"]  # two curves, not one drawn twice
        shown = card.locator(f'[data-testid=curve][data-prompt="{best}"][data-region=entire]')
        # the best pair's curve beside the ensemble is the page's own curve of that pair
        assert shown.evaluate("node => node.values.sma") == drawn["pair"]["sma"]
        assert card.locator("[data-testid=tune-chart] canvas").count() == 1
    assert "random weights" in page.get_by_test_id("tuned").inner_text().lower()
