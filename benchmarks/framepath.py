"""The frame path the benchmarks time, shared by the in-process benchmarks and the cold-start child.

One "frame" = decode one frame of a real 640x480 MJPG file -> crop two regions (entire pot, contents)
-> preprocess -> one batched image encode -> score four state changes -> update the SMA recognisers.

- `RuntimePath`: cookstate's torch-free runtime (`VideoSource` + `Watcher` with 4 changes x 2 regions
  = 8 `Recognizer`s, so one encode per region per frame).
- `ReferencePath`: the same job written the way a user would with open_clip and torch.

Run as a script it is the cold-start child: it measures process start to first score and peak RSS in
a fresh process, and reports which of torch / torchvision / open_clip it imported, as one JSON line.
Top-level imports are the standard library only, so the child pays only for what its engine needs.
Weights are random (pretrained=None): speed is real, recognition is not measured.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

PROMPTS = ("vaporization:b", "melting:b", "denaturation:b", "maillard:b")
WINDOW = 10  # the SMA window of the recognisers
THRESHOLD = 0.55  # any value will do: the benchmark times the path, it does not judge detections
RATE_HZ = 10.0  # the benchmark video is written at 10 fps, so every decoded frame is a sampled frame
REFERENCE_MODEL = "ViT-B-32"
TORCH_MODULES = ("torch", "torchvision", "open_clip")


def region_boxes() -> list[tuple[str, tuple[int, int, int, int]]]:
    """The two gaze regions of the drawn 640x480 pot: the entire pot and its contents."""
    from cookstate.runtime.frames.drawnpot import CONTENTS, POT

    return [("entire", tuple(POT)), ("contents", tuple(CONTENTS))]


def prompt_sentences() -> list[tuple[str, str]]:
    """(positive, negative) sentences of PROMPTS, from the project's prompt file (torch-free)."""
    from cookstate.runtime.towers.prompts import default_prompt_file, load_prompt_file, split_name

    sets = load_prompt_file(default_prompt_file())
    pairs = []
    for name in PROMPTS:
        change, style = split_name(name)
        pair = sets[change][style]
        pairs.append((pair.positive, pair.negative))
    return pairs


def folder_text_embeddings(folder: str | Path):
    """(2P, D) precomputed text embeddings of PROMPTS (rows pos_0, neg_0, pos_1, ...) read from a
    model folder's prompts/*.npy with numpy alone; the exporter computed them with torch."""
    import numpy as np

    folder = Path(folder)
    manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    rows = []
    for name in PROMPTS:
        change, style = name.split(":")
        entry = manifest["prompt_sets"][change]
        table = np.load(folder / entry["file"])
        index = {(s, role): i for i, (s, role, _text) in enumerate(entry["rows"])}
        rows += [table[index[(style, "positive")]], table[index[(style, "negative")]]]
    return np.stack(rows).astype(np.float32)


class RuntimePath:
    """cookstate's torch-free runtime: VideoSource -> Watcher(Model, 8 Recognizers, 2 Regions)."""

    engine = "runtime"

    def __init__(self, folder: str | Path, video: str | Path, precision: str = "int8", threads: int = 2):
        from cookstate.runtime.frames.sources import VideoSource
        from cookstate.runtime.method.recognizer import Recognizer, Watcher
        from cookstate.runtime.towers.framepath import Model
        from cookstate.runtime.towers.preprocess import Region

        self.model = Model(folder, precision=precision, threads=threads)
        self.regions = [Region(name, *box) for name, box in region_boxes()]
        recognizers = [
            Recognizer(threshold=THRESHOLD, region=region.name, prompt=prompt, window=WINDOW)
            for region in self.regions
            for prompt in PROMPTS
        ]
        self.watcher = Watcher(self.model, recognizers, self.regions)
        self.source = VideoSource(video, rate_hz=RATE_HZ)
        self._frames = iter(self.source)
        self.frames = 0
        self.events = 0

    def step(self) -> None:
        """One frame: decode, crop 2 regions, preprocess, one batched encode, score, update 8 SMAs."""
        frame = next(self._frames)
        self.events += len(self.watcher.feed(frame.t, frame.image))
        self.frames += 1

    @property
    def p_pos(self):
        """(regions, prompts) P(positive) of the last frame."""
        return self.watcher.last_scores.p_pos

    def breakdown(self, frames: int) -> dict[str, list[float]]:
        """Per-stage milliseconds over `frames` frames, replaying Watcher.feed step by step (uses the
        model's private session; only for profiling, the benchmark itself calls the public API)."""
        model, watcher = self.model, self.watcher
        names = [r.name for r in watcher.regions]
        stages = {"decode": [], "preprocess": [], "encode": [], "score_sma": []}
        clock = time.perf_counter
        for _ in range(frames):
            t0 = clock()
            frame = next(self._frames)
            t1 = clock()
            batch = model.preprocess(frame.image, watcher.regions)
            t2 = clock()
            (embeddings,) = model._session.run(None, {model._input_name: batch})
            t3 = clock()
            scores = model.score_embeddings(embeddings, watcher.prompts, names)
            for recognizer, p_pos in zip(watcher.recognizers, watcher.recognizer_inputs(scores)):
                recognizer.update(frame.t, p_pos)
            t4 = clock()
            for key, (a, b) in zip(stages, ((t0, t1), (t1, t2), (t2, t3), (t3, t4))):
                stages[key].append((b - a) * 1e3)
        return stages

    def close(self) -> None:
        self.source.close()


