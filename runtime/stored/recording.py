"""Score a video (file or live) frame by frame into series.csv, watching recognisers as it goes."""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterable, Sequence

from ..base.errors import CookstateError
from ..base.signals import hold_signals, run_to_end, uninterrupted
from ..frames.framesource import FrameSource, SampledFrame
from ..frames.ticks import PaceMeter, UndecodableFrames, falling_behind
from ..method.recognizer import Event, Recognizer, Watcher
from ..method.timeseries import DEFAULT_WINDOW
from ..towers.framepath import Model
from ..towers.preprocess import Region, RegionOutsideFrame, full_region
from ..towers.prompts import PromptPair
from ..view.debugview import DrawingHistory, OverlayVideo, check_overlay_path, draw_overlay
from .embeddingfile import EMBEDDINGS, EmbeddingsWriter
from .outfolder import claim_output
from .runrecord import RunRecord
from .seriescsv import SERIES, SeriesWriter

RUN_META_RESERVE = 64 * 1024  # bytes held for the final run.json (a run.json is a few KB)


@dataclass
class RunResult:
    series_path: Path
    samples: int  # frames scored
    status: str  # "complete", "interrupted", "stopped" (all recognisers fired), "timeout" or "error"
    events: list[Event] = field(default_factory=list)
    error: str | None = None

    def add(self, events: list[Event], on_event: Callable[[Event], None] | None) -> None:
        """One sample written: counted, and its recognisers' crossings kept and told."""
        self.samples += 1
        for event in events:
            self.events.append(event)
            if on_event is not None:
                on_event(event)


def _progress(done: int, total: int | None) -> None:
    if total:
        filled = int(30 * min(done, total) / total)
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {done}/{total} frames")
    else:
        sys.stderr.write(f"\r{done} frames")
    sys.stderr.flush()


def record_series(
    model: Model,
    source: FrameSource,
    regions: Sequence[Region],
    prompts: Sequence[str | PromptPair],
    out_dir: str | Path,
    window: int = DEFAULT_WINDOW,
    recognizers: Sequence[Recognizer] = (),
    on_event: Callable[[Event], None] | None = None,
    stop_when_detected: bool = False,
    timeout_s: float | None = None,
    progress: bool = False,
    overwrite: bool = False,
    overlay: str | Path | None = None,
    store_embeddings: bool = True,
) -> RunResult:
    """Writes out_dir/series.csv frame by frame; Ctrl-C (or SIGTERM/SIGHUP under
    signals.interrupt_on_termination), a broken stream or a crash leave a valid file of whole frames, and
    run.json says how the run ended. A folder another process writes is refused, and so, unless `overwrite`,
    is one that holds a run already. `overlay`: a video of the sampled frames with what the recogniser saw
    drawn on them (the ROS node's ~debug_image drawing). `store_embeddings`: keep every sample's image
    embeddings in out_dir/embeddings.f32 (storedrun.py), so new sentences can be scored without the video."""
    out_dir = Path(out_dir)
    watch = _watcher(model, source, regions, prompts, window, recognizers)  # checked before any work
    # a camera comes only as fast as its ticks; a file or bag goes as fast as it can (a pace left by an
    # earlier live run on this model is cleared)
    model.pace(source.rate_hz if source.paced else None, len(watch.regions))
    begun = RunRecord.begin(model, source, watch.regions, watch.prompts, window, store_embeddings)
    result = RunResult(series_path=out_dir / SERIES, samples=0, status="running")
    unscorable = UndecodableFrames(source.name, problem="be scored")  # a box that does not fit a frame
    pace = _LivePace(model, source.rate_hz, window) if source.paced else None  # a camera: can this PC keep up?
    total = source.expected_samples()
    started = time.monotonic() if source.timeout_counts_from is None else source.timeout_counts_from
    # A source that waits for frames (a camera) watches the deadline itself while it waits.
    deadline = None if timeout_s is None else started + timeout_s
    if overlay is not None:
        check_overlay_path(overlay, overwrite)
    # claimed only now, so bad regions or prompts (above) cost nothing and leave no folder
    with claim_output(out_dir, overwrite), SeriesWriter(out_dir / SERIES) as writer:
        folder = _RunFolder(out_dir, writer)
        try:
            folder.open(begun, source, watch, store_embeddings, overlay)
            for sample in source.frames(until=deadline):  # frames
                taken = time.monotonic()
                events = _score(watch, sample, unscorable)  # scores: None where the frame could not be scored
                if events is None:
                    continue
                # series: run.json's samples and events are the frames and crossings in series.csv, whenever a
                # signal comes
                with uninterrupted():
                    folder.write(sample, watch)
                    result.add(events, on_event)
                if pace is not None:  # pace: a camera's samples judge the thread count and the scored rate
                    pace.sample(sample.t, time.monotonic() - taken)
                if progress:
                    _progress(result.samples, total)
                ended = _ended(watch, stop_when_detected, deadline)
                if ended is not None:
                    result.status = ended
                    break
            else:  # the frames ran out: the source says how
                result.status = source.ending.status
                if source.ending.error is not None:
                    result.error = (
                        f"{source.ending.error}; {result.series_path} holds the {result.samples} samples read"
                    )
            hold_signals()  # every way into the clean-up holds signals first (see signals.py)
        except KeyboardInterrupt:
            result.status = "interrupted"
        except CookstateError as exc:
            hold_signals()
            result.status, result.error = "error", str(exc)
        except OSError as exc:  # a full disk, a vanished folder: the rows written so far stay valid
            hold_signals()
            result.status, result.error = "error", f"writing {out_dir} failed: {exc}"
        except Exception as exc:  # recorded, then raised: run.json must not keep saying "running"
            hold_signals()
            result.status, result.error = "error", f"{type(exc).__name__}: {exc}"
            raise
        finally:

            def finish() -> None:
                if result.status == "running":  # a signal cut the except clause short
                    result.status = "interrupted"
                folder.close(result)
                ended = _final_record(begun, result, source, unscorable, model, folder)
                folder.write_run_json(ended.with_facts(pace=pace.record()) if pace else ended)
                if progress:
                    sys.stderr.write("\n")

            if run_to_end(finish) and result.status != "interrupted":
                raise KeyboardInterrupt  # a signal during the clean-up of a run that ended otherwise
    return result


