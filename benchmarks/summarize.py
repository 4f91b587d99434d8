"""Turn a pytest-benchmark JSON of `pytest benchmarks` into the cookstate summary (JSON + markdown).

    python -m benchmarks.summarize RAW.json [--out SUMMARY.json]

Prints the markdown table; exits 1 when the CI gate (int8, two regions, 2 threads >= 10 frames/s)
fails, 0 otherwise. Weights are random: speed is real, recognition is not measured.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

WEIGHTS = "random (speed only; recognition not measured)"
REFERENCE = "torch-fp32-2t"
GATE = {"config": "runtime-int8-2t", "min_fps": 10.0}
ORDER = ["runtime-int8-2t", "runtime-int8-1t", "runtime-fp32-2t", "runtime-fp32-1t", REFERENCE]
LABELS = {
    "runtime-int8-2t": "cookstate runtime, int8, 2 threads",
    "runtime-int8-1t": "cookstate runtime, int8, 1 thread",
    "runtime-fp32-2t": "cookstate runtime, fp32, 2 threads",
    "runtime-fp32-1t": "cookstate runtime, fp32, 1 thread",
    REFERENCE: "torch + open_clip reference, fp32, 2 threads",
}


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    position = (len(ordered) - 1) * q / 100.0
    low = int(position)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (position - low)


def _round(value, digits=3):
    return None if value is None else round(float(value), digits)


def _label(name: str, encoder: dict | None) -> str:
    """The configuration's label, saying so where int8 was asked for and the fp32 graph ran."""
    label = LABELS.get(name, name)
    if encoder and encoder.get("precision") != encoder.get("requested"):
        label += f" (ran {encoder['precision']}: {encoder['reason']})"
    return label


def summarize(raw: dict) -> dict:
    extra = raw.get("cookstate", {})
    results = extra.get("results", {})
    configs: dict[str, dict] = {}
    for bench in raw.get("benchmarks", []):
        info = bench.get("extra_info", {})
        name = info.get("config")
        if not name:
            continue
        row = configs.setdefault(
            name,
            {
                "label": _label(name, info.get("encoder")),
                "engine": info.get("engine"),
                "precision": info.get("precision"),
                "encoder": info.get("encoder"),
                "threads": info.get("threads"),
                "regions": 2,
            },
        )
        if info.get("kind") == "frame_path":
            stats = bench["stats"]
            data_ms = [v * 1e3 for v in stats.get("data") or []]
            median = stats["median"] * 1e3
            row.update(
                frames=stats["rounds"],
                median_ms=_round(median),
                p90_ms=_round(_percentile(data_ms, 90) if data_ms else info.get("p90_ms")),
                mean_ms=_round(stats["mean"] * 1e3),
                min_ms=_round(stats["min"] * 1e3),
                max_ms=_round(stats["max"] * 1e3),
                fps=_round(1e3 / median, 2),
                torch_in_process=info.get("torch_in_process"),
                others_busy_pct=info.get("others_busy_pct"),
                self_cpu_per_wall=info.get("self_cpu_per_wall"),
            )
        elif info.get("kind") == "cold_start":
            runs = info.get("runs", [])
            row.update(
                cold_start_s=_round(info["cold_start_s"]),
                cold_start_runs=len(runs),
                cold_start_parts_s={
                    k: _round(_median([r[k] for r in runs]))
                    for k in ("interpreter_s", "imports_s", "load_s", "first_frame_s")
                }
                if runs
                else None,
                peak_rss_mb=_round(info["peak_rss_mb"], 1),
                torch_free=info.get("torch_free") if info.get("engine") == "runtime" else None,
            )
    reference = configs.get(REFERENCE, {}).get("median_ms")
    for row in configs.values():
        if reference and row.get("median_ms"):
            row["speedup_vs_torch"] = _round(reference / row["median_ms"], 2)
    ordered = {name: configs[name] for name in ORDER if name in configs}
    ordered.update({name: row for name, row in configs.items() if name not in ordered})

    accuracy = results.get("int8_vs_fp32")
    summary = {
        "weights": WEIGHTS,
        "date": extra.get("finished") or raw.get("datetime"),
        "machine": extra.get("machine", {}),
        "versions": extra.get("versions", {}),
        "settings": {
            **extra.get("settings", {}),
            "video": extra.get("video"),
            "model": extra.get("model"),
            "regions": {"entire": [80, 60, 480, 360], "contents": [150, 130, 340, 220]},
            "prompts": ["vaporization:b", "melting:b", "denaturation:b", "maillard:b"],
            "sma_window": 10,
        },
        "noise": {
            "loadavg_start": extra.get("loadavg_start"),
            "loadavg_end": extra.get("loadavg_end"),
            "wall_s": extra.get("wall_s"),
        },
        "configurations": ordered,
        "int8_vs_fp32": accuracy,
        "breakdown_ms": results.get("breakdown_ms", {}),
        "reference_check": results.get("reference_check"),
        "paired_speedup": results.get("paired_speedup"),
        "guest": results.get("guest"),  # benchmarks/guest.py: CPU per sample and loaded throughput at 10 Hz
        "lab": results.get("lab"),  # benchmarks/lab.py: stored embeddings, rescoring and new sentences
        "scaleout": results.get("scaleout"),  # benchmarks/scaleout.py: workers and Ray over 8 recordings
        "ensemble": results.get("ensemble"),  # benchmarks/ensemble.py: cookstate tune, an ensemble per sample
    }
    summary["targets"] = targets(summary)
    gate_row = ordered.get(GATE["config"], {})
    fps = gate_row.get("fps")
    minimum = float(summary["settings"].get("gate_fps") or GATE["min_fps"])
    summary["gate"] = {
        "rule": f"runtime int8, two regions, 2 threads >= {minimum:g} frames/s (fails the run)",
        "min_fps": minimum,
        "fps": fps,
        "passed": None if fps is None else fps >= minimum,
    }
    return summary