class ReferencePath:
    """The same frame path as a user would write it with open_clip and torch (fp32, CPU)."""

    engine = "torch"

    def __init__(self, video: str | Path | None, threads: int = 2, text_embeddings=None, seed: int = 0):
        from collections import deque

        import cv2
        import open_clip
        import torch
        from PIL import Image

        self._cv2, self._torch, self._Image = cv2, torch, Image
        torch.set_num_threads(threads)
        torch.manual_seed(seed)  # the benchmark's export uses the same seed, so the weights are the same
        model, _, preprocess = open_clip.create_model_and_transforms(REFERENCE_MODEL, pretrained=None)
        model.eval()
        self.model, self.preprocess = model, preprocess
        if text_embeddings is None:  # the user's way: embed the sentences once, before the loop
            tokenizer = open_clip.get_tokenizer(REFERENCE_MODEL)
            sentences = [s for pair in prompt_sentences() for s in pair]
            with torch.no_grad():
                text = model.encode_text(tokenizer(sentences))
                text = text / text.norm(dim=-1, keepdim=True)
        else:
            text = torch.as_tensor(text_embeddings, dtype=torch.float32)
        self.text = text  # (2P, D): pos_0, neg_0, pos_1, neg_1, ...
        self.logit_scale = float(model.logit_scale.exp().item())
        self.boxes = [(x, y, x + w, y + h) for _name, (x, y, w, h) in region_boxes()]
        self.sma = [[deque(maxlen=WINDOW) for _ in PROMPTS] for _ in self.boxes]
        self.detected = [[None for _ in PROMPTS] for _ in self.boxes]
        self.capture = None  # without a video, frames come through score() (benchmarks.guest: a live source)
        if video is not None:
            self.capture = cv2.VideoCapture(str(video))
            if not self.capture.isOpened():
                raise RuntimeError(f"OpenCV cannot open {video}")
        self.frames = 0
        self.events = 0
        self.last_p_pos = None

    def step(self) -> None:
        ok, bgr = self.capture.read()
        if not ok:
            raise StopIteration
        self.score(bgr, self.frames / RATE_HZ)

    def score(self, bgr, t: float) -> None:
        """One frame already decoded (BGR): crops, preprocess, encode, softmax, SMA."""
        cv2, torch = self._cv2, self._torch
        image = self._Image.fromarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        batch = torch.stack([self.preprocess(image.crop(box)) for box in self.boxes])
        with torch.no_grad():
            features = self.model.encode_image(batch)
            features = features / features.norm(dim=-1, keepdim=True)
            logits = self.logit_scale * features @ self.text.T  # (R, 2P)
            p_pos = logits.view(len(self.boxes), len(PROMPTS), 2).softmax(dim=-1)[..., 0]
        self.last_p_pos = p_pos.numpy()
        for r, row in enumerate(p_pos.tolist()):
            for p, value in enumerate(row):
                recent = self.sma[r][p]
                recent.append(value)
                mean = sum(recent) / len(recent)
                if self.detected[r][p] is None and mean >= THRESHOLD:
                    self.detected[r][p] = t
                    self.events += 1
        self.frames += 1

    @property
    def p_pos(self):
        return self.last_p_pos

    def encode_frame(self, bgr):
        """L2-normalised image embeddings (R, D) of one BGR frame, for the parity check."""
        torch = self._torch
        image = self._Image.fromarray(self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB))
        batch = torch.stack([self.preprocess(image.crop(box)) for box in self.boxes])
        with torch.no_grad():
            features = self.model.encode_image(batch)
            return (features / features.norm(dim=-1, keepdim=True)).numpy()

    def breakdown(self, frames: int) -> dict[str, list[float]]:
        cv2, torch = self._cv2, self._torch
        stages = {"decode": [], "preprocess": [], "encode": [], "score_sma": []}
        clock = time.perf_counter
        for _ in range(frames):
            t0 = clock()
            ok, bgr = self.capture.read()
            if not ok:
                raise StopIteration
            t1 = clock()
            image = self._Image.fromarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            batch = torch.stack([self.preprocess(image.crop(box)) for box in self.boxes])
            t2 = clock()
            with torch.no_grad():
                features = self.model.encode_image(batch)
            t3 = clock()
            with torch.no_grad():
                features = features / features.norm(dim=-1, keepdim=True)
                logits = self.logit_scale * features @ self.text.T
                p_pos = logits.view(len(self.boxes), len(PROMPTS), 2).softmax(dim=-1)[..., 0]
            for r, row in enumerate(p_pos.tolist()):
                for p, value in enumerate(row):
                    self.sma[r][p].append(value)
                    sum(self.sma[r][p]) / len(self.sma[r][p])
            t4 = clock()
            for key, (a, b) in zip(stages, ((t0, t1), (t1, t2), (t2, t3), (t3, t4))):
                stages[key].append((b - a) * 1e3)
        return stages

    def close(self) -> None:
        if self.capture is not None:
            self.capture.release()