def _watcher(model, source: FrameSource, regions, prompts, window: int, recognizers) -> Watcher:
    """The watcher of the run (the whole frame where neither regions nor recognisers are given): its names,
    prompts, models and boxes checked against the source's frames before any work, so a mistake costs nothing."""
    if not regions and not recognizers:
        regions = [full_region(source.width, source.height)]
    watch = Watcher(model, recognizers, regions, prompts, window)
    for region in watch.regions:
        region.check_inside(source.width, source.height, where=f"the video {source.name}")
    return watch


def _score(watch: Watcher, sample: SampledFrame, unscorable: UndecodableFrames) -> list[Event] | None:
    """The regions' crops encoded and scored against every prompt, the SMAs and recognisers updated: the
    crossings. None where a box does not fit the frame (a recording whose frame size changed: that frame's
    fault, counted; too many in a row end the run)."""
    try:
        events = watch.feed(sample.t, sample.image)
    except RegionOutsideFrame as exc:
        unscorable.skip(f"at t={sample.t:.3f} s", str(exc))
        return None
    unscorable.decoded()
    return events


def _ended(watch: Watcher, stop_when_detected: bool, deadline: float | None) -> str | None:
    """How the run ends after this sample ("stopped": every recogniser fired; "timeout"), or None: it goes on."""
    if stop_when_detected and watch.done:
        return "stopped"
    if deadline is not None and time.monotonic() > deadline:
        return "timeout"
    return None


def _rows(t: float, watch: Watcher) -> list[tuple[float, str, str, float, float]]:
    """series.csv's rows of the sample just fed: one per region and prompt, its P(positive) and SMA."""
    scores, sma = watch.last_frame()
    return [
        (t, region_name, label, float(scores.p_pos[r, p]), float(sma[r, p]))
        for r, region_name in enumerate(scores.regions)
        for p, label in enumerate(scores.prompts)
    ]


class _LivePace:
    """A live run's pace: each sample's seconds go to the model, whose "auto" judges its thread count on them
    (trying another in the ticks' idle time), and its time to the scored rate (ticks.PaceMeter), measured as the
    ROS node measures its own: while it is behind the rate, a warning on stderr at most every WARN_EVERY_S;
    run.json's "pace" records the last measure, the warnings given, the slowest rate and the last warning. The SMA
    stays "the last `window` samples"."""

    WARN_EVERY_S = 10.0

    def __init__(self, model: Model, rate_hz: float, window: int):
        self.model = model
        self.meter = PaceMeter(rate_hz, window)
        self.warnings = 0
        self.slowest_hz: float | None = None
        self.warning: str | None = None
        self._said_at = -float("inf")

    def sample(self, t: float, seconds: float) -> None:
        self.model.sample_took(seconds)
        self.meter.ticked(t)  # a live source's missed ticks are not seen: the scored rate says it all
        self.meter.scored(t)
        pace = self.meter.record()
        if not pace["behind"]:
            return
        self.slowest_hz = pace["scored_hz"] if self.slowest_hz is None else min(self.slowest_hz, pace["scored_hz"])
        if time.monotonic() - self._said_at >= self.WARN_EVERY_S:
            self._said_at, self.warnings = time.monotonic(), self.warnings + 1
            self.warning = falling_behind(pace)
            print(f"cookstate: warning: {self.warning}", file=sys.stderr, flush=True)

    def record(self) -> dict:
        return self.meter.record() | {
            "behind_warnings": self.warnings,
            "slowest_scored_hz": self.slowest_hz,
            "last_warning": self.warning,
        }


