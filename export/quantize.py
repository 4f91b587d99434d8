"""The int8 encoders: each tower quantised by its recipe, kept only where it matches fp32 on this CPU (the gate),
with the check inputs and their fp32 embeddings the runtime checks it with again on its own CPU."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from cookstate.runtime.towers.cpu import this_cpu
from cookstate.runtime.towers.imageencoder import CHECK_EMBEDDINGS, CHECK_IMAGES, preprocess_check_images
from cookstate.runtime.towers.int8check import CHECK_FOLDER, MIN_INT8_COSINE, cosines_to, encode_one_by_one
from cookstate.runtime.towers.ortsession import make_session
from cookstate.runtime.towers.texttower import TEXT_CHECK_EMBEDDINGS, TEXT_CHECK_TOKENS

from .onnxexport import IMAGE_FP32, IMAGE_INT8, TEXT_FP32, TEXT_INT8, count_ops

# What the int8 encoder is; the manifest records it, so a cache made by another recipe can be told apart.
# 7-bit signed weights per output channel (reduce_range): without VNNI, onnxruntime sums pairs of u8 x s8
# products in 16 bits, and 8-bit weights saturate them (ViT-B-32 min cosine 0.93-0.95 to fp32 on an AVX2-only
# EPYC); 7 bits cannot. Measured in one run per CPU, random ViT-B-32, min cosine over check images / CPU-ms
# per 2 crops at 1 thread: AVX2-only EPYC 0.99973 / 120 (fp32 248; 8-bit weights 0.99195), AVX-512 VNNI EPYC
# 0.99973 / 71 (fp32 239; 8-bit weights 0.99985 / 69). NOTES.md has both tables.
INT8_RECIPE = "dynamic, QInt8 7-bit weights per channel (reduce_range), MatMul/Gemm, a ViT's patch embedding as MatMul"


def patch_embedding_as_matmul(model) -> bool:
    """Rewrites a ViT's patch embedding, a Conv on the image input whose stride equals its kernel, as the
    same product written as reshape/transpose + MatMul (+ Add for a bias), in place; False where the graph
    has no such Conv. Dynamic int8 then quantises it: onnxruntime's int8 convolution is 5-10x slower than
    fp32, its int8 MatMul is not (ViT-B-32, two crops, 1 thread, measured in one run: 29.2 -> 27.7 ms)."""
    from onnx import helper, numpy_helper

    graph = model.graph
    image = graph.input[0]
    dims = [d.dim_value for d in image.type.tensor_type.shape.dim[1:]]
    weights = {t.name: t for t in graph.initializer}
    for index, node in enumerate(graph.node):
        if node.op_type != "Conv" or node.input[0] != image.name or node.input[1] not in weights:
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        weight = numpy_helper.to_array(weights[node.input[1]])  # (D, C, P, P)
        if weight.ndim != 4:
            return False
        out_dim, channels, patch, patch_w = weight.shape
        if (
            len(dims) != 3
            or dims[0] != channels
            or patch != patch_w
            or list(attrs.get("kernel_shape", [patch, patch])) != [patch, patch]
            or list(attrs.get("strides", [1, 1])) != [patch, patch]
            or any(attrs.get("pads", [0, 0, 0, 0]))
            or list(attrs.get("dilations", [1, 1])) != [1, 1]
            or attrs.get("group", 1) != 1
            or any(d <= 0 or d % patch for d in dims[1:])
        ):
            return False
        rows, cols = dims[1] // patch, dims[2] // patch
        name = f"{node.name or 'conv'}/as_matmul"
        taken = {t.name for t in graph.initializer} | {o for n in graph.node for o in n.output}
        if any(t.startswith(name + "/") for t in taken):
            return False  # the names this rewrite would add are in use
        constants = {
            f"{name}/patches_shape": np.array([-1, channels, rows, patch, cols, patch], np.int64),
            f"{name}/flat_shape": np.array([-1, rows * cols, channels * patch * patch], np.int64),
            f"{name}/weight": np.ascontiguousarray(weight.reshape(out_dim, -1).T),
            f"{name}/grid_shape": np.array([-1, out_dim, rows, cols], np.int64),
        }
        product = f"{name}/product"
        nodes = [
            helper.make_node("Reshape", [image.name, f"{name}/patches_shape"], [f"{name}/patches"]),
            helper.make_node("Transpose", [f"{name}/patches"], [f"{name}/patches_t"], perm=[0, 2, 4, 1, 3, 5]),
            helper.make_node("Reshape", [f"{name}/patches_t", f"{name}/flat_shape"], [f"{name}/flat"]),
            helper.make_node("MatMul", [f"{name}/flat", f"{name}/weight"], [product]),
        ]
        if len(node.input) > 2 and node.input[2]:
            nodes.append(helper.make_node("Add", [product, node.input[2]], [f"{name}/biased"]))
            product = f"{name}/biased"
        nodes += [
            helper.make_node("Transpose", [product], [f"{name}/channels_first"], perm=[0, 2, 1]),
            helper.make_node("Reshape", [f"{name}/channels_first", f"{name}/grid_shape"], [node.output[0]]),
        ]
        del graph.node[index]
        for offset, new_node in enumerate(nodes):
            graph.node.insert(index + offset, new_node)
        graph.initializer.extend(numpy_helper.from_array(value, key) for key, value in constants.items())
        still_read = any(node.input[1] in n.input for n in graph.node) or node.input[1] in {
            v.name for v in (*graph.input, *graph.output)
        }
        if not still_read:
            graph.initializer.remove(weights[node.input[1]])
        return True
    return False


def quantize_int8(fp32_path: Path, int8_path: Path) -> bool:
    """The int8 image encoder by INT8_RECIPE; True where the patch embedding was quantised too."""
    import onnx
    from onnxruntime.quantization import QuantType

    model = onnx.load(str(fp32_path))
    patched = patch_embedding_as_matmul(model)
    source = int8_path.with_name(int8_path.name + ".in.onnx")
    onnx.save(model, str(source))
    del model
    # MatMul/Gemm only, signed weights: int8 convolutions and unsigned weights are slower on CPUs here;
    # reduce_range per channel: accurate without VNNI too (INT8_RECIPE)
    try:
        _quantize_dynamic(source, int8_path, QuantType.QInt8, reduce_range=True)
    finally:
        source.unlink(missing_ok=True)
    return patched


# The text tower's int8 (TEXT_INT8_RECIPE): 8-bit unsigned weights per output channel. onnxruntime multiplies u8
# by u8 in 16-bit lanes summed into 32 bits on every x86 CPU, so no sum saturates without VNNI either. The
# image tower's 7-bit signed weights reach only cosine 0.9977 on a text tower (random ViT-B-32, 64 sentences,
# one a run; 8-bit signed 0.9991 but saturating without VNNI; u8 0.9992), and a text tower runs 12 layers on 77
# tokens where the image tower runs them on 50 patches. CPU-ms per sentence at 1 thread, same run, AVX-512 VNNI
# EPYC under load ~3: fp32 94, u8 55, 7-bit s8 28 (benchmarks/lab.py measures the sentences per second).
TEXT_INT8_RECIPE = "dynamic, QUInt8 8-bit weights per channel, MatMul/Gemm, one sentence a run"
# The sentences the runtime checks the text tower's int8 with on its own CPU, after the prompt file's first ones:
# a cut at the context, punctuation and digits, accents, a single word.
TEXT_CHECK_SENTENCES = (
    "a photo of water in a steel pot on a gas stove that is slowly coming to a rolling boil with large bubbles "
    "breaking at the surface and white steam rising from it while the glass lid rattles and the blue flame below "
    "is turned down to medium, seen from above by the robot's camera in a bright kitchen with tiled walls, a "
    "wooden spoon resting on the rim and a timer ringing on the counter beside a bowl of raw pasta",
    "Egg white: 100% set (not runny), 3 min at 180 °C!",
    "crème brûlée, golden-brown and caramelised",
    "onions",
)
TEXT_CHECK_FROM_PROMPTS = 28  # the prompt file's first sentences: 32 check sentences in all, ~2 s once per CPU


def quantize_text_int8(fp32_path: Path, int8_path: Path) -> None:
    """The int8 text encoder by TEXT_INT8_RECIPE."""
    from onnxruntime.quantization import QuantType

    _quantize_dynamic(fp32_path, int8_path, QuantType.QUInt8, reduce_range=False)


def _quantize_dynamic(source: Path, int8_path: Path, weight_type, reduce_range: bool) -> None:
    from onnxruntime.quantization import quantize_dynamic

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # it advises pre-processing on the root logger; measured unnecessary here
    try:
        quantize_dynamic(
            str(source),
            str(int8_path),
            op_types_to_quantize=["MatMul", "Gemm"],
            weight_type=weight_type,
            per_channel=True,
            reduce_range=reduce_range,
        )
    finally:
        root.setLevel(level)


# The int8 recipe per tower family: the fastest at cosine >= 0.999 to fp32 among fp32, dynamic int8 of
# MatMul/Gemm (INT8_RECIPE) and static QDQ per-channel int8 (calibrated on the check images, convolutions
# too), measured on this machine in one run per tower (CPU-ms per 2-crop encode, 1 / 2 threads, onnxruntime
# 1.32, random weights; benchmarks/towers.py measures again). Static QDQ was the slowest for every tower
# (MobileCLIP2-S0 240 / 312, RN50 190 / 286 against fp32 86 / 87 and 169 / 190), so no recipe quantises
# convolutions.
INT8_BY_FAMILY = {
    "vit": ("dynamic", "dynamic int8 of the matrix products is 3-4x faster than fp32 on ViT towers"),
    "convnext": ("dynamic", "dynamic int8 measured 72 / 83 against fp32 177 / 216 (convnext_tiny)"),
    "modified-resnet": ("dynamic", "dynamic int8 measured 144 / 188 against fp32 169 / 190 (RN50)"),
    "fastvit": (
        "fp32",
        "int8 measured no robust gain on this convolutional tower (MobileCLIP2-S0, re-parameterised, two runs): "
        "dynamic int8 80-81 / 88-99 against fp32 85-86 / 87-122, within this machine's noise and at cosine "
        "0.9999; static QDQ per-channel 240 / 312",
    ),
}


def square_check_images(frames: Sequence[np.ndarray], size: int) -> np.ndarray:
    """The check images the model folder keeps for the runtime's int8 check: each frame's centre square at the
    model's input size, uint8 BGR (150 KB each at 224 px)."""
    squares = []
    for frame in frames:
        side = min(frame.shape[:2])
        top, left = (frame.shape[0] - side) // 2, (frame.shape[1] - side) // 2
        square = frame[top : top + side, left : left + side]
        squares.append(cv2.resize(square, (size, size), interpolation=cv2.INTER_AREA))
    return np.stack(squares)


