"""benchmarks.cpuidmask: a command run under it sees an AVX2-only CPU, and onnxruntime then takes its AVX2 int8
kernel (whose 16-bit pair sums saturate), while a real fault still ends the process as it would have."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from benchmarks.cpuidmask import MASK_ENV, MaskUnavailable, build_library, can_fault_cpuid, masked_environment
from cookstate.runtime.towers.cpu import this_cpu

MASKABLE = can_fault_cpuid()

NUMPY_FEATURES = (
    "import json, numpy; f = numpy._core._multiarray_umath.__cpu_features__; "
    "print(json.dumps({k: f[k] for k in ('AVX2', 'FMA3', 'AVX512F', 'AVX512VNNI', 'AVX512_SKX')}))"
)


def unmasked_env() -> dict:
    """This environment without the mask, should the tests themselves run under it."""
    env = {key: value for key, value in os.environ.items() if key != MASK_ENV}
    env["LD_PRELOAD"] = " ".join(lib for lib in env.get("LD_PRELOAD", "").split() if "avx2only" not in lib)
    return env


def run_python(code: str, env: dict, *flags: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *flags, "-c", code], env=env, capture_output=True, text=True, timeout=120)


@pytest.fixture
def masked_env(tmp_path, monkeypatch) -> dict | None:
    """The environment of a masked command; None where this kernel cannot fault CPUID, after asserting that the
    mask refuses there with a message that says why (so each test below holds one of the two on every machine)."""
    monkeypatch.setenv("COOKSTATE_BENCH_CACHE", str(tmp_path / "bench"))
    for key, value in unmasked_env().items():
        monkeypatch.setenv(key, value)
    if not MASKABLE:
        with pytest.raises(MaskUnavailable, match="no 'cpuid_fault' in /proc/cpuinfo"):
            masked_environment()
        return None
    return masked_environment()


def test_where_cpuid_cannot_fault_the_mask_says_so(tmp_path):
    no_faulting = tmp_path / "cpuinfo"
    no_faulting.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512_vnni hypervisor\n")
    assert not can_fault_cpuid(no_faulting)
    faulting = tmp_path / "cpuinfo-faulting"
    faulting.write_text("processor\t: 0\nflags\t\t: fpu avx2 cpuid_fault\n")
    assert can_fault_cpuid(faulting)
    assert can_fault_cpuid(tmp_path / "missing") is False
    if not MASKABLE:
        with pytest.raises(MaskUnavailable, match="no CPUID faulting"):
            build_library(tmp_path)
    else:
        assert build_library(tmp_path) == build_library(tmp_path)  # built once per source text


def test_a_cache_path_that_ld_preload_cannot_carry_is_refused_by_name(tmp_path):
    for odd in ("with space", "with:colon"):
        with pytest.raises(MaskUnavailable) as refused:
            build_library(tmp_path / odd)
        message = str(refused.value)
        assert (odd in message and "COOKSTATE_BENCH_CACHE" in message) if MASKABLE else "cpuid_fault" in message
        assert not (tmp_path / odd).exists()  # nothing built where it could not be used


def test_a_masked_process_sees_avx2_and_no_avx512_or_vnni(masked_env):
    if masked_env is None:  # the refusal was asserted
        return
    plain = json.loads(run_python(NUMPY_FEATURES, unmasked_env()).stdout)
    masked_run = run_python(NUMPY_FEATURES, masked_env)
    assert masked_run.returncode == 0, masked_run.stderr
    masked = json.loads(masked_run.stdout)
    assert masked == {**plain, "AVX512F": False, "AVX512VNNI": False, "AVX512_SKX": False}
    assert masked["AVX2"] and masked["FMA3"]


def saturating_product_graph(path: Path) -> None:
    """uint8 [255, 255] times int8 [127, 127]: 64770 exactly, where a 16-bit pair sum (vpmaddubsw) gives 32767."""
    weights = numpy_helper.from_array(np.full((64, 16), 127, np.int8), "weights")
    graph = helper.make_graph(
        [helper.make_node("MatMulInteger", ["activations", "weights"], ["products"])],
        "saturation",
        [helper.make_tensor_value_info("activations", TensorProto.UINT8, [4, 64])],
        [helper.make_tensor_value_info("products", TensorProto.INT32, [4, 16])],
        [weights],
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), path)


PRODUCT = (
    "import sys, numpy as np, onnxruntime as ort; "
    "s = ort.InferenceSession(sys.argv[1], providers=['CPUExecutionProvider']); "
    "print(int(s.run(None, {'activations': np.full((4, 64), 255, np.uint8)})[0].min()))"
)


def test_under_the_mask_onnxruntime_takes_the_avx2_int8_kernel_that_saturates(masked_env, tmp_path):
    if masked_env is None:  # the refusal was asserted
        return
    graph = tmp_path / "saturation.onnx"
    saturating_product_graph(graph)
    exact = 64 * 255 * 127
    masked = subprocess.run(
        [sys.executable, "-c", PRODUCT, str(graph)], env=masked_env, capture_output=True, text=True, timeout=120
    )
    assert masked.returncode == 0, masked.stderr
    assert int(masked.stdout) == 32 * 32767  # each of the 32 pair sums clipped to int16
    plain = subprocess.run(
        [sys.executable, "-c", PRODUCT, str(graph)], env=unmasked_env(), capture_output=True, text=True, timeout=120
    )
    assert int(plain.stdout) == (exact if this_cpu().has_int8_dot_product else 32 * 32767)


def test_a_real_fault_under_the_mask_still_reaches_faulthandler_and_ends_the_process(masked_env):
    if masked_env is None:  # the refusal was asserted
        return
    crashed = run_python("import ctypes; ctypes.string_at(0)", masked_env, "-X", "faulthandler")
    assert crashed.returncode == -11
    assert "Fatal Python error: Segmentation fault" in crashed.stderr
    bare = run_python("import ctypes; ctypes.string_at(0)", masked_env)
    assert bare.returncode == -11


def test_the_benchmarks_name_the_mask_beside_the_cpu(monkeypatch):
    from benchmarks.environment import machine_info

    monkeypatch.delenv("COOKSTATE_BENCH_CPUID_MASK", raising=False)
    assert "masked" not in machine_info()["cpu"]
    monkeypatch.setenv("COOKSTATE_BENCH_CPUID_MASK", "avx2-only")
    assert "CPUID masked to AVX2 only" in machine_info()["cpu"]
