"""SIGTERM and SIGHUP end a run the way Ctrl-C does, and no signal cuts a run's clean-up short.

systemd and roslaunch stop a process with SIGTERM (a closed terminal sends SIGHUP); Python's default for
both is to die on the spot, leaving run.json at "running". Inside `interrupt_on_termination()` they raise
KeyboardInterrupt like SIGINT, so the code that already handles Ctrl-C handles them too:

    with interrupt_on_termination():
        result = record_series(...)     # status "interrupted", series.csv of whole frames

One signal is one interrupt: once a KeyboardInterrupt is on its way, further signals are held, not raised,
until the clean-up that handles it (`run_to_end`) has finished, so a second SIGTERM right behind the first
cannot cut that clean-up short. Code that finishes a run calls `hold_signals()` on every path into its
clean-up and `run_to_end(step)` for the clean-up itself.
"""

from __future__ import annotations

import signal
from contextlib import contextmanager
from typing import Callable, Iterator

TERMINATING = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class _State:
    holding = False  # signals are held, not raised: an interrupt is being handled, or a clean-up runs
    held = False  # a signal came while holding


def _raise_interrupt(signum: int, frame) -> None:
    if _State.holding:
        _State.held = True
        return
    _State.holding = True  # set before raising, so a signal right behind this one finds it
    raise KeyboardInterrupt(signal.Signals(signum).name)


@contextmanager
def interrupt_on_termination() -> Iterator[None]:
    """Within the block, SIGTERM, SIGHUP and SIGINT raise KeyboardInterrupt (SIGINT stays ignored where the
    process was started ignoring it, as `&` jobs are). The previous handlers come back afterwards. Call it
    from the main thread: Python lets only that thread set signal handlers."""
    previous = {}
    try:
        for signum in TERMINATING:
            if signum == signal.SIGINT and signal.getsignal(signum) == signal.SIG_IGN:
                continue
            previous[signum] = signal.signal(signum, _raise_interrupt)
        yield
    finally:
        _State.holding = True  # a signal while the handlers are put back is the one that ended the block
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        _State.holding = _State.held = False


@contextmanager
def uninterrupted() -> Iterator[None]:
    """Work that must not be cut in two, such as a frame written and counted: a signal that comes within
    the block is held and raised as KeyboardInterrupt when the block ends. If the block raises, a held
    signal stays for the clean-up's `run_to_end` to report. Inside a clean-up it changes nothing."""
    if _State.holding:
        yield
        return
    _State.holding = True
    finished = False
    try:
        yield
        finished = True
    finally:
        if not _State.held:
            _State.holding = False
        elif finished:  # the held signal becomes the interrupt on its way; signals stay held behind it
            _State.held = False
            raise KeyboardInterrupt("a signal held until the work in hand was done")


def hold_signals() -> None:
    """From here until `run_to_end` finishes, signals are held: call it on each path into a clean-up."""
    _State.holding = True


def run_to_end(step: Callable[[], None]) -> bool:
    """Runs `step` (an idempotent clean-up) to its end whatever signals arrive; True if one arrived.

    A KeyboardInterrupt from a handler not ours (SIGINT's default, outside `interrupt_on_termination`)
    starts the step again, so it always completes once. Not reentrant: `step` must not call run_to_end."""
    interrupted = False
    try:
        while True:
            try:
                _State.holding = True
                step()
                break
            except KeyboardInterrupt:
                interrupted = True
        return interrupted or _State.held
    finally:  # also when the step fails (a full disk): signals must not stay held
        _State.holding = _State.held = False
