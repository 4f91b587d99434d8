"""The lab's page: time to curves for a new sentence pair on N five-minute stored runs, in a real browser.

    python -m benchmarks.lab_page [--runs 10] [--rounds 5] [--model DIR]

The runs: one real run of the benchmark video (random-weight ViT-B-32, int8, 2 regions; or --model), its
embeddings repeated to 3000 samples (5 minutes at 10 Hz; benchmarks/lab.py's _five_minute_run), copied to N
folders. `cookstate lab` serves them; Debian's Chromium (Playwright) types a pair and clicks Add. Measured,
from the click to every recording's curves being drawn (runs x 2 regions curve elements):
- a pair of new sentences (the text tower runs: the page shows its progress indicator meanwhile);
- pairs made of sentences embedded before (the goal: <= 1 s on 10 five-minute runs), median of --rounds,
  each shown alone (the one before hidden);
- the same, each drawn beside all the pairs before it (1, 2, ... --rounds shown).
The page's own figure (performance.now from submit to the charts drawn) and the server's (scoring) beside it.
Random weights: speed only.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"


def _serve(runs: list[Path], model: Path, out: Path) -> tuple[subprocess.Popen, str]:
    args = ["lab", *map(str, runs), "--model", str(model), "--out", str(out), "--port", "0"]
    code = f"import sys\nfrom cookstate.cli import main\nsys.exit(main({args!r}))"
    process = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    assert process.stdout is not None
    for line in process.stdout:
        found = re.search(r"serving (http://\S+)", line)
        if found:
            return process, found.group(1)
    raise RuntimeError("cookstate lab did not start")


def _add(page, positive: str, negative: str, curves: int, hide: bool = True) -> dict:
    from cookstate.runtime.towers.prompts import PromptPair

    label = PromptPair.adhoc(positive, negative).name
    page.get_by_test_id("positive").fill(positive)
    page.get_by_test_id("negative").fill(negative)
    started = time.perf_counter()
    page.get_by_test_id("add").click()
    page.wait_for_selector(f'[data-testid=timing][data-prompt="{label}"]', timeout=120_000)  # painted
    seconds = time.perf_counter() - started
    assert page.locator(f'[data-testid=curve][data-prompt="{label}"]').count() == curves
    timing = page.get_by_test_id("timing")
    figures = {key: float(timing.get_attribute(f"data-{key}")) for key in ("server-ms", "answer-ms", "draw-ms")}
    if hide:  # one pair shown at a time: the next is timed alone, not beside every earlier one
        page.locator(f'[data-testid=hide][data-prompt="{label}"]').click()
    return {
        "click_to_curves_s": round(seconds, 3),
        "page_ms": float(timing.get_attribute("data-ms")),
        "text_tower_ms": float(timing.get_attribute("data-text-tower-ms")),
        **figures,
    }


def measure(model: Path, video: Path, runs: int, rounds: int) -> dict:
    from playwright.sync_api import sync_playwright

    from cookstate.runtime.towers.framepath import Model

    from .lab import FIVE_MINUTES, _five_minute_run, _run_rate

    with tempfile.TemporaryDirectory(prefix="cookstate-lab-page-") as tmp:
        folder = Path(tmp)
        _run_rate(Model(model, precision="int8", threads=1), video, folder / "real", store=True)
        five = _five_minute_run(folder / "real", folder)
        copies = []
        for i in range(runs):
            copy = folder / "corpus" / f"recording-{i:02d}"
            shutil.copytree(five, copy)
            copies.append(copy)
        process, url = _serve(copies, model, folder / "out")
        try:
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                started = time.perf_counter()
                page.goto(url)
                page.wait_for_selector("body[data-ready=true]", timeout=120_000)
                loaded = time.perf_counter() - started
                curves = 2 * runs
                sentences = [(f"Water boiling hard, try {i}", f"Water lying still, try {i}") for i in range(rounds)]
                new = [_add(page, p, n, curves) for p, n in sentences]  # text tower each time
                embedded = [_add(page, n, p, curves) for p, n in sentences]  # swapped: both sentences cached
                crossed = [(sentences[i][0], sentences[(i + 1) % rounds][1]) for i in range(rounds)]
                beside = [_add(page, p, n, curves, hide=False) for p, n in crossed]  # each beside the earlier
                browser.close()
        finally:
            process.terminate()
            process.wait(timeout=20)
    return {
        "runs": runs,
        "samples_per_run": FIVE_MINUTES,
        "regions": 2,
        "model": str(model),
        "page_load_s": round(loaded, 3),
        "new_pair": new,
        "embedded_pair": embedded,
        "median_new_pair_s": statistics.median(r["click_to_curves_s"] for r in new),
        "median_embedded_pair_s": statistics.median(r["click_to_curves_s"] for r in embedded),
        "max_embedded_pair_s": max(r["click_to_curves_s"] for r in embedded),
        "embedded_pair_beside_earlier": beside,
    }


def main(argv: list[str] | None = None) -> int:
    from .assets import cache_dir, ensure_model, ensure_video
    from .environment import machine_info

    parser = argparse.ArgumentParser(prog="python -m benchmarks.lab_page", description=__doc__)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--model", type=Path, help="default: the benchmark's random-weight ViT-B-32 (exported once)")
    args = parser.parse_args(argv)
    model = args.model or ensure_model(cache_dir())[0]
    video = ensure_video(30, cache_dir())
    load_before = os.getloadavg()
    result = measure(model, video, args.runs, args.rounds)
    result["load_average_1min"] = {"before": round(load_before[0], 2), "after": round(os.getloadavg()[0], 2)}
    result["machine"] = machine_info()
    result["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
