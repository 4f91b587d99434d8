"""The tower table: what each open_clip image tower costs on this machine, fp32 and its int8 recipe.

    python -m benchmarks.towers                    # every tower in TOWERS (~10 min on 2 cores)
    python -m benchmarks.towers --models MobileCLIP2-S0 RN50 --encodes 15

Per tower: export it with random weights (`cookstate export --pretrained none --quantize int8
--no-text-encoder`, cached in the benchmark cache), then in a fresh torch-free process per precision and
thread count: load the model folder and time `Model.encode` of two regions of a 640x480 frame (crop,
preprocess, one batched ONNX run). **CPU-ms** is the process CPU time per 2-crop encode (median), the cost
a robot PC pays whatever else runs; peak RSS is that process's VmHWM. Cosine int8 vs fp32 is the minimum
over scikit-image's four photographs. Random weights: speed and memory only, never recognition; the
zero-shot ImageNet figures are the publishers' for the trained weights (source named per row).

Writes benchmarks/results/towers.json and towers.md and prints the markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

from benchmarks.assets import cache_dir

OPEN_CLIP_RESULTS = "open_clip docs/openclip_results.csv"
APPLE = "Apple's MobileCLIP README / model card"
# model -> (the tag whose published figure is quoted, ImageNet-1k zero-shot top-1 %, source); None: not verified
TOWERS = {
    "ViT-B-32": ("openai", 63.32, OPEN_CLIP_RESULTS),
    "ViT-B-16": ("openai", 68.34, OPEN_CLIP_RESULTS),
    "ViT-S-32": (None, None, "no open_clip pretrained tag"),
    "RN50": ("openai", 59.82, OPEN_CLIP_RESULTS),
    "convnext_base": ("laion400m_s13b_b51k", 66.27, OPEN_CLIP_RESULTS),
    "MobileCLIP-S1": ("datacompdr", 72.6, APPLE),
    "MobileCLIP2-S0": ("dfndr2b", None, "not verified here (MobileCLIP2 paper claims more than MobileCLIP-S0)"),
}
ONE_CORE_AT_10HZ_MS = 100.0  # CPU-ms per 2-crop encode that one core has per frame at 10 Hz

# Runs in a fresh process without torch: one precision, one thread count.
MEASURE = r"""
import json, statistics, sys, time
import cv2, numpy as np
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.preprocess import Region
folder, precision, threads, encodes, photos = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5:]
model = Model(folder, precision=precision, threads=threads)
rng = np.random.default_rng(0)
frame = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 3)
regions = [Region("pot", 80, 60, 480, 360), Region("contents", 150, 130, 340, 220)]
for _ in range(3):
    model.encode(frame, regions)
cpu, wall = [], []
for _ in range(encodes):
    c, w = time.process_time(), time.perf_counter()
    model.encode(frame, regions)
    cpu.append((time.process_time() - c) * 1000)
    wall.append((time.perf_counter() - w) * 1000)
embeddings = []
for path in photos:
    image = cv2.imread(path)
    embeddings.append(model.encode(image, [Region("full", 0, 0, image.shape[1], image.shape[0])])[0].tolist())
hwm = next(int(l.split()[1]) / 1024 for l in open("/proc/self/status") if l.startswith("VmHWM:"))
assert not {"torch", "open_clip", "torchvision"} & set(sys.modules)
print(json.dumps({"cpu_ms": statistics.median(cpu), "wall_ms": statistics.median(wall), "peak_rss_mib": hwm,
                  "embeddings": embeddings}))
