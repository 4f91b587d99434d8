"""The int8 image encoder is checked on the CPU that runs it (imageencoder.py): accurate here, it runs and says
so; inaccurate (a graph made wrong on purpose stands in for a CPU without VNNI), it warns once and runs fp32,
or refuses with --require-int8; every record says which encoder ran. Nothing here assumes which CPU this is:
the tests that depend on it read the CPU's features and say which case they check."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import cli, make_video, record_file, run_torch_free
from hypothesis import given, settings
from hypothesis import strategies as st

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.towers.cpu import read_cpuinfo, this_cpu
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.imageencoder import CHECK_IMAGES, MIN_INT8_COSINE
from cookstate.runtime.towers.manifest import read_manifest, write_manifest
from cookstate.runtime.towers.preprocess import Region


def _wrong_scales(folder: Path, seed: int = 0) -> None:
    """The int8 graph with each weight scale multiplied by a random factor of 0.2-5: a graph as wrong as int8
    saturating on a CPU without VNNI, on any CPU."""
    import onnx
    from onnx import numpy_helper

    path = folder / "image_encoder.int8.onnx"
    model = onnx.load(str(path))
    rng = np.random.default_rng(seed)
    changed = 0
    for tensor in model.graph.initializer:
        if tensor.name.endswith("_scale") and tensor.data_type == onnx.TensorProto.FLOAT:
            value = numpy_helper.to_array(tensor)
            factors = np.exp(rng.uniform(np.log(0.2), np.log(5.0), value.shape)).astype(np.float32)
            tensor.CopyFrom(numpy_helper.from_array(value * factors, tensor.name))
            changed += 1
    assert changed >= 4, "the int8 graph has no weight scales to spoil"
    onnx.save(model, str(path))
    record_file(folder, path.name)


# /proc/cpuinfo of two ARM boards: a Neoverse N1 (Graviton 2, dot product) and a Cortex-A72 (Raspberry Pi 4, none)
NEOVERSE_N1 = """processor\t: 0
BogoMIPS\t: 243.75
Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc dcpop asimddp ssbs
CPU implementer\t: 0x41
CPU architecture: 8
CPU variant\t: 0x3
CPU part\t: 0xd0c
CPU revision\t: 1

