"""The exporter's choices of weights, and its failures, as a user meets them on the command line."""

from __future__ import annotations

import json
import time

import pytest
from conftest import cli, cli_in_process


def test_random_weights_say_so_everywhere(tiny_config, tmp_path, photos):
    out = tmp_path / "random"
    result = cli_in_process(
        "export", "--model-config", tiny_config, "--pretrained", "none", "--out", out, "--no-text-encoder"
    )
    assert result.returncode == 0, result.stderr
    assert "random weights" in result.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["semantic"] is False and manifest["weights"] == {"source": "random", "seed": 0}  # --seed, default 0
    assert "random weights" in manifest["warning"]
    assert manifest["text_encoder"] is None and not (out / "text_encoder.onnx").exists()
    scored = cli("score", out, photos[0], "--prompt", "vaporization:b", "--json")
    assert scored.returncode == 0
    assert json.loads(scored.stdout)["semantic"] is False
    assert scored.stderr.count("random weights") == 1  # warned once


def test_unknown_tag_fails_fast_and_points_to_checkpoint(tmp_path):
    started = time.monotonic()
    result = cli_in_process("export", "--model", "ViT-B-32", "--pretrained", "no-such-tag", "--out", tmp_path / "m")
    assert result.returncode == 2
    assert "no-such-tag" in result.stderr and "--checkpoint FILE" in result.stderr and "openai" in result.stderr
    assert time.monotonic() - started < 60
    assert not (tmp_path / "m").exists()


def test_no_network_fails_in_seconds_and_points_to_checkpoint(tmp_path, monkeypatch):
    # a hub endpoint nothing listens on (loopback, discard port) and an empty cache: no route, no weights
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    started = time.monotonic()
    result = cli("export", "--model", "ViT-B-32", "--pretrained", "openai", "--out", tmp_path / "m")
    elapsed = time.monotonic() - started
    assert result.returncode == 2
    assert "cannot reach the model hub (http://127.0.0.1:9)" in result.stderr and "--checkpoint FILE" in result.stderr
    assert elapsed < 20, f"took {elapsed:.0f} s"
    assert not (tmp_path / "m").exists()


def test_bad_checkpoint_and_existing_output(tiny_config, tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    result = cli_in_process("export", "--model-config", tiny_config, "--checkpoint", bad, "--out", tmp_path / "m")
    assert result.returncode == 2 and "bad.pt" in result.stderr and "Traceback" not in result.stderr
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    result = cli_in_process("export", "--model-config", tiny_config, "--pretrained", "none", "--out", tmp_path / "full")
    assert result.returncode == 2 and "--overwrite" in result.stderr
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"


def test_prompt_names_cannot_escape_the_model_folder(tiny_config, tmp_path):
    prompts = tmp_path / "evil.toml"
    prompts.write_text('["../../outside"]\nb = { positive = "x", negative = "y" }\n')
    result = cli_in_process(
        "export", "--model-config", tiny_config, "--pretrained", "none", "--prompts", prompts, "--out", tmp_path / "m"
    )
    assert result.returncode == 2 and "evil.toml" in result.stderr and "letters, digits" in result.stderr
    assert not (tmp_path / "m").exists() and not (tmp_path.parent / "outside.npy").exists()
    (tmp_path / "file").write_text("x")
    result = cli_in_process("export", "--model-config", tiny_config, "--pretrained", "none", "--out", tmp_path / "file")
    assert result.returncode == 2 and "is a file" in result.stderr


def _conv_graph(channels: int, size: int, patch: int, stride: int, bias: bool, seed: int = 0, shared=False):
    """A one-Conv ONNX model on an `image` input, with a batch axis, as the patch embedding of a ViT is;
    `shared`: another node reads the Conv's weight too."""
    import numpy as np
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    weight = rng.standard_normal((8, channels, patch, patch)).astype(np.float32)
    inputs, initializers = ["image", "w"], [numpy_helper.from_array(weight, "w")]
    if bias:
        inputs.append("b")
        initializers.append(numpy_helper.from_array(rng.standard_normal(8).astype(np.float32), "b"))
    conv = helper.make_node("Conv", inputs, ["grid"], kernel_shape=[patch, patch], strides=[stride, stride])
    relu = helper.make_node("Relu", ["grid"], ["out"])  # something after it that reads the Conv's output
    nodes, outputs = [conv, relu], [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)]
    if shared:
        nodes.append(helper.make_node("Shape", ["w"], ["weight_shape"]))
        outputs.append(helper.make_tensor_value_info("weight_shape", TensorProto.INT64, None))
    graph = helper.make_graph(
        nodes,
        "patchify",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", channels, size, size])],
        outputs,
        initializers,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _run(model, array):
    import onnxruntime as ort

    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, {"image": array})[0]


@pytest.mark.parametrize(
    "channels,size,patch,bias,shared",
    [(3, 32, 8, False, False), (3, 24, 4, True, False), (1, 16, 16, False, False), (3, 32, 8, True, True)],
)
def test_the_patch_embedding_written_as_matmul_computes_the_same(channels, size, patch, bias, shared):
    import numpy as np

    from cookstate.export.quantize import patch_embedding_as_matmul

    model = _conv_graph(channels, size, patch, patch, bias, shared=shared)
    rewritten = _conv_graph(channels, size, patch, patch, bias, shared=shared)
    assert patch_embedding_as_matmul(rewritten)
    assert [n.op_type for n in rewritten.graph.node if n.op_type in ("Conv", "MatMul")] == ["MatMul"]
    rng = np.random.default_rng(1)
    for batch in (1, 2, 3):
        image = rng.standard_normal((batch, channels, size, size)).astype(np.float32)
        expected, got = _run(model, image), _run(rewritten, image)
        assert got.shape == expected.shape
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-4)


def test_a_convolution_that_is_not_a_patch_embedding_is_left_alone():
    from cookstate.export.quantize import patch_embedding_as_matmul

    for model in (_conv_graph(3, 32, 3, 1, False), _conv_graph(3, 30, 8, 8, False)):  # overlapping; 30 % 8
        before = model.SerializeToString()
        assert not patch_embedding_as_matmul(model)
        assert model.SerializeToString() == before


def test_the_int8_encoder_quantises_the_patch_embedding_and_records_its_recipe(tiny_folder):
    import onnx

    from cookstate.export.quantize import INT8_RECIPE

    entry = json.loads((tiny_folder / "manifest.json").read_text())["image_encoder"]["int8"]
    assert entry["recipe"] == INT8_RECIPE and entry["patch_embedding_int8"] is True
    assert entry["min_cosine_vs_fp32"] >= 0.999
    ops = {n.op_type for n in onnx.load(str(tiny_folder / entry["file"])).graph.node}
    assert not ops & {"Conv", "ConvInteger"}, ops
