"""Shared fixtures: models exported once per test session from checkpoint files the tests write.

No pretrained CLIP weights can be had here, so weights are random (architecture-faithful ViT-B-32, and
a tiny config); they prove machinery and numerics, never recognition.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

# The ROS 2 node's tests need rclpy from the wheels, which cannot share a venv with Debian's ROS 1 (one import
# name, two generations): test.sh runs them in .venv-ros2 (`pytest tests/ros2` there), never in this suite.
collect_ignore = ["ros2"]

TINY_CONFIG = {
    "embed_dim": 64,
    "vision_cfg": {"image_size": 64, "layers": 2, "width": 64, "head_width": 32, "patch_size": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2},
}

pytest.register_assert_rewrite("labpage")  # the lab tests' fixtures (pytest_plugins there): asserts explained

# Blocks torch and open_clip (and Ray, the cluster extra) the way a robot PC without them behaves: importing them raises.
BLOCK_TORCH = """
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'open_clip', 'torchvision', 'matplotlib', 'ray'):
            raise ImportError(f'{name} is not installed on this robot PC (blocked by the test)')
        return None
sys.meta_path.insert(0, _Block())
"""


def run_torch_free(code: str, cwd: Path | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    """Runs Python code in a fresh process in which `import torch` / `import open_clip` raise."""
    script = BLOCK_TORCH + "\n" + code
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=cwd, timeout=timeout)


def cli(*args: str, torch_free: bool = False, timeout: int = 600) -> subprocess.CompletedProcess:
    """Runs `cookstate ARGS` in a fresh process (optionally one where torch cannot be imported)."""
    code = f"import sys\nfrom cookstate.cli import main\nsys.exit(main({list(map(str, args))!r}))"
    if torch_free:
        return run_torch_free(code, timeout=timeout)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout)


def cli_in_process(*args: str) -> subprocess.CompletedProcess:
    """`cookstate ARGS` as main() in this process, its stdout and stderr captured, its exit status returned as
    a process's would be (argparse's usage errors included). For what a command does and says, where a fresh
    process adds only its start-up (seconds for `export`, which imports torch). An exception main() lets out
    fails the test, as its traceback would. Signals, start-up and torch-free processes keep `cli`."""
    import contextlib
    import io

    from cookstate.cli import main
    from cookstate.runtime.frames.decode import max_pixels, set_max_pixels

    stdout, stderr = io.StringIO(), io.StringIO()
    limit = max_pixels()  # --max-pixels sets it for the process: it must not outlive this command
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            code = main(list(map(str, args)))
        except SystemExit as exc:  # argparse: --help 0, a usage error 2
            code = exc.code if isinstance(exc.code, int) else 1
        finally:
            set_max_pixels(limit)
    return subprocess.CompletedProcess(["cookstate", *map(str, args)], code, stdout.getvalue(), stderr.getvalue())


@pytest.fixture(scope="session", autouse=True)
def private_sentence_cache(tmp_path_factory):
    """The persistent sentence cache (runtime/towers/sentencecache.py) in a folder of this session, for every test and
    every process a test starts: no test reads or writes the user's ~/.cache."""
    folder = tmp_path_factory.mktemp("sentence-cache")
    patch = pytest.MonkeyPatch()
    patch.setenv("COOKSTATE_CACHE_DIR", str(folder))
    yield folder
    patch.undo()


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch) -> Path:
    """An empty cache folder (usercache.py: the sentence cache and the int8 verdicts) for one test, here and in
    the processes it starts: for a test that counts what the text tower embeds or which int8 check ran."""
    folder = tmp_path / "sentence-cache"
    monkeypatch.setenv("COOKSTATE_CACHE_DIR", str(folder))
    return folder


def record_file(folder: Path, name: str, data: bytes | None = None) -> None:
    """Replace a model file (or keep it as changed) and record its new sha256, as an export that made it would."""
    from cookstate.runtime.base.files import sha256_file
    from cookstate.runtime.towers.manifest import read_manifest, write_manifest

    if data is not None:
        (folder / name).write_bytes(data)
    manifest = read_manifest(folder)
    manifest["files"][name] = sha256_file(folder / name)
    write_manifest(folder, manifest)


@pytest.fixture(scope="session")
def photos(tmp_path_factory) -> list[Path]:
    """Real photographs shipped with scikit-image, saved losslessly as PNG."""
    from skimage import data

    folder = tmp_path_factory.mktemp("photos")
    paths = []
    for name in ("astronaut", "coffee", "chelsea", "rocket"):
        rgb = getattr(data, name)()
        path = folder / f"{name}.png"
        cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        paths.append(path)
    return paths


