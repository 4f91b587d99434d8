"""The towers as ONNX (opset 17, a dynamic batch axis), each checked against torch before it is kept."""

from __future__ import annotations

import itertools
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.frames.sources import read_image
from cookstate.runtime.towers.ortsession import make_session
from cookstate.runtime.towers.preprocess import Region

from .openclipmodel import import_torch, reparameterized, tower_family

OPSET = 17
PARITY_TOLERANCE = 1e-4  # max |ONNX - torch| of an L2-normalised embedding
IMAGE_FP32 = "image_encoder.onnx"
IMAGE_INT8 = "image_encoder.int8.onnx"
TEXT_FP32 = "text_encoder.onnx"
TEXT_INT8 = "text_encoder.int8.onnx"


def synthetic_check_images(count: int = 4, seed: int = 0) -> list[np.ndarray]:
    """Deterministic photo-like BGR frames (gradients, discs, texture) for the ONNX-vs-torch check."""
    rng = np.random.default_rng(seed)
    frames = []
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    for _ in range(count):
        base = np.stack(
            [xx / 640 * rng.uniform(80, 255), yy / 480 * rng.uniform(80, 255), np.full_like(xx, rng.uniform(0, 255))],
            axis=-1,
        )
        for _disc in range(6):
            cx, cy, radius = rng.uniform(0, 640), rng.uniform(0, 480), rng.uniform(20, 160)
            mask = (xx - cx) ** 2 + (yy - cy) ** 2 < radius**2
            base[mask] = rng.uniform(0, 255, size=3)
        base += rng.normal(0, 12, size=base.shape)
        frames.append(np.clip(base, 0, 255).astype(np.uint8))
    return frames


def normalized_towers(model):
    """torch modules whose outputs are the L2-normalised embeddings the runtime uses: (image, text)."""
    torch, _ = import_torch()
    module_base: Any = torch.nn.Module  # torch is a local here (imported late), so mypy cannot see its classes

    class NormalizedTower(module_base):
        def __init__(self, encode):
            super().__init__()
            self.model = model  # registered, so export sees the weights
            self.encode = encode

        def forward(self, x):
            return torch.nn.functional.normalize(self.encode(x), dim=-1)

    return NormalizedTower(model.encode_image).eval(), NormalizedTower(model.encode_text).eval()


def export_onnx(module, example, path: Path, input_name: str) -> None:
    torch, _ = import_torch()
    # The legacy exporter writes one self-contained file; it needs the MHA fast path off.
    torch.backends.mha.set_fastpath_enabled(False)
    # The legacy exporter warns about its own deprecation and internals; the parity check is what counts.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            (example,),
            str(path),
            dynamo=False,
            opset_version=OPSET,
            do_constant_folding=True,
            input_names=[input_name],
            output_names=["embedding"],
            dynamic_axes={input_name: {0: "batch"}, "embedding": {0: "batch"}},
        )


def export_tower(module, example: np.ndarray, path: Path, input_name: str, what: str) -> None:
    """_export_onnx, with a failure of the exporter as one error naming the tower instead of a traceback."""
    torch, _ = import_torch()
    try:
        export_onnx(module, torch.from_numpy(example), path, input_name)
    except Exception as exc:  # torch.onnx raises many types for an operator or control flow it cannot write
        raise CookstateError(
            f"{what} cannot be exported to ONNX (opset {OPSET}): {type(exc).__name__}: "
            f"{str(exc).splitlines()[0][:300] if str(exc) else ''}. Families exported and checked here: ViT, "
            "ModifiedResNet (RN50), ConvNeXt, FastViT/MobileCLIP; pick one of those with --model"
        ) from None


def check_parity(what: str, path: Path, torch_fn, inputs: np.ndarray) -> float:
    """Fails loudly unless ONNX matches torch on every input, fed in batches of 1, 2 and 3
    (an export can silently fix the batch axis at the example's size)."""
    torch, _ = import_torch()
    session = make_session(path, threads=2)
    name = session.get_inputs()[0].name
    worst, start, sizes = 0.0, 0, itertools.cycle((1, 2, 3))
    while start < len(inputs):
        chunk = np.ascontiguousarray(inputs[start : start + next(sizes)])
        start += len(chunk)
        with torch.no_grad():
            expected = torch_fn(torch.from_numpy(chunk)).numpy()
        got = session.run(None, {name: chunk})[0]
        if got.shape != expected.shape:
            raise CookstateError(f"{what}: ONNX gives shape {got.shape} at batch {len(chunk)}, torch {expected.shape}")
        worst = max(worst, float(np.max(np.abs(got - expected))))
    if worst > PARITY_TOLERANCE:
        raise CookstateError(
            f"{what}: ONNX differs from torch by {worst:.2e} (max abs) > {PARITY_TOLERANCE:g}; export refused"
        )
    return worst