def int8_image_encoder(work: Path, images: np.ndarray, preprocessor, model_name: str, family: str, log) -> dict:
    """The manifest entry of the int8 image encoder, made by the family's recipe (INT8_BY_FAMILY), with the check
    images and their fp32 embeddings the runtime checks it with on its own CPU (imageencoder.py). Where int8 is
    not worth it (measured slower, or below MIN_INT8_COSINE on this CPU too) the entry names the fp32 graph and
    says why, so `--int8` on the robot is never slower than fp32; the log says so too."""
    recipe, measured = INT8_BY_FAMILY.get(
        family, ("dynamic", f"the {family} family was not measured here; dynamic int8 of MatMul/Gemm is kept")
    )

    def as_fp32(reason: str, cosine: float = 1.0) -> dict:
        log(
            f"cookstate: note: --quantize int8 leaves the {model_name} image tower ({family}) in fp32: {reason}; "
            "its int8 encoder is the fp32 graph"
        )
        return {
            "file": IMAGE_FP32,
            "input": "image",
            "quantized": False,
            "family": family,
            "recipe": "fp32 graph: int8 not worth it",
            "reason": reason,
            "min_cosine_vs_fp32": cosine,
        }

    if recipe == "fp32":
        return as_fp32(measured)
    log("quantising the image tower to int8 (dynamic, signed 7-bit weights per channel, MatMul/Gemm) ...")
    patched = quantize_int8(work / IMAGE_FP32, work / IMAGE_INT8)
    inputs = preprocess_check_images(images, preprocessor)
    expected = encode_one_by_one(make_session(work / IMAGE_FP32, threads=2), inputs)
    cosine = float(np.min(cosines_to(make_session(work / IMAGE_INT8, threads=2), inputs, expected)))
    cpu = this_cpu().describe()
    log(f"  int8 vs fp32 embedding cosine (min over {len(images)} check images, on {cpu}): {cosine:.5f}")
    if cosine < MIN_INT8_COSINE:
        (work / IMAGE_INT8).unlink()
        return as_fp32(
            f"dynamic int8 reached cosine {cosine:.5f} < {MIN_INT8_COSINE} to fp32 on the check images on {cpu} "
            f"({this_cpu().int8_note()})",
            cosine,
        )
    (work / CHECK_FOLDER).mkdir()
    np.save(work / CHECK_IMAGES, images)
    np.save(work / CHECK_EMBEDDINGS, expected.astype(np.float32))
    convolutions = count_ops(work / IMAGE_INT8, "Conv")
    if convolutions:
        log(
            f"cookstate: note: --quantize int8 leaves {convolutions} convolutions of the {model_name} image tower "
            "in fp32: int8 convolutions measured slower here than fp32 (static QDQ per-channel 2-3x)"
        )
    return {
        "file": IMAGE_INT8,
        "input": "image",
        "quantized": True,
        "family": family,
        "min_cosine_vs_fp32": cosine,
        "checked_on_cpu": cpu,
        # the runtime checks the graph again on its own CPU with these (imageencoder.py)
        "check": {"images": CHECK_IMAGES, "fp32_embeddings": CHECK_EMBEDDINGS, "min_cosine": MIN_INT8_COSINE},
        "recipe": INT8_RECIPE,
        "patch_embedding_int8": patched,
        "fp32_convolutions": convolutions,
        "why": measured,
    }