def _write_checkpoint(model_name: str, path: Path, seed: int, logit_scale: float | None = None) -> Path:
    """Random weights as a checkpoint file; `logit_scale` (e.g. 100) makes them look trained to the exporter."""
    import open_clip
    import torch

    torch.manual_seed(seed)
    model = open_clip.create_model(model_name, pretrained=None)
    if logit_scale is not None:
        with torch.no_grad():
            model.logit_scale.fill_(float(np.log(logit_scale)))
    if path.suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path))
    else:
        torch.save(model.state_dict(), path)
    return path


@pytest.fixture(scope="session")
def tiny_config(tmp_path_factory) -> Path:
    import open_clip

    path = tmp_path_factory.mktemp("configs") / "cookstate-tiny.json"
    path.write_text(json.dumps(TINY_CONFIG))
    open_clip.add_model_config(path)
    return path


@pytest.fixture(scope="session")
def vitb32_checkpoint(tmp_path_factory) -> Path:
    return _write_checkpoint("ViT-B-32", tmp_path_factory.mktemp("ckpt") / "vitb32-random.pt", seed=1)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory, tiny_config) -> Path:
    # logit scale 100, as trained CLIPs have: the exporter takes these weights as real (semantic)
    return _write_checkpoint(
        "cookstate-tiny", tmp_path_factory.mktemp("ckpt") / "tiny.safetensors", seed=2, logit_scale=100.0
    )


@pytest.fixture(scope="session")
def vitb32_folder(tmp_path_factory, vitb32_checkpoint, photos) -> Path:
    """ViT-B-32 (random weights from a checkpoint file) exported through the CLI, with int8 and text tower,
    checked against torch on real photographs as well as the exporter's own synthetic images."""
    out = tmp_path_factory.mktemp("models") / "vitb32"
    checks = [arg for photo in photos for arg in ("--check-image", photo)]
    result = cli(
        "export", "--model", "ViT-B-32", "--checkpoint", vitb32_checkpoint, "--out", out, "--quantize", "int8", *checks
    )
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(scope="session")
def tiny_folder(tmp_path_factory, tiny_config, tiny_checkpoint) -> Path:
    """The tiny model, int8 too, exported in this process (vitb32_folder proves the command)."""
    out = tmp_path_factory.mktemp("models") / "tiny"
    result = cli_in_process(
        "export", "--model-config", tiny_config, "--checkpoint", tiny_checkpoint, "--out", out, "--quantize", "int8"
    )
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(scope="session")
def untrained_tiny_folder(tmp_path_factory, tiny_config) -> Path:
    """The tiny model with untrained weights (CLIP's initial logit scale), int8 too: its p_pos sit mid-range,
    not within 1e-5 of 1 as the trained-looking tiny model's do, so comparing scores bit for bit sees every bit
    of a difference, as ViT-B-32's random weights do, at a fraction of their encode. Exported in this process:
    the fixtures above prove the command."""
    folder = tmp_path_factory.mktemp("untrained")
    checkpoint = _write_checkpoint("cookstate-tiny", folder / "untrained.safetensors", seed=5)
    out = folder / "model"
    result = cli_in_process(
        "export", "--model-config", tiny_config, "--checkpoint", checkpoint, "--out", out, "--quantize", "int8"
    )
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture
def copy_folder(tmp_path):
    """A private copy of a model folder that a test may damage."""
    import shutil

    def make(folder: Path) -> Path:
        target = tmp_path / folder.name
        shutil.copytree(folder, target)
        return target

    return make


def make_video(
    path: Path,
    seconds: float = 3.0,
    fps: float = 30.0,
    size=(320, 240),
    fourcc: str = "MJPG",
    seed: int = 0,
    noise_fields: int | None = None,
) -> Path:
    """A real encoded video (OpenCV writer) whose brightness ramps, so scores change over time.

    `noise_fields`: the sensor noise repeats after that many frames (the brightness still ramps over the whole
    video, and every frame is as costly to decode). Drawing the noise is most of the cost of making a video,
    so a long one whose length is the point (a run still busy when a test acts) is made several times faster;
    its first `noise_fields` frames are those of the video without it."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
    assert writer.isOpened()
    rng = np.random.default_rng(seed)
    frames = int(round(seconds * fps))
    fields: list[np.ndarray] = []
    for index in range(frames):
        level = int(40 + 180 * index / max(1, frames - 1))
        frame = np.full((size[1], size[0], 3), level, np.uint8)
        cv2.circle(frame, (size[0] // 2, size[1] // 2), size[1] // 3, (30, 60, 200 - level // 2), -1)
        if noise_fields is None or len(fields) < noise_fields:
            # whole numbers: uint8(clip(v + n)) == clip(v + floor(n)) for a whole v, in a quarter of the time
            noise = np.floor(rng.normal(0, 4, frame.shape)).astype(np.int16)
            if noise_fields is not None:
                fields.append(noise)
        else:
            noise = fields[index % noise_fields]
        frame = np.clip(frame.astype(np.int16) + noise, 0, 255).astype(np.uint8)
        writer.write(frame)
    writer.release()
    return path