def _median(values):
    values = sorted(values)
    if not values:
        return None
    mid = len(values) // 2
    return values[mid] if len(values) % 2 else (values[mid - 1] + values[mid]) / 2


def targets(summary: dict) -> list[dict]:
    configs = summary["configurations"]
    accuracy = summary.get("int8_vs_fp32") or {}

    def get(name, key):
        return configs.get(name, {}).get(key)

    def row(target, value, text, ok):
        return {
            "target": target,
            "measured": text if value is not None else "not measured",
            "met": None if value is None else bool(ok),
        }

    fps = get("runtime-int8-2t", "fps")
    out = [
        row(
            "int8, 2 regions, 2 threads >= 30 fps end to end (median <= 33 ms)",
            fps,
            f"{fps} fps, median {get('runtime-int8-2t', 'median_ms')} ms",
            fps is not None and fps >= 30,
        ),
    ]
    speedup = get("runtime-int8-2t", "speedup_vs_torch")
    paired = summary.get("paired_speedup") or {}
    paired_text = f"; paired A/B cross-check {paired['speedup_of_medians']}x" if paired else ""
    out.append(
        row(
            "int8, 2 regions, 2 threads >= 3.5x the torch reference",
            speedup,
            f"{speedup}x (torch {get(REFERENCE, 'median_ms')} ms{paired_text})",
            speedup is not None and speedup >= 3.5,
        )
    )
    fps1 = get("runtime-int8-1t", "fps")
    out.append(row("int8, 2 regions, 1 thread >= 10 fps", fps1, f"{fps1} fps", fps1 is not None and fps1 >= 10))
    fps32 = get("runtime-fp32-2t", "fps")
    out.append(row("fp32, 2 regions, 2 threads >= 10 fps", fps32, f"{fps32} fps", fps32 is not None and fps32 >= 10))
    rss = get("runtime-int8-2t", "peak_rss_mb")
    out.append(
        row("torch-free peak RSS <= 250 MB with int8 (2 threads)", rss, f"{rss} MB", rss is not None and rss <= 250)
    )
    cold = get("runtime-int8-2t", "cold_start_s")
    cold32 = get("runtime-fp32-2t", "cold_start_s")
    out.append(
        row(
            "cold start <= 1.5 s (torch-free, int8, 2 threads)",
            cold,
            f"{cold} s (fp32: {cold32} s)",
            cold is not None and cold <= 1.5,
        )
    )
    cosine = accuracy.get("min_cosine")
    out.append(
        row(
            "int8 vs fp32: embedding cosine >= 0.999 (min over 4 photos)",
            cosine,
            f"{cosine:.5f}" if cosine is not None else "",
            cosine is not None and cosine >= 0.999,
        )
    )
    delta = accuracy.get("max_abs_delta_p_pos")
    out.append(
        row(
            "int8 vs fp32: |delta p_pos| <= 0.01 (max over 4 photos x 4 prompts)",
            delta,
            f"{delta:.5f}" if delta is not None else "",
            delta is not None and delta <= 0.01,
        )
    )
    scale = summary.get("scaleout") or {}
    two, ray = scale.get("speedup_workers_2"), scale.get("speedup_ray_2")
    overhead = ((scale.get("ray 2 slots") or {}).get("overhead_per_recording_s") or {}).get("max")
    out.append(row("8 recordings: --workers 2 >= 1.7x the samples/s of --workers 1", two, f"{two}x",
                   two is not None and two >= 1.7))  # fmt: skip
    out.append(row("8 recordings: Ray, 2 slots on this machine >= 1.6x --workers 1", ray, f"{ray}x",
                   ray is not None and ray >= 1.6))  # fmt: skip
    out.append(row("8 recordings: Ray overhead per recording <= 1 s (max)", overhead, f"{overhead} s",
                   overhead is not None and overhead <= 1.0))  # fmt: skip
    return out