"""


def export(model: str, folder: Path) -> Path:
    if (folder / "manifest.json").exists():
        return folder
    command = [
        sys.executable,
        "-m",
        "cookstate.cli",
        "export",
        "--model",
        model,
        "--pretrained",
        "none",
        "--quantize",
        "int8",
        "--no-text-encoder",
        "--out",
        str(folder),
        "--overwrite",
    ]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"export of {model} failed:\n{result.stderr}")
    return folder


def photographs(folder: Path) -> list[str]:
    import cv2
    from skimage import data

    paths = []
    for name in ("astronaut", "coffee", "chelsea", "rocket"):
        path = folder / f"{name}.png"
        if not path.exists():
            cv2.imwrite(str(path), cv2.cvtColor(getattr(data, name)(), cv2.COLOR_RGB2BGR))
        paths.append(str(path))
    return paths


def measure(folder: Path, precision: str, threads: int, encodes: int, photos: list[str]) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    result = subprocess.run(
        [sys.executable, "-c", MEASURE, str(folder), precision, str(threads), str(encodes), *photos],
        capture_output=True,
        text=True,
        env=env,
    )
    if result.returncode != 0:
        raise SystemExit(f"measuring {folder.name} {precision} {threads}t failed:\n{result.stderr}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def tower_row(model: str, encodes: int, photos: list[str]) -> dict:
    import numpy as np

    folder = export(model, cache_dir() / f"tower-{model}-random")
    manifest = json.loads((folder / "manifest.json").read_text())
    int8 = manifest["image_encoder"]["int8"]
    row = {
        "model": model,
        "family": manifest["image_encoder"]["fp32"]["family"],
        "reparameterized_blocks": manifest["image_encoder"]["fp32"]["reparameterized_blocks"],
        "int8_recipe": int8["recipe"] if int8["quantized"] else "fp32 graph",
        "int8_reason": int8.get("reason") or int8.get("why"),
        "size_mb": {
            p: round((folder / e["file"]).stat().st_size / 1e6, 1) for p, e in manifest["image_encoder"].items()
        },
    }
    runs = {}
    for precision in ("fp32", "int8"):
        for threads in (1, 2):
            runs[f"{precision}-{threads}t"] = measure(folder, precision, threads, encodes, photos)
    fp32 = np.asarray(runs["fp32-1t"]["embeddings"])
    quant = np.asarray(runs["int8-1t"]["embeddings"])
    row["cosine_int8_vs_fp32"] = round(float(np.min(np.sum(fp32 * quant, axis=1))), 5)
    for key, run in runs.items():
        row[f"cpu_ms_{key}"] = round(run["cpu_ms"], 1)
        row[f"wall_ms_{key}"] = round(run["wall_ms"], 1)
        row[f"peak_rss_mib_{key}"] = round(run["peak_rss_mib"])
    tag, top1, source = TOWERS.get(model, (None, None, "not verified here"))
    row["published"] = {"tag": tag, "imagenet_zero_shot_top1": top1, "source": source}
    best = min(row["cpu_ms_int8-1t"], row["cpu_ms_fp32-1t"])
    row["fits_10hz_two_regions_one_core"] = best <= ONE_CORE_AT_10HZ_MS
    return row


def markdown(rows: list[dict], when: str, cpu: str = "this machine", load: tuple | None = None) -> str:
    at_load = f", load average {load[0]:.1f} at the end" if load else ""
    lines = [
        f"Measured {when} on {cpu}{at_load} (`python -m benchmarks.towers`; random weights: speed and memory only), "
        "CPU-ms per 2-crop encode (median, process CPU time), 1 thread / 2 threads.",
        "",
        "| tower | family | ImageNet 0-shot (tag, source) | fp32 CPU-ms 1t / 2t | int8 recipe | int8 CPU-ms 1t / 2t "
        "| cos int8 vs fp32 | size MB fp32 / int8 | peak RSS MiB int8 1t | 10 Hz x 2 regions on 1 core |",
        "|---|---|---|---:|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        published = r["published"]
        figure = (
            f"{published['imagenet_zero_shot_top1']} % ({published['tag']}, {published['source']})"
            if published["imagenet_zero_shot_top1"] is not None
            else published["source"]
        )
        family = r["family"] + (" (re-parameterised)" if r["reparameterized_blocks"] else "")
        recipe = "dynamic, MatMul/Gemm" if r["int8_recipe"] != "fp32 graph" else "fp32 graph (int8 no gain)"
        best = min(r["cpu_ms_int8-1t"], r["cpu_ms_fp32-1t"])
        lines.append(
            f"| {r['model']} | {family} | {figure} | {r['cpu_ms_fp32-1t']} / {r['cpu_ms_fp32-2t']} | {recipe} | "
            f"{r['cpu_ms_int8-1t']} / {r['cpu_ms_int8-2t']} | {r['cosine_int8_vs_fp32']} | "
            f"{r['size_mb']['fp32']} / {r['size_mb']['int8']} | {r['peak_rss_mib_int8-1t']} | "
            f"{'yes' if r['fits_10hz_two_regions_one_core'] else 'no'} ({best:.0f} ms of 100) |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", default=list(TOWERS))
    parser.add_argument("--encodes", type=int, default=15, help="timed encodes per configuration (median)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "towers.json")
    args = parser.parse_args(argv)
    when = datetime.now(timezone.utc).isoformat(timespec="minutes")
    with tempfile.TemporaryDirectory() as scratch:
        photos = photographs(Path(scratch))
        rows = []
        for model in args.models:
            print(f"{model} ...", file=sys.stderr, flush=True)
            rows.append(tower_row(model, args.encodes, photos))
    from benchmarks.environment import machine_info

    load = os.getloadavg()
    machine = machine_info()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    record = {"measured": when, "machine": machine, "load_avg_at_end": load, "weights": "random", "rows": rows}
    args.out.write_text(json.dumps(record, indent=2))
    table = markdown(rows, when, machine["cpu"], load)
    args.out.with_suffix(".md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
