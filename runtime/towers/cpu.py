"""This CPU's vector features, as every figure and every int8 verdict names them: x86's `flags`, or an ARM board's
`Features` with its `CPU implementer` and `CPU part` (an ARM /proc/cpuinfo often has no model name).

Whether an int8 encoder is accurate depends on the CPU that runs it: without VNNI (or AMX), onnxruntime's u8s8
int8 products sum pairs of products in 16 bits (`vpmaddubsw`), which saturate. So the runtime checks its int8
encoder on the CPU it runs on (int8check.py), and benchmarks print `describe()` beside their figures.
"""

from __future__ import annotations

import hashlib
import os
import platform
from dataclasses import dataclass
from functools import lru_cache

# /proc/cpuinfo flag -> the name people use; in this order in every description
FEATURES = (
    ("avx2", "AVX2"),
    ("fma", "FMA"),
    ("avx512f", "AVX-512"),
    ("avx512_vnni", "AVX-512 VNNI"),
    ("avx_vnni", "AVX-VNNI"),
    ("amx_int8", "AMX"),
    ("asimd", "NEON"),  # ARM's Features
    ("asimddp", "NEON dot product"),
    ("i8mm", "I8MM"),
    ("sve", "SVE"),
)
# int8 products summed in 32 bits: x86's VNNI and AMX, ARM's SDOT/UDOT (asimddp) and SMMLA (i8mm)
INT8_DOT_PRODUCT_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8", "asimddp", "i8mm")


@dataclass(frozen=True)
class Cpu:
    model: str
    flags: frozenset[str]  # empty where they cannot be read (not Linux)
    cores: int

    @property
    def arm(self) -> bool:
        return "asimd" in self.flags or ("fp" in self.flags and "sse2" not in self.flags)

    @property
    def features(self) -> list[str]:
        return [name for flag, name in FEATURES if flag in self.flags]

    @property
    def has_int8_dot_product(self) -> bool:
        return any(flag in self.flags for flag in INT8_DOT_PRODUCT_FLAGS)

    def int8_note(self) -> str:
        """What this CPU means for int8 inference, in words."""
        if not self.flags:
            return "its vector features could not be read"
        if self.has_int8_dot_product:
            return "it has int8 dot products (" + ("NEON dot product or I8MM)" if self.arm else "VNNI or AMX)")
        if self.arm:
            return "it has no int8 dot product (asimddp or i8mm), so int8 products are summed in narrower steps"
        return (
            "it has no VNNI or AMX, so onnxruntime's int8 products are summed in pairs in 16 bits, "
            "which saturate where weights and activations are both large"
        )

    def describe(self) -> str:
        """'AMD EPYC, 2 cores: AVX2, FMA, AVX-512, AVX-512 VNNI; no AMX': the line beside every figure."""
        if not self.flags:
            return f"{self.model}, {self.cores} cores (vector features unknown)"
        if self.arm:
            text = f"{self.model}, {self.cores} cores: {', '.join(self.features) or 'no NEON'}"
            return text + ("" if "asimddp" in self.flags else "; no NEON dot product")
        missing = [
            name
            for name, absent in (
                ("AVX-512", "avx512f" not in self.flags),
                ("VNNI", not any(flag in self.flags for flag in ("avx512_vnni", "avx_vnni"))),
                ("AMX", "amx_int8" not in self.flags),
            )
            if absent
        ]
        text = f"{self.model}, {self.cores} cores: {', '.join(self.features) or 'no AVX2'}"
        return text + (f"; no {', no '.join(missing)}" if missing else "")

    def record(self) -> dict:
        """As run.json and benchmark summaries hold it."""
        return {"model": self.model, "cores": self.cores, "features": self.features}

    def fingerprint(self) -> str:
        """Names this CPU kind for cached verdicts: its model and every flag."""
        return hashlib.sha256(("\n".join([self.model, *sorted(self.flags)])).encode()).hexdigest()


def read_cpuinfo(text: str, cores: int) -> Cpu:
    """A Cpu from the text of /proc/cpuinfo: its first processor's model name and flags (x86), or Features, CPU
    implementer and CPU part (ARM, whose cpuinfo has no flags and often no model name): two ARM boards that differ
    in a feature or a core design are two CPU kinds, each with its own cached int8 verdict."""
    first: dict[str, str] = {}
    for line in text.split("\n"):  # not splitlines(): a model name may hold \x1c-\x1e or \x85
        key, _, value = line.partition(":")
        first.setdefault(key.strip(), value.strip())
    flags = frozenset((first.get("flags") or first.get("Features") or "").split())
    model = first.get("model name", "")
    if not model and ("CPU implementer" in first or "CPU part" in first):
        model = f"ARM CPU implementer {first.get('CPU implementer', '?')}, part {first.get('CPU part', '?')}"
    elif model and "CPU part" in first:  # an ARM kernel that names the model: the core design still tells kinds apart
        model = f"{model} (CPU implementer {first.get('CPU implementer', '?')}, part {first['CPU part']})"
    return Cpu(model or platform.processor() or platform.machine(), flags, cores)


@lru_cache(maxsize=1)
def this_cpu() -> Cpu:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
            return read_cpuinfo(handle.read(), cores)
    except OSError:
        return Cpu(platform.processor() or platform.machine(), frozenset(), cores)