def _cell(value, digits=None):
    if value is None:
        return "–"
    if digits is not None:
        return f"{value:.{digits}f}"
    return str(value)


def markdown(summary: dict) -> str:
    machine, versions, settings = summary["machine"], summary["versions"], summary["settings"]
    noise = summary.get("noise", {})
    lines = [
        "## cookstate frame-path benchmark",
        "",
        f"**Weights: {summary['weights']}.** ViT-B-32 exported with pretrained=None; the torch reference "
        "builds the same random weights (same seed).",
        "",
        f"- date: {summary.get('date')}; machine: {machine.get('cpu')}, {machine.get('cores')} cores "
        f"({machine.get('cores_usable')} usable), {machine.get('memory_gb')} GB, {machine.get('platform')}",
        "- versions: " + ", ".join(f"{k} {v}" for k, v in versions.items() if v),
        f"- per frame: decode 640x480 MJPG -> 2 crops (entire pot, contents) -> preprocess -> one batched encode "
        f"-> 4 state changes -> 8 SMA recognisers (window 10); {settings.get('frames')} timed frames per "
        f"configuration after {settings.get('warmup')} warm-up; cold start/RSS: median/max of "
        f"{settings.get('cold_runs')} fresh process(es), RSS after {settings.get('rss_frames')} frames",
        f"- load average at start {_fmt_load(noise.get('loadavg_start'))}, "
        f"at end {_fmt_load(noise.get('loadavg_end'))} on {machine.get('cores')} cores (a shared machine makes "
        f"timings noisy: compare ratios within one run); the run took {noise.get('wall_s')} s",
        "",
        "| configuration | median ms/frame | p90 ms | frames/s | × torch | peak RSS MB | cold start s | other load % |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    notes = [
        "",
        "× torch: speed-up over the torch reference in this run (its median / this median). Peak RSS: "
        "VmHWM (MiB) of a fresh process after its RSS frames (= its ru_maxrss when started from a shell). "
        "Cold start: process spawn to first score, median. Other load: share of the machine's CPU time "
        "(all cores) that other processes used while this configuration was timed.",
    ]
    for name, row in summary["configurations"].items():
        lines.append(
            f"| {row.get('label', name)} | {_cell(row.get('median_ms'), 1)} | {_cell(row.get('p90_ms'), 1)} | "
            f"{_cell(row.get('fps'), 1)} | {_cell(row.get('speedup_vs_torch'), 2)} | "
            f"{_cell(row.get('peak_rss_mb'), 0)} | {_cell(row.get('cold_start_s'), 2)} | "
            f"{_cell(row.get('others_busy_pct'), 0)} |"
        )
    lines += notes
    free = [row.get("torch_free") for row in summary["configurations"].values() if row.get("engine") == "runtime"]
    if free:
        verdict = "yes" if all(free) else "**NO**" if any(f is False for f in free) else "not measured"
        lines += [
            "",
            f"Torch-free: every runtime cold-start process ended without torch, torchvision or open_clip "
            f"in sys.modules (asserted in the process): {verdict}.",
        ]
    cold_parts = [
        (n, r["cold_start_parts_s"]) for n, r in summary["configurations"].items() if r.get("cold_start_parts_s")
    ]
    if cold_parts:
        lines += [
            "",
            "Cold start, median parts (s): interpreter start | imports | model load | first frame",
            "",
            "| configuration | interpreter | imports | load | first frame |",
            "|---|---:|---:|---:|---:|",
        ]
        for name, parts in cold_parts:
            lines.append(
                f"| {name} | {_cell(parts['interpreter_s'], 2)} | {_cell(parts['imports_s'], 2)} | "
                f"{_cell(parts['load_s'], 2)} | {_cell(parts['first_frame_s'], 2)} |"
            )
    breakdown = summary.get("breakdown_ms") or {}
    if breakdown:
        lines += [
            "",
            "Stage breakdown, median ms per frame (separate instrumented pass):",
            "",
            "| configuration | decode | preprocess (2 crops) | encode | score + SMA | sum |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for name, stages in breakdown.items():
            lines.append(
                f"| {name} | {_cell(stages.get('decode'), 2)} | {_cell(stages.get('preprocess'), 2)} | "
                f"{_cell(stages.get('encode'), 2)} | {_cell(stages.get('score_sma'), 2)} | "
                f"{_cell(stages.get('sum'), 1)} |"
            )
    accuracy = summary.get("int8_vs_fp32")
    if accuracy:
        lines += [
            "",
            "int8 vs fp32 on photographs (whole image as the region; random weights, so p_pos stays "
            "near 0.5 and |Δ p_pos| understates what pretrained weights would show):",
            "",
            "| image | size | embedding cosine | max abs Δ p_pos |",
            "|---|---|---:|---:|",
        ]
        for row in accuracy["images"]:
            lines.append(f"| {row['image']} | {row['size']} | {row['cosine']:.5f} | {row['max_abs_delta_p_pos']:.5f} |")
    check = summary.get("reference_check")
    if check:
        lines += [
            "",
            f"Reference check (same weights: {check['same_weights']}): max |Δ| runtime fp32 vs torch on frame 0: "
            f"image embedding {check['max_abs_image_embedding_diff']:.1e}, p_pos {check['max_abs_p_pos_diff']:.1e}.",
        ]
    paired = summary.get("paired_speedup")
    if paired:
        lines += [
            "",
            f"Paired A/B cross-check ({paired['frames']} frames, runtime int8 2 threads and torch taking "
            f"turns): {paired['runtime_int8_2t_median_ms']:.1f} ms vs {paired['torch_median_ms']:.1f} ms, "
            f"speed-up {paired['speedup_of_medians']}x (median of per-frame ratios "
            f"{paired['median_of_pair_ratios']}x).",
        ]
    if summary.get("guest"):
        from .guest import markdown as guest_markdown

        lines += ["", *guest_markdown(summary["guest"]).rstrip("\n").replace("## ", "### ", 1).split("\n")]
    if summary.get("lab"):
        from .lab import markdown as lab_markdown

        lines += ["", *lab_markdown(summary["lab"]).rstrip("\n").replace("## ", "### ", 1).split("\n")]
    if summary.get("ensemble"):
        from .ensemble import markdown as ensemble_markdown

        lines += ["", *ensemble_markdown(summary["ensemble"]).rstrip("\n").replace("## ", "### ", 1).split("\n")]
    if summary.get("scaleout"):
        from .scaleout import markdown as scaleout_markdown

        lines += ["", *scaleout_markdown(summary["scaleout"]).rstrip("\n").replace("## ", "### ", 1).split("\n")]
    lines += ["", "| target | measured | met |", "|---|---|---|"]
    for row in summary["targets"]:
        met = {True: "yes", False: "**no**", None: "–"}[row["met"]]
        lines.append(f"| {row['target']} | {row['measured']} | {met} |")
    gate = summary["gate"]
    verdict = {True: "PASSED", False: "FAILED", None: "NOT MEASURED"}[gate["passed"]]
    lines += ["", f"CI gate ({gate['rule']}): **{verdict}** ({gate['fps']} frames/s)", ""]
    return "\n".join(lines)


def _fmt_load(values):
    return "–" if not values else "/".join(f"{v:.2f}" for v in values)


def write(summary: dict, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    text = markdown(summary)
    towers = out.parent / "towers.md"  # benchmarks/towers.py's table, from its own (dated) run
    if towers.exists():
        text += "\n## Image towers (`python -m benchmarks.towers`)\n\n" + towers.read_text(encoding="utf-8")
    out.with_suffix(".md").write_text(text, encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("raw", type=Path, help="the --benchmark-json file of `pytest benchmarks`")
    parser.add_argument("--out", type=Path, help="write the summary JSON here (and the markdown next to it)")
    args = parser.parse_args(argv)
    summary = summarize(json.loads(args.raw.read_text(encoding="utf-8")))
    if args.out:
        write(summary, args.out)
    print(markdown(summary))
    return 1 if summary["gate"]["passed"] is False else 0


if __name__ == "__main__":
    sys.exit(main())