def text_tower_facts(model, tokenizer) -> dict | None:
    """What the runtime's tokenizer must match; None where the model does not use CLIP's BPE."""
    from open_clip.tokenizer import SimpleTokenizer

    from cookstate.runtime.towers.tokenizer import vocab_sha256

    if type(tokenizer) is not SimpleTokenizer or getattr(tokenizer, "reduction_fn", None) is not None:
        return None
    if tokenizer.clean_fn.__name__ != "_clean_lower" or len(tokenizer.encoder) != 49408:
        return None
    text = getattr(model, "text", model)  # CustomTextCLIP (MobileCLIP, ...) keeps its text tower apart
    return {
        "file": TEXT_FP32,
        "input": "tokens",
        "context_length": int(tokenizer.context_length),
        "tokenizer": "clip-bpe",
        "vocab_sha256": vocab_sha256(),
        "sot_token_id": int(tokenizer.sot_token_id),
        "eot_token_id": int(tokenizer.eot_token_id),
        "pad_token_id": 0,
        "clean": "lower",
        "pooling": getattr(text, "text_pool_type", getattr(text, "pool_type", "argmax")),
        "attention_mask": "causal" if getattr(text, "attn_mask", None) is not None else "none",
    }


def count_ops(path: Path, op_type: str) -> int:
    import onnx

    return sum(1 for node in onnx.load(str(path), load_external_data=False).graph.node if node.op_type == op_type)


def export_image_tower(
    work: Path, model, model_name: str, image_tower, preprocessor, check_images: Sequence[str | Path], log
) -> tuple[dict, list[np.ndarray], str]:
    """work/IMAGE_FP32 from the tower in its inference form (re-parameterised), checked against the torch model as
    trained on the check images: `check_images` (photographs), then synthetic ones, through the runtime's
    preprocessing. Returns (its manifest entry, the check frames, the tower's family)."""
    inference_model, fused = reparameterized(model)
    export_module = normalized_towers(inference_model)[0] if fused else image_tower
    frames = [read_image(path) for path in check_images] + synthetic_check_images()
    regions = [Region(f"r{i}", 0, 0, frame.shape[1], frame.shape[0]) for i, frame in enumerate(frames)]
    inputs = np.concatenate([preprocessor(frame, [region]).copy() for frame, region in zip(frames, regions)])

    family = tower_family(model)
    if fused:
        log(f"re-parameterised {fused} blocks of the {model_name} image tower ({family}) for inference")
    log(f"exporting the {model_name} image tower to ONNX (opset {OPSET}) ...")
    export_tower(export_module, inputs[:2], work / IMAGE_FP32, "image", f"the {model_name} image tower ({family})")
    # against the torch model as trained (not re-parameterised): the fusion is checked, not trusted
    image_diff = check_parity("image encoder", work / IMAGE_FP32, image_tower, inputs)
    log(f"  ONNX vs torch image embeddings: max abs diff {image_diff:.2e}")
    entry = {
        "file": IMAGE_FP32,
        "input": "image",
        "family": family,
        "reparameterized_blocks": fused,  # parity below is against the un-re-parameterised model
        "max_abs_diff_vs_torch": image_diff,
        "checked_on": [Path(p).name for p in check_images] + [f"{len(frames) - len(check_images)} synthetic"],
    }
    return entry, frames, family


def export_text_tower(work: Path, text_tower, tokens: np.ndarray, model_name: str, text_facts: dict, log) -> None:
    """work/TEXT_FP32, checked against torch on the prompt sentences' tokens; its difference goes in `text_facts`."""
    log("exporting the text tower to ONNX ...")
    export_tower(text_tower, tokens[:2], work / TEXT_FP32, "tokens", f"the {model_name} text tower")
    text_facts["max_abs_diff_vs_torch"] = check_parity("text encoder", work / TEXT_FP32, text_tower, tokens)
    log(f"  ONNX vs torch text embeddings: max abs diff {text_facts['max_abs_diff_vs_torch']:.2e}")