def _vm_hwm_mb() -> float | None:
    """Peak RSS of this process's own address space (VmHWM), in MiB.

    ru_maxrss would be the natural reading, but Linux carries the parent's high-water mark over
    fork/vfork + exec into the child's ru_maxrss, so a child of the benchmark process (which holds
    torch, ~2 GB) reads ~2 GB whatever it does. VmHWM belongs to the child's fresh address space and
    equals ru_maxrss of the same program started from a small parent (a shell)."""
    try:
        with open("/proc/self/status", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _mallopt(mmap_threshold: int, trim_threshold: int | None = None) -> None:
    """glibc mallopt (M_MMAP_THRESHOLD = -3, M_TRIM_THRESHOLD = -1); a no-op where there is no glibc."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    libc.mallopt(-3, int(mmap_threshold))
    if trim_threshold is not None:
        libc.mallopt(-1, int(trim_threshold))


def _child(argv: list[str]) -> int:
    """Cold-start child: process start -> first score, then `--frames` frames in all; prints JSON."""
    import argparse
    import resource

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--engine", choices=("runtime", "torch"), required=True)
    parser.add_argument("--model", required=True, help="model folder (torch: its precomputed text embeddings)")
    parser.add_argument("--video", required=True)
    parser.add_argument("--precision", default="int8")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument(
        "--malloc-tuning",
        choices=("none", "fixed128k", "load128k"),
        default="none",
        help="profiling only (benchmarks.profile_runtime): glibc mmap threshold fixed at 128 KiB for the whole "
        "run, or only while the model loads (then 64 MiB, trim threshold 128 MiB)",
    )
    args = parser.parse_args(argv)
    if args.malloc_tuning != "none":
        _mallopt(mmap_threshold=128 << 10)

    stamps = {"main": time.time()}
    if args.engine == "runtime":
        import cookstate.runtime.frames.sources  # noqa: F401
        import cookstate.runtime.method.recognizer  # noqa: F401
        import cookstate.runtime.towers.framepath  # noqa: F401  (the imports a runtime user pays for)

        stamps["imported"] = time.time()
        path = RuntimePath(args.model, args.video, args.precision, args.threads)
        if args.malloc_tuning == "load128k":
            _mallopt(mmap_threshold=64 << 20, trim_threshold=128 << 20)
    else:
        import open_clip  # noqa: F401
        import torch  # noqa: F401

        stamps["imported"] = time.time()
        path = ReferencePath(args.video, args.threads, text_embeddings=folder_text_embeddings(args.model))
    stamps["loaded"] = time.time()
    path.step()
    stamps["first_score"] = time.time()
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(args.frames - 1):
        path.step()
    stamps["last_score"] = time.time()
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
    path.close()
    result = {
        "engine": args.engine,
        "precision": args.precision if args.engine == "runtime" else "fp32",
        "threads": args.threads,
        "frames": path.frames,
        "stamps": stamps,
        "peak_rss_mb": _vm_hwm_mb(),
        "ru_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,  # Linux: KiB
        "torch_modules_imported": sorted(m for m in TORCH_MODULES if m in sys.modules),
        "minor_faults_per_frame": faults / max(1, args.frames - 1),
        "malloc_tuning": args.malloc_tuning,
    }
    if args.engine == "runtime":
        # The proof the issue asks for: the torch-free runtime ran without importing torch.
        assert "torch" not in sys.modules, "the torch-free runtime imported torch"
        assert not result["torch_modules_imported"], result["torch_modules_imported"]
    print("COOKSTATE_BENCH " + json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1:]))