processor\t: 1
Features\t: fp asimd
CPU part\t: 0xd03
"""
CORTEX_A72 = NEOVERSE_N1.replace(" asimddp", "").replace("0xd0c", "0xd08").replace("0x3", "0x0")


def test_arm_boards_are_told_apart_by_their_features_and_core_and_share_no_verdict():
    """Issue 36, item 5: read_cpuinfo read only `flags` and `model name`, which an ARM cpuinfo does not have, so two
    ARM boards, one with the int8 dot product (asimddp) and one without, got one fingerprint and one cached verdict."""
    n1, a72 = read_cpuinfo(NEOVERSE_N1, 2), read_cpuinfo(CORTEX_A72, 4)
    assert "asimddp" in n1.flags and "asimddp" not in a72.flags and "asimd" in a72.flags
    assert n1.model == "ARM CPU implementer 0x41, part 0xd0c" and a72.model.endswith("part 0xd08")
    assert n1.fingerprint() != a72.fingerprint()
    assert n1.has_int8_dot_product and not a72.has_int8_dot_product
    assert n1.describe() == "ARM CPU implementer 0x41, part 0xd0c, 2 cores: NEON, NEON dot product"
    assert a72.describe() == "ARM CPU implementer 0x41, part 0xd08, 4 cores: NEON; no NEON dot product"
    assert "VNNI" not in a72.int8_note() and "asimddp" in a72.int8_note()
    named = read_cpuinfo("model name\t: Neoverse-N1\n" + NEOVERSE_N1, 2)  # a kernel that names the model
    assert named.model == "Neoverse-N1 (CPU implementer 0x41, part 0xd0c)" and named.fingerprint() != n1.fingerprint()


def test_the_cpu_is_described_by_its_vector_features():
    avx2_only = read_cpuinfo("model name\t: AMD EPYC 7B12\nflags\t\t: fpu sse4_2 avx avx2 fma f16c\n", 2)
    assert avx2_only.describe() == "AMD EPYC 7B12, 2 cores: AVX2, FMA; no AVX-512, no VNNI, no AMX"
    assert not avx2_only.has_int8_dot_product and "16 bits" in avx2_only.int8_note()
    xeon = read_cpuinfo("model name: Xeon\nflags: avx2 fma avx512f avx512_vnni amx_int8 amx_tile\n", 2)
    assert xeon.describe() == "Xeon, 2 cores: AVX2, FMA, AVX-512, AVX-512 VNNI, AMX" and xeon.has_int8_dot_product
    assert xeon.fingerprint() != avx2_only.fingerprint()
    here = this_cpu()
    print(f"this CPU: {here.describe()}")  # the case the other tests check
    assert here.cores >= 1 and here.model


@settings(max_examples=200, deadline=None)
@given(
    flags=st.sets(st.sampled_from(["sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8"])),
    model=st.text(min_size=1, max_size=40).filter(lambda text: text.strip() and "\n" not in text and ":" not in text),
)
def test_any_cpuinfo_is_described_and_vnni_is_named_missing_exactly_when_absent(flags, model):
    text = f"processor\t: 0\nmodel name\t: {model}\nflags\t\t: {' '.join(sorted(flags))}\n"
    cpu = read_cpuinfo(text, 2)
    described = cpu.describe()
    assert cpu.model == model.strip() and described.startswith(model.strip())
    assert ("no VNNI" in described) == (not flags & {"avx512_vnni", "avx_vnni"}) or not flags
    assert cpu.has_int8_dot_product == bool(flags & {"avx512_vnni", "avx_vnni", "amx_int8"})
    assert ("16 bits" in cpu.int8_note()) == (bool(flags) and not cpu.has_int8_dot_product)


def test_an_accurate_int8_encoder_is_checked_here_once_then_its_cached_verdict_is_used(tiny_folder, fresh_cache):
    first = Model(tiny_folder, precision="int8", threads=1).encoder_record()
    assert first["precision"] == "int8" and first["requested"] == "int8" and first["checked"] == "here"
    assert first["min_cosine_vs_fp32"] >= MIN_INT8_COSINE and this_cpu().describe() in first["reason"]
    assert len(list((fresh_cache / "int8-verdicts").glob("*.json"))) == 1
    second = Model(tiny_folder, precision="int8", threads=1).encoder_record()
    assert second["checked"] == "cached" and second["min_cosine_vs_fp32"] == first["min_cosine_vs_fp32"]
    # a damaged verdict is measured again, not trusted
    next((fresh_cache / "int8-verdicts").glob("*.json")).write_text("{not json")
    assert Model(tiny_folder, precision="int8", threads=1).encoder_record()["checked"] == "here"
    # fp32 asked for: nothing checked
    assert Model(tiny_folder, precision="fp32", threads=1).encoder_record()["precision"] == "fp32"


def test_an_unwritable_cache_folder_only_costs_the_check_at_each_start(tiny_folder, tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("COOKSTATE_CACHE_DIR", str(blocker / "cache"))
    for _ in range(2):
        assert Model(tiny_folder, precision="int8", threads=1).encoder_record()["checked"] == "here"


def test_vitb32_int8_matches_fp32_on_real_photographs_checked_at_run_time(vitb32_folder, photos, fresh_cache):
    """Done when: on real frames, int8 matches fp32 to >= 0.999, checked at run time, on whichever CPU this is."""
    cpu = this_cpu()
    print(f"checking ViT-B-32 int8 on {cpu.describe()} ({cpu.int8_note()})")
    manifest = json.loads((vitb32_folder / "manifest.json").read_text())
    assert manifest["image_encoder"]["int8"]["quantized"] is True  # a real int8 graph, not fp32 under its name
    int8 = Model(vitb32_folder, precision="int8", threads=1)
    record = int8.encoder_record()
    assert record["precision"] == "int8" and record["min_cosine_vs_fp32"] >= MIN_INT8_COSINE, record
    images = np.load(vitb32_folder / CHECK_IMAGES)
    assert len(images) == len(photos) + 4  # the photographs passed with --check-image, and 4 synthetic ones
    fp32 = Model(vitb32_folder, precision="fp32", threads=1)
    for photo in photos:
        frame = cv2.imread(str(photo))
        region = [Region("pot", 10, 20, frame.shape[1] - 30, frame.shape[0] - 40)]
        assert float(int8.encode(frame, region)[0] @ fp32.encode(frame, region)[0]) >= MIN_INT8_COSINE, photo.name


@pytest.fixture(scope="module")
def tiny_models(tiny_folder) -> dict:
    """The tiny model at each precision and thread count, loaded once for the module."""
    models = {(p, n): Model(tiny_folder, precision=p, threads=n) for p in ("int8", "fp32") for n in (1, 2)}
    assert all(m.encoder_record()["precision"] == p for (p, _), m in models.items())  # int8 really runs int8
    return models


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), brightness=st.floats(0.0, 4.0), threads=st.sampled_from([1, 2]))
def test_a_region_beside_any_other_is_fp32s_same_bits_and_int8_within_its_gate(
    tiny_models, photos, seed, brightness, threads
):
    """Regions are encoded in one batched run. fp32 gives each the same bits alone or beside any crop. Dynamic
    int8 takes one activation scale a run, so a region's int8 embedding moves a little with what the other
    region shows, but never out of the gate its check holds it to (encoding each crop alone would cost 15 %
    more CPU with VNNI: docs/exactness.md)."""
    frame = cv2.imread(str(photos[0]))
    pot, steam = Region("pot", 20, 30, 200, 180), Region("steam", 250, 250, 240, 200)
    other = frame.copy()
    patch = np.random.default_rng(seed).integers(0, 256, (200, 240, 3)).astype(np.float32) * brightness
    other[250:450, 250:490] = np.clip(patch, 0, 255).astype(np.uint8)  # the other region: noise, dark to glaring
    fp32 = tiny_models[("fp32", threads)]
    alone = fp32.encode(frame, [pot])[0].copy()
    assert np.array_equal(fp32.encode(other, [pot, steam])[0], alone)
    assert np.array_equal(fp32.encode(other, [steam, pot])[1], alone)  # either place
    int8 = tiny_models[("int8", threads)]
    for beside in (int8.encode(other, [pot, steam])[0], int8.encode(other, [steam, pot])[1]):
        assert float(beside @ alone) >= MIN_INT8_COSINE


def test_an_inaccurate_int8_encoder_warns_once_runs_fp32_and_run_json_says_so(
    tiny_folder, copy_folder, tmp_path, fresh_cache
):
    """Done when: a folder whose int8 graph is inaccurate on this CPU warns once and runs fp32, and run.json says so."""
    folder = copy_folder(tiny_folder)
    _wrong_scales(folder)
    video = make_video(tmp_path / "pot.avi", seconds=1.0, size=(96, 80))
    args = ["--region", "pot=8,8,80,64", "--prompt", "melting:b", "--threads", "1"]
    int8_run = cli("run", folder, video, *args, "--int8", "--out", tmp_path / "int8", torch_free=True)
    assert int8_run.returncode == 0, int8_run.stderr
    warnings = [line for line in int8_run.stderr.splitlines() if "int8 image encoder" in line]
    assert len(warnings) == 1 and "WARNING" in warnings[0] and "fp32 graph instead" in warnings[0], int8_run.stderr
    assert this_cpu().describe() in warnings[0]
    meta = json.loads((tmp_path / "int8" / "run.json").read_text())
    assert meta["precision"] == "int8"  # what was asked for ...
    encoder = meta["encoder"]  # ... and what ran, and why
    assert encoder["precision"] == "fp32" and encoder["file"] == "image_encoder.onnx"
    assert encoder["min_cosine_vs_fp32"] < MIN_INT8_COSINE and "below the gate" in encoder["reason"]
    # what ran is the fp32 graph: the same series as an fp32 run
    fp32_run = cli("run", folder, video, *args, "--out", tmp_path / "fp32", torch_free=True)
    assert fp32_run.returncode == 0, fp32_run.stderr
    assert (tmp_path / "int8" / "series.csv").read_bytes() == (tmp_path / "fp32" / "series.csv").read_bytes()
    # the next start takes the cached verdict, and says so again (once)
    still = tmp_path / "pot.png"
    cv2.imwrite(str(still), np.full((80, 96, 3), 120, np.uint8))
    again = cli("score", folder, still, "--prompt", "melting:b", "--int8", "--json", torch_free=True)
    assert again.returncode == 0, again.stderr
    assert sum("int8 image encoder" in line for line in again.stderr.splitlines()) == 1
    assert {json.loads(line)["encoder"] for line in again.stdout.splitlines()} == {"fp32"}


def test_require_int8_refuses_an_int8_encoder_that_is_inaccurate_here(tiny_folder, copy_folder, tmp_path, fresh_cache):
    folder = copy_folder(tiny_folder)
    _wrong_scales(folder, seed=1)
    still = tmp_path / "pot.png"
    cv2.imwrite(str(still), np.full((80, 96, 3), 120, np.uint8))
    result = cli("score", folder, still, "--prompt", "melting:b", "--int8", "--require-int8", torch_free=True)
    assert result.returncode != 0
    assert "--require-int8 refuses" in result.stderr and str(folder) in result.stderr
    assert "Traceback" not in result.stderr
    with pytest.raises(CookstateError, match="reaches cosine"):
        Model(folder, precision="int8", require_int8=True)


def test_an_int8_entry_that_is_the_fp32_graph_runs_fp32_and_says_why(tiny_folder, copy_folder, fresh_cache):
    folder = copy_folder(tiny_folder)
    manifest = read_manifest(folder)
    manifest["image_encoder"]["int8"] = {
        "file": "image_encoder.onnx",
        "input": "image",
        "quantized": False,
        "reason": "int8 measured no gain on this family",
    }
    write_manifest(folder, manifest)
    record = Model(folder, precision="int8", threads=1).encoder_record()
    assert record["precision"] == "fp32" and record["requested"] == "int8"
    assert "int8 measured no gain on this family" in record["reason"]
    with pytest.raises(CookstateError, match="--require-int8"):
        Model(folder, precision="int8", require_int8=True)


def test_an_older_export_without_check_images_runs_int8_unchecked_and_says_so(tiny_folder, copy_folder, fresh_cache):
    folder = copy_folder(tiny_folder)
    manifest = read_manifest(folder)
    del manifest["image_encoder"]["int8"]["check"]
    write_manifest(folder, manifest)
    shutil.rmtree(folder / "int8_check")
    result = run_torch_free(
        f"from cookstate.runtime.towers.framepath import Model; import json\n"
        f"print(json.dumps(Model({str(folder)!r}, precision='int8', threads=1).encoder_record()))"
    )
    assert result.returncode == 0, result.stderr
    record = json.loads(result.stdout)
    assert record["precision"] == "int8" and record["checked"] is None and "not checked" in record["reason"]
    assert "export it again" in result.stderr


@pytest.mark.parametrize(
    "damage, message",
    [
        ("shape", "must hold uint8 images of shape"),
        ("not-npy", "cannot read"),
        ("edited", "does not match its sha256"),
    ],
)
def test_damaged_check_images_are_refused_naming_the_file(tiny_folder, copy_folder, fresh_cache, damage, message):
    folder = copy_folder(tiny_folder)
    path = folder / CHECK_IMAGES
    if damage == "shape":
        buffer = path.with_suffix(".tmp.npy")
        np.save(buffer, np.zeros((2, 5, 5, 3), np.uint8))
        record_file(folder, CHECK_IMAGES, buffer.read_bytes())
    elif damage == "not-npy":
        record_file(folder, CHECK_IMAGES, b"these are not images")
    else:
        path.write_bytes(path.read_bytes()[:-10] + bytes(10))
    with pytest.raises(CookstateError, match=message) as error:
        Model(folder, precision="int8", threads=1)
    assert str(path) in str(error.value)


def _in_qemu_without_vnni(code: str, cache: Path) -> subprocess.CompletedProcess:
    """Python code in a process whose CPU is QEMU's Haswell model (AVX2 and FMA, no AVX-512, no VNNI): the
    robot PC this project met, on whatever CPU runs the tests. onnxruntime picks its kernels by CPUID, which
    QEMU emulates; /proc/cpuinfo is still the host's, so the verdict is cached in a folder of its own."""
    qemu = shutil.which("qemu-x86_64")
    assert qemu, "qemu-x86_64 is needed to emulate a CPU without VNNI: apt-get install qemu-user (as .ci/run does)"
    env = {**os.environ, "COOKSTATE_CACHE_DIR": str(cache)}
    return subprocess.run([qemu, "-cpu", "Haswell", sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=600)  # fmt: skip


def test_on_a_cpu_without_vnni_the_recipe_holds_and_an_8_bit_one_is_caught(tiny_folder, copy_folder, tmp_path):
    """Issue 26 on any host: 8-bit weights saturate onnxruntime's 16-bit pair sums without VNNI; the exporter's
    7-bit per-channel recipe does not. The runtime's check tells them apart on the emulated CPU."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    from cookstate.export.quantize import patch_embedding_as_matmul

    eight_bit = copy_folder(tiny_folder)
    graph = onnx.load(str(eight_bit / "image_encoder.onnx"))
    assert patch_embedding_as_matmul(graph)
    onnx.save(graph, str(tmp_path / "patched.onnx"))
    quantize_dynamic(str(tmp_path / "patched.onnx"), str(eight_bit / "image_encoder.int8.onnx"),
                     op_types_to_quantize=["MatMul", "Gemm"], weight_type=QuantType.QInt8)  # fmt: skip
    record_file(eight_bit, "image_encoder.int8.onnx")
    # one emulated process (its start-up is most of the cost), each folder's verdict in a cache folder of its own
    folders = {"recipe": tiny_folder, "8-bit": eight_bit}
    code = "import json, os\nfrom cookstate.runtime.towers.framepath import Model\n" + "".join(
        f"os.environ['COOKSTATE_CACHE_DIR'] = {str(tmp_path / f'cache-{name}')!r}\n"
        f"print({name!r}, json.dumps(Model({str(folder)!r}, precision='int8', threads=1).encoder_record()))\n"
        for name, folder in folders.items()
    )
    result = _in_qemu_without_vnni(code, tmp_path / "cache")
    assert result.returncode == 0, result.stderr[-2000:]
    lines = [line.split(" ", 1) for line in result.stdout.splitlines() if line.split(" ", 1)[0] in folders]
    verdicts = {name: json.loads(record) for name, record in lines}
    assert set(verdicts) == set(folders), result.stdout
    print({name: record["min_cosine_vs_fp32"] for name, record in verdicts.items()})
    recipe = verdicts["recipe"]
    assert recipe["precision"] == "int8" and recipe["min_cosine_vs_fp32"] >= MIN_INT8_COSINE
    caught = verdicts["8-bit"]
    assert caught["precision"] == "fp32" and caught["min_cosine_vs_fp32"] < MIN_INT8_COSINE
    assert sum("fp32 graph instead" in line for line in result.stderr.splitlines()) == 1
    # on this host's own CPU the same 8-bit file may well pass: what is accurate depends on the CPU
    print("on this CPU:", Model(eight_bit, precision="int8", threads=1).encoder_record()["min_cosine_vs_fp32"])