def int8_text_encoder(work: Path, tokenizer, sentences: Sequence[str], log) -> dict:
    """The text encoder's int8 entry (TEXT_INT8_RECIPE) with the check sentences' tokens and fp32 embeddings the
    runtime checks it with on its own CPU (text.py); where it is below MIN_INT8_COSINE on this CPU already, no
    int8 graph is kept and the entry says why. The check sentences: the first TEXT_CHECK_FROM_PROMPTS distinct
    `sentences` (the prompt file's), then TEXT_CHECK_SENTENCES."""
    checked = list(dict.fromkeys(sentences))[:TEXT_CHECK_FROM_PROMPTS] + list(TEXT_CHECK_SENTENCES)
    tokens = tokenizer(checked).numpy().astype(np.int64)
    log("quantising the text tower to int8 (dynamic, unsigned 8-bit weights per channel, MatMul/Gemm) ...")
    quantize_text_int8(work / TEXT_FP32, work / TEXT_INT8)
    expected = encode_one_by_one(make_session(work / TEXT_FP32, threads=2), tokens)
    cosine = float(np.min(cosines_to(make_session(work / TEXT_INT8, threads=2), tokens, expected)))
    cpu = this_cpu().describe()
    log(f"  int8 vs fp32 text embedding cosine (min over {len(tokens)} check sentences, on {cpu}): {cosine:.5f}")
    if cosine < MIN_INT8_COSINE:
        (work / TEXT_INT8).unlink()
        reason = f"int8 reached cosine {cosine:.5f} < {MIN_INT8_COSINE} to fp32 on the check sentences on {cpu}"
        log(f"cookstate: note: --quantize int8 leaves the text tower in fp32: {reason}")
        return {"quantized": False, "reason": reason, "min_cosine_vs_fp32": cosine}
    (work / CHECK_FOLDER).mkdir(exist_ok=True)
    np.save(work / TEXT_CHECK_TOKENS, tokens.astype(np.int64))
    np.save(work / TEXT_CHECK_EMBEDDINGS, expected.astype(np.float32))
    return {
        "file": TEXT_INT8,
        "quantized": True,
        "min_cosine_vs_fp32": cosine,
        "checked_on_cpu": cpu,
        "check": {"tokens": TEXT_CHECK_TOKENS, "fp32_embeddings": TEXT_CHECK_EMBEDDINGS, "min_cosine": MIN_INT8_COSINE},
        "recipe": TEXT_INT8_RECIPE,
    }