def _final_record(
    record: RunRecord,
    result: RunResult,
    source: FrameSource,
    unscorable: UndecodableFrames,
    model,
    folder: "_RunFolder",
) -> RunRecord:
    """run.json once the run has ended: how, with how many samples, what the source skipped, and the
    embeddings file as written (its length and sha256, which its readers check)."""
    if folder.stored is not None and record.embeddings is not None:
        record = dataclasses.replace(record, embeddings={**record.embeddings, **folder.stored.written()})
    return record.ended(
        result.status,
        result.error,
        result.samples,
        **source.stats(),  # frames skipped (undecodable, dropped) and when a live run's t = 0 was
        **({"outside_regions": unscorable.count} if unscorable.count else {}),  # a box did not fit them
        **model.thread_record(),
        finished=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        events=[e.__dict__ for e in result.events],
    )


class _RunFolder:
    """The files a run writes besides series.csv: run.json, the room kept aside for its last version,
    embeddings.f32 and the overlay video."""

    def __init__(self, out_dir: Path, series: SeriesWriter):
        self.out_dir, self.series = out_dir, series
        self.reserve = out_dir / ".run.json.reserve"
        self.stored: EmbeddingsWriter | None = None
        self.drawn: OverlayVideo | None = None
        self.history: DrawingHistory | None = None  # the overlay's curves: the last seconds of every series

    def open(self, begun: RunRecord, source: FrameSource, watch: Watcher, store_embeddings: bool, overlay) -> None:
        begun.write(self.out_dir)
        # room for the final run.json kept aside: on a disk the run fills, freeing it lets run.json say so
        self.reserve.write_bytes(bytes(RUN_META_RESERVE))
        if store_embeddings:
            self.stored = EmbeddingsWriter(
                self.out_dir / EMBEDDINGS, len(watch.regions), watch.model.manifest["embed_dim"]
            )
        if overlay is not None:
            self.drawn, self.history = OverlayVideo(overlay, source.rate_hz), DrawingHistory(source.rate_hz)

    def write(self, sample: SampledFrame, watch: Watcher) -> None:
        """One sample, in every file (called uninterrupted)."""
        if self.stored is not None:  # first: the embeddings never hold fewer samples than series.csv
            self.stored.write(watch.last_frame_embeddings())
        self.series.write_frame(_rows(sample.t, watch))
        if self.drawn is not None and self.history is not None:
            self.drawn.write(draw_overlay(sample.image, self.history.add(sample.t, watch)))

    def close(self, result: RunResult) -> None:
        """Closes the files (again, harmlessly, where a signal restarted the clean-up)."""
        try:
            self.series.close()  # flushes: on a full disk this fails too, and run.json still tells why
        except OSError as exc:
            result.status, result.error = "error", result.error or f"cannot finish {self.series.path}: {exc}"
        if self.drawn is not None:
            self.drawn.close()
        if self.stored is not None:
            self.stored.close()

    def write_run_json(self, record: RunRecord) -> None:
        self.reserve.unlink(missing_ok=True)
        record.write(self.out_dir)


def detect_in_video(
    model: Model,
    recognizer: Recognizer,
    source: FrameSource,
    out_dir: str | Path | None = None,
    timeout_s: float | None = None,
    on_event: Callable[[Event], None] | None = None,
    overwrite: bool = False,
) -> RunResult:
    """Scores the video until the recogniser fires (the result's events: recognizer.detected_at may be set
    for a frame a signal kept from series.csv), it ends, or the timeout;
    the series is kept in out_dir where one is given (replacing a run there only where `overwrite`)."""
    with tempfile.TemporaryDirectory(prefix="cookstate-detect-") as scratch:
        return record_series(
            model,
            source,
            [],
            [],
            out_dir or scratch,
            window=recognizer.window,
            recognizers=[recognizer],
            on_event=on_event,
            stop_when_detected=True,
            timeout_s=timeout_s,
            overwrite=overwrite,
            store_embeddings=out_dir is not None,
        )


def score_images(
    model: Model, paths: Iterable[str | Path], regions: Sequence[Region] | None, prompts: Sequence[str | PromptPair]
):
    """Yields (path, FrameScores or None, error message or None) per image; a bad image does not stop the rest."""
    from ..frames.sources import read_image

    if regions:
        Watcher(model, regions=regions, prompts=prompts)  # its checks (unique region names, known prompts) ...
    else:
        model.prompt_matrix(prompts)  # ... fail once, before the first image, not once per image
    for path in paths:
        try:
            image = read_image(path)
            yield path, model.score(image, regions, prompts), None
        except CookstateError as exc:
            yield path, None, f"{path}: {exc}" if str(path) not in str(exc) else str(exc)
