"""What the benchmarks need on disk, made once and cached between runs.

- The random-weight ViT-B-32 model folder (fp32 + int8 image encoders, prompts), exported in a
  subprocess so the benchmark process itself stays torch-free until the torch reference runs.
  It is reused when its manifest.json loads and every file matches its sha256.
- A real 640x480 MJPG video of the drawn pot at 10 fps (so every decoded frame is a sampled frame).

The cache is $COOKSTATE_BENCH_CACHE, else $XDG_CACHE_HOME/cookstate-bench, else ~/.cache/cookstate-bench.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from .framepath import PROMPTS, REFERENCE_MODEL, TORCH_MODULES

CACHE_ENV = "COOKSTATE_BENCH_CACHE"
EXPORT_SEED = 0  # torch.manual_seed before the export; the torch reference uses the same seed
MODEL_DIRNAME = f"{REFERENCE_MODEL.lower()}-random-seed{EXPORT_SEED}"


def cache_dir() -> Path:
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "cookstate-bench"


def model_folder_problem(folder: Path) -> str | None:
    """None when `folder` is a usable cached export; otherwise why it is not."""
    from cookstate.runtime.base.errors import CookstateError
    from cookstate.runtime.towers.manifest import read_manifest, verify_files

    if not (folder / "manifest.json").is_file():
        return "no manifest.json"
    try:
        manifest = read_manifest(folder)
        if manifest.get("model") != REFERENCE_MODEL:
            return f"model is {manifest.get('model')!r}, not {REFERENCE_MODEL}"
        if manifest.get("weights", {}).get("source") != "random":
            return "weights are not the benchmark's random weights"
        missing = [p for p in ("fp32", "int8") if p not in manifest.get("image_encoder", {})]
        if missing:
            return f"no {'/'.join(missing)} image encoder"
        from cookstate.export.quantize import INT8_RECIPE

        if manifest["image_encoder"]["int8"].get("recipe") != INT8_RECIPE:
            return "its int8 encoder was made by an older recipe"
        from cookstate.export.quantize import TEXT_INT8_RECIPE

        if (manifest.get("text_encoder") or {}).get("int8", {}).get("recipe", TEXT_INT8_RECIPE) != TEXT_INT8_RECIPE:
            return "its int8 text encoder was made by an older recipe"
        if "int8" not in (manifest.get("text_encoder") or {}):
            return "no int8 text encoder (exported before the text tower had one)"
        changes = {name.split(":")[0] for name in PROMPTS}
        if not changes <= set(manifest.get("prompt_sets", {})):
            return "prompt sets missing"
        verify_files(folder, manifest)
    except (CookstateError, KeyError, TypeError, ValueError) as exc:
        return str(exc)
    return None


def ensure_model(
    cache: Path | None = None, log=lambda m: print(m, file=sys.stderr, flush=True), python: str | None = None
) -> tuple[Path, dict]:
    """The cached model folder, exported (about 30 s plus hashing) when missing or broken, by `python` (default
    this interpreter; one with torch, where this one has none)."""
    cache = cache or cache_dir()
    folder = cache / MODEL_DIRNAME
    problem = model_folder_problem(folder)
    if problem is None:
        return folder, {"folder": str(folder), "reused": True}
    log(f"cookstate-bench: exporting random-weight {REFERENCE_MODEL} to {folder} ({problem}) ...")
    cache.mkdir(parents=True, exist_ok=True)
    code = (
        "import sys, torch\n"
        f"torch.manual_seed({EXPORT_SEED})\n"
        "from cookstate.export.exporter import export_model\n"
        f"export_model({REFERENCE_MODEL!r}, {str(folder)!r}, pretrained=None, quantize='int8', overwrite=True,\n"
        "             log=lambda m: print(m, file=sys.stderr, flush=True))\n"
    )
    start = time.perf_counter()
    result = subprocess.run([python or sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        raise RuntimeError(f"export failed ({result.returncode}):\n{result.stderr[-4000:]}")
    problem = model_folder_problem(folder)
    if problem is not None:
        raise RuntimeError(f"the fresh export at {folder} is not usable: {problem}")
    log(f"cookstate-bench: exported in {seconds:.1f} s")
    return folder, {"folder": str(folder), "reused": False, "export_s": round(seconds, 2)}


def ensure_video(frames: int, cache: Path | None = None) -> Path:
    """A 640x480 MJPG .avi of the drawn pot, 10 fps, exactly `frames` frames (cached by length)."""
    from cookstate.runtime.frames.drawnpot import make_sample_video

    cache = cache or cache_dir()
    path = cache / f"pot-640x480-10fps-{frames}f.avi"
    if path.is_file() and _frame_count(path) == frames:
        return path
    cache.mkdir(parents=True, exist_ok=True)
    tmp = cache / f".tmp-{os.getpid()}-{path.name}"  # keeps the .avi suffix, which picks the container
    make_sample_video(tmp, seconds=frames / 10.0, fps=10)
    os.replace(tmp, path)
    count = _frame_count(path)
    if count != frames:
        raise RuntimeError(f"{path} has {count} frames, expected {frames}")
    return path


def _frame_count(path: Path) -> int:
    import cv2

    capture = cv2.VideoCapture(str(path))
    try:
        count = 0
        while capture.grab():
            count += 1
        return count
    finally:
        capture.release()


def torch_free_check() -> list[str]:
    """torch-family modules this process has imported so far."""
    return sorted(m for m in TORCH_MODULES if m in sys.modules)
