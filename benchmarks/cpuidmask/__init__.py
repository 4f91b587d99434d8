"""Run a command as if on an AVX2-only x86 CPU: no AVX-512, no VNNI, no AMX (avx2only.c, preloaded).

    python -m benchmarks.cpuidmask python -m benchmarks.guest --ci
    python -m benchmarks.cpuidmask python -m benchmarks.run --ci

Many robot PCs have AVX2 and no VNNI, and onnxruntime's int8 there takes another kernel (products summed in 16-bit
pairs), which is both slower and able to saturate. Where such a CPU is not at hand, this runs the command on this
CPU with CPUID showing AVX2 only, so onnxruntime, numpy and torch choose the kernels the AVX2-only CPU runs. It
times those kernels at this CPU's clock, caches and cores, not the other CPU's: compare rows within one run, and
never publish a figure made here as another CPU's.

It needs Linux's CPUID faulting (the /proc/cpuinfo flag `cpuid_fault`; many VMs have it) and a C compiler, and
says so where either is missing. The masked command gets caches of its own (benchmarks' exports and the user
cache of int8 verdicts, both keyed by /proc/cpuinfo, which the mask does not change), and
COOKSTATE_BENCH_CPUID_MASK, which the benchmarks print beside the CPU.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
from pathlib import Path

SOURCE = Path(__file__).with_name("avx2only.c")
MASK_ENV = "COOKSTATE_BENCH_CPUID_MASK"
MASK_NAME = "avx2-only"
MASK_NOTE = "CPUID masked to AVX2 only (benchmarks.cpuidmask): the AVX2-only kernels, at this CPU's clock"


class MaskUnavailable(RuntimeError):
    pass


def can_fault_cpuid(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether the kernel offers CPUID faulting here (x86 Linux; the flag `cpuid_fault`)."""
    from cookstate.runtime.towers.cpu import read_cpuinfo

    try:
        text = cpuinfo.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return False
    return "cpuid_fault" in read_cpuinfo(text, cores=1).flags


def build_library(cache: Path) -> Path:
    """avx2only.c compiled once per source text, into `cache`."""
    from benchmarks.assets import CACHE_ENV

    if not can_fault_cpuid():
        raise MaskUnavailable(
            "this CPU or kernel has no CPUID faulting (no 'cpuid_fault' in /proc/cpuinfo's flags), "
            "so CPUID cannot be masked here"
        )
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not compiler:
        raise MaskUnavailable("no C compiler (cc or gcc, or $CC) to build benchmarks/cpuidmask/avx2only.c")
    digest = hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:16]
    library = cache.absolute() / f"avx2only-{digest}.so"
    if any(separator in str(library) for separator in (" ", "\t", "\n", ":")):
        # the dynamic loader splits LD_PRELOAD at spaces and colons, and would preload pieces of the path
        raise MaskUnavailable(
            f"the library's path {str(library)!r} holds a space or a colon, which LD_PRELOAD cannot carry: "
            f"set {CACHE_ENV} to a folder without them"
        )
    if not library.exists():
        cache.mkdir(parents=True, exist_ok=True)
        partial = library.with_suffix(f".{os.getpid()}.partial")
        built = subprocess.run(
            [compiler, "-O2", "-Wall", "-shared", "-fPIC", "-o", str(partial), str(SOURCE), "-ldl"],
            capture_output=True,
            text=True,
        )
        if built.returncode != 0:
            partial.unlink(missing_ok=True)
            raise MaskUnavailable(f"{compiler} could not build {SOURCE}:\n{built.stderr.strip()}")
        os.replace(partial, library)  # two builds at once: each renames a whole file
    return library


def masked_environment(environ: dict[str, str] | None = None) -> dict[str, str]:
    """`environ` (default: this process's) for a command under the mask, with caches of its own."""
    from benchmarks.assets import CACHE_ENV, cache_dir
    from cookstate.runtime.base.usercache import ENV_DIR as USER_CACHE_ENV

    env = dict(os.environ if environ is None else environ)
    bench_cache = cache_dir() / f"cpuid-{MASK_NAME}"
    env["LD_PRELOAD"] = " ".join([str(build_library(bench_cache)), *env.get("LD_PRELOAD", "").split()])
    env[CACHE_ENV] = str(bench_cache)
    env[USER_CACHE_ENV] = str(bench_cache / "user-cache")
    env[MASK_ENV] = MASK_NAME
    return env
