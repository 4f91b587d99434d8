"""python -m benchmarks.cpuidmask COMMAND [ARG ...]: COMMAND as if on an AVX2-only CPU (see __init__)."""

from __future__ import annotations

import os
import sys

from . import MaskUnavailable, masked_environment


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__, file=sys.stderr)
        return 0 if argv else 2
    try:
        env = masked_environment()
    except MaskUnavailable as problem:
        print(f"benchmarks.cpuidmask: {problem}", file=sys.stderr)
        return 2
    try:
        os.execvpe(argv[0], argv, env)
    except OSError as problem:
        print(f"benchmarks.cpuidmask: cannot run {argv[0]!r}: {problem.strerror}", file=sys.stderr)
        return 127


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
