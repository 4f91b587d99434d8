"""The prompt lab's state, without the web: the stored runs a page shows, the sentences added to it, and every
number it shows computed by the functions the CLI calls (rescore.rescored_table, rescore.rank_candidates,
experiment.calibrate_table, Recognizer.detect and save), so the page and the commands never disagree.

lab = Lab(["corpus/a", "corpus/b"], out_dir="recognizers")
label = lab.add_pair("Boiling water", "Still water")
tables = lab.curves(label)                    # one SeriesTable per run: what `rescore` would write
result = lab.moment(label, "contents", 41.3)  # threshold (`calibrate --at 41.3`), detections, Diffs
lab.save(label, "contents", 41.3, "boil.json")
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.files import check_number
from cookstate.runtime.base.limits import DEFAULT_THREADS
from cookstate.runtime.frames.identity import source_changed
from cookstate.runtime.method.recognizer import Recognizer, series_rate_warning
from cookstate.runtime.method.timeseries import DEFAULT_WINDOW, SeriesTable, check_window, first_full_sample
from cookstate.runtime.stored.embeddingfile import Embeddings
from cookstate.runtime.stored.experiment import calibrate_table
from cookstate.runtime.stored.rescore import (
    candidates_from_files,
    check_distinct_runs,
    common_regions,
    rank_candidates,
    rescored_table,
    run_labels,
    text_side_of,
)
from cookstate.runtime.stored.seriescsv import read_series
from cookstate.runtime.towers.manifest import RANDOM_WEIGHTS_WARNING
from cookstate.runtime.towers.prompts import PromptPair, shown_prompt
from cookstate.runtime.towers.texttower import sentence_cut_warnings

from .labtune import LabTuner
from .pageterms import in_page_terms

MAX_SENTENCE = 1000  # characters; the text tower reads 77 tokens at most anyway
MAX_PAIRS = 500  # sentence pairs one lab holds (each keeps its scores on every run)
CACHED_CURVES = 64  # pairs whose rescored tables stay in memory


@dataclass
class Moment:
    """A threshold read at the annotated time on the reference, and what it detects on every run."""

    recognizer: Recognizer
    warnings: list[str]
    detections: list[dict]  # per run: run, detected (s or None), annotated (given or None), diff


class Lab:
    def __init__(
        self,
        run_dirs: Sequence[str | Path],
        out_dir: str | Path,
        model_dir: str | Path | None = None,
        prompts_files: Sequence[str | Path] = (),
        window: int = DEFAULT_WINDOW,
        threads: int | str = DEFAULT_THREADS,
    ):
        if not run_dirs:
            raise CookstateError("lab needs at least one stored run (a folder from `cookstate run` or `encode`)")
        self.runs = [Embeddings.load(folder) for folder in run_dirs]
        check_distinct_runs(self.runs)  # select's rules: one run given twice, no region in common, are refused
        self.common_regions = common_regions(self.runs)
        folders = [str(run.folder.absolute()) for run in self.runs]
        labels = run_labels(folders)
        self.names = [labels[folder] for folder in folders]
        self.text = text_side_of(self.runs, model_dir, threads=threads)
        for run in self.runs:  # every run scored with this model's sentences, refused now rather than on a click
            run.check_model(self.text.model_id, str(self.text.folder))
        self.stored = [read_series(run.folder) for run in self.runs]  # the runs' own series: the frames' debug view
        self.window = check_window(window, "--window")  # calibrate's default, not a run's: the same threshold
        self.out_dir = Path(out_dir)
        self.candidates = candidates_from_files(prompts_files)
        self.pairs: dict[str, str | PromptPair] = {}
        self.added: list[str] = []  # labels of the pairs added on the page, in that order (Tune weighs them)
        for pair in self.candidates:
            self.pairs[pair.name] = pair
        self.stored_prompts = self._stored_prompts()
        for label in self.stored_prompts:
            self.pairs.setdefault(label, self._stored_pair(label))
        self._curves: OrderedDict[tuple[str, int], list[SeriesTable]] = OrderedDict()
        self._lock = threading.RLock()
        self._sources: dict[int, tuple[str | None, str | None]] = {}
        self.last_text_tower_s = 0.0  # of the last add_pair: the page shows it
        # ranked now: a candidates file the model refuses (a set's name with other sentences) fails before serving
        self._ranking = rank_candidates(self.runs, self.text, self.candidates) if self.candidates else []
        self.tuner = LabTuner(self)

    def _stored_prompts(self) -> list[str]:
        """The prompts every run scored when it was recorded, in the first run's order: the page shows them at load."""
        labels = [label for _, label in self.stored[0].series]
        return [p for p in dict.fromkeys(labels) if all(p in {k for _, k in table.series} for table in self.stored)]

    def _stored_pair(self, label: str) -> str | PromptPair:
        sentences = self.runs[0].meta.get("prompts", {}).get(label) or {}
        if sentences.get("positive") and sentences.get("negative"):
            return PromptPair(label, sentences["positive"], sentences["negative"])
        return label

    # -- what the page shows first -------------------------------------------------------------------
    @property
    def semantic(self) -> bool:
        return self.text.semantic

    @property
    def warning(self) -> str | None:
        return None if self.text.semantic else RANDOM_WEIGHTS_WARNING

    def regions(self) -> list[str]:
        """The regions every run has, in the first run's order (rescore.common_regions, as `select`)."""
        return list(self.common_regions)

    def ranking(self) -> list[dict]:
        """`select RUNS... --prompts FILE`'s rows: LA slope across every run, worst first decides."""
        return [dict(row) for row in self._ranking]

    def shown(self, label: str) -> str:
        pair = self.pair(label)
        return shown_prompt(label, pair.positive if isinstance(pair, PromptPair) else None)

    def sentences(self, label: str) -> dict:
        """Both sentences of a prompt (None where the lab knows only its name), for the page to show in full,
        and what the text tower cuts of them (`cut`: the warnings `rescore` prints, said on the page)."""
        pair = self.pair(label)
        if isinstance(pair, PromptPair):
            cut = sentence_cut_warnings(self.text.manifest, [pair.positive, pair.negative])
            return {"positive": pair.positive, "negative": pair.negative, "cut": cut}
        return {"positive": None, "negative": None, "cut": []}

    # -- sentences -----------------------------------------------------------------------------------
    def add_pair(self, positive: object, negative: object) -> str:
        """A new positive/negative pair, embedded by the text tower now; its label (adhoc:<hash>)."""
        for role, sentence in (("positive", positive), ("negative", negative)):
            if not isinstance(sentence, str) or not sentence.strip():
                raise CookstateError(f"the {role} sentence is empty")
            if len(sentence) > MAX_SENTENCE:
                raise CookstateError(f"the {role} sentence is {len(sentence)} characters; at most {MAX_SENTENCE}")
        assert isinstance(positive, str) and isinstance(negative, str)  # checked above; for the type checker
        with self._lock:
            pair = PromptPair.adhoc(positive, negative)
            if pair.name not in self.pairs and len(self.pairs) >= MAX_PAIRS:
                raise CookstateError(f"this lab holds {MAX_PAIRS} sentence pairs already; restart it for more")
            before = self.text.text_tower_s
            self.text.adhoc_pair(positive, negative)
            self.last_text_tower_s = self.text.text_tower_s - before
            if pair.name not in self.pairs:
                self.added.append(pair.name)
            self.pairs[pair.name] = pair
            return pair.name

    def pair(self, label: str) -> str | PromptPair:
        try:
            return self.pairs[label]
        except (KeyError, TypeError):
            raise CookstateError(f"no prompt {label!r} in this lab; add its sentences first") from None

    def curves(self, label: str, window: int | None = None) -> list[SeriesTable]:
        """Per run, the series `rescore RUN --positive ... --negative ... --window W` writes (P(positive) and
        SMA); W the lab's window where none is given."""
        pair = self.pair(label)
        window = self.window if window is None else check_window(window, "the SMA window")
        key = (label, window)
        with self._lock:
            tables = self._curves.get(key)
            if tables is None:
                tables = [rescored_table(run, self.text, [pair], window) for run in self.runs]
                self._curves[key] = tables
                while len(self._curves) > CACHED_CURVES:
                    self._curves.popitem(last=False)
            self._curves.move_to_end(key)
            return tables

    # -- the moment ----------------------------------------------------------------------------------
    def run_index(self, run: object) -> int:
        """A run by its index in the list given, never by a path."""
        if isinstance(run, bool) or not isinstance(run, int) or not 0 <= run < len(self.runs):
            raise CookstateError(f"no run {run!r}: give an index from 0 to {len(self.runs) - 1}")
        return run

    def moment(
        self,
        label: str,
        region: str,
        at: float,
        reference: int = 0,
        annotated: dict[int, float] | None = None,
        window: int | None = None,
        full_window: bool = True,
    ) -> Moment:
        """`calibrate REFERENCE --at AT --region REGION --prompt LABEL --window W [--no-full-window]` on the
        rescored reference, and the first crossing on every run, with the signed Diff (detected - annotated)
        where that run's annotated time is given."""
        reference = self.run_index(reference)
        at = check_number(at, "the annotated time")
        if region not in self.common_regions:
            raise CookstateError(f"no region {region!r} in every run; they have {', '.join(self.common_regions)}")
        window = self.window if window is None else check_window(window, "the SMA window")
        tables = self.curves(label, window)
        recognizer, warnings = calibrate_table(tables[reference], at, region, label, window, full_window=full_window)
        detections = []
        for index, table in enumerate(tables):
            rate = series_rate_warning(recognizer, table)  # as `detect RECOGNIZER RUN` warns of that run
            if rate is not None and index != reference:
                warnings.append(rate)
            series = table.get(region, label)
            detected = recognizer.detect(series.t, series.p_pos)
            first = first_full_sample(recognizer.window, recognizer.discrete, recognizer.full_window)
            given = at if index == reference else (annotated or {}).get(index)
            if given is not None:
                given = check_number(given, f"the annotated time of {self.names[index]}")
            detections.append(
                {
                    "run": index,
                    "name": self.names[index],
                    "detected": detected,
                    "annotated": given,
                    "diff": None if given is None or detected is None else detected - given,
                    # fired at the first sample that may fire: the SMA starts at or above the threshold there
                    "at_first_sample": first < len(series.t) and detected == float(series.t[first]),
                }
            )
        for run in self.runs:  # read at start and kept: the numbers stand, but the page should not hide it
            if not run.folder.is_dir():
                warnings.append(f"the stored run {run.folder} no longer exists: its curves are the ones read at start")
        return Moment(recognizer, [in_page_terms(w) for w in warnings], detections)

    def save(
        self,
        label: str,
        region: str,
        at: float,
        name: object,
        reference: int = 0,
        overwrite: bool = False,
        window: int | None = None,
        full_window: bool = True,
    ) -> Path:
        """The recogniser `calibrate` writes for the same inputs, byte for byte, at out_dir/name."""
        path = output_path(self.out_dir, name)
        recognizer = self.moment(label, region, at, reference, window=window, full_window=full_window).recognizer
        return self._write(recognizer, path, name, overwrite)

    def save_tuned(self, number: int, name: object, overwrite: bool = False) -> Path:
        """The ensemble of tune `number` (the last), as `cookstate tune --out` writes it, at out_dir/name."""
        path = output_path(self.out_dir, name)
        return self._write(self.tuner.recognizer(number), path, name, overwrite)

    def _write(self, recognizer: Recognizer, path: Path, name: object, overwrite: bool) -> Path:
        try:
            recognizer.save(path, overwrite=overwrite)  # exists-or-not decided by the write itself, atomically
        except FileExistsError:
            raise FileExistsError(f"{name} exists in {self.out_dir}; tick overwrite to replace it") from None
        except OSError as exc:
            raise CookstateError(f"cannot write {path}: {exc.strerror or exc}") from None
        return path

    # -- frames --------------------------------------------------------------------------------------
    def recording(self, index: int) -> tuple[str | None, str | None]:
        """The recording a run names and why it cannot be shown (None where it can), checked once per run. The
        check may hash the whole video (where only its mtime moved): that runs outside the page's lock, so the
        page's other requests are answered meanwhile; two first asks may both check, and agree."""
        index = self.run_index(index)
        with self._lock:
            known = self._sources.get(index)
        if known is None:
            meta = self.runs[index].meta
            path = (meta.get("source_file") or {}).get("path") or meta.get("video")
            if path is None:
                known = (None, f"{self.runs[index].folder}'s run.json names no recording")
            else:
                changed = source_changed(meta.get("source_file"), path)
                known = (path, None if changed is None else f"{path}: {changed}")
            with self._lock:
                known = self._sources.setdefault(index, known)
        return known

    def frame(self, index: int, t: float, label: str | None = None, region: str | None = None, window=None):
        """The debug view at time t of the run's frame, as `plot` and `run --overlay` draw it, with the page's
        own series drawn: prompt `label` on `region` as the page scored it (the run's stored scores are other
        data); the frame with its regions' boxes alone where no prompt is given. CookstateError where the
        recording cannot be shown."""
        from cookstate.runtime.frames.sources import frame_at
        from cookstate.runtime.view.debugview import draw_overlay, drawing_of_series

        path, why_not = self.recording(index)
        if why_not is not None or path is None:
            raise CookstateError(why_not or "no recording")
        t = check_number(t, "the frame time")
        meta = self.runs[index].meta
        image = frame_at(path, t, topic=meta.get("topic"), rate_hz=self.runs[index].rate_hz)
        if image is None:
            raise CookstateError(f"{path} has no frame at t={t:g} s")
        at = max(t, float(self.runs[index].t[0]))
        if label is None:
            return draw_overlay(image, drawing_of_series(self.stored[index], at, keys=[]))
        if region not in self.common_regions:
            raise CookstateError(f"no region {region!r} in every run; they have {', '.join(self.common_regions)}")
        table = self.curves(label, window)[index]  # the strip follows its values, as the page's charts do
        return draw_overlay(image, drawing_of_series(table, at, keys=[(region, label)], y_range=None))


def output_path(out_dir: Path, name: object) -> Path:
    """out_dir/name for a name a page sent: a relative path of plain parts ending .json, that stays under
    out_dir once every link is followed; anything else is refused, so no request writes elsewhere."""
    if not isinstance(name, str) or not name or len(name) > 255 or "\0" in name:
        raise CookstateError("give the recogniser a file name (up to 255 characters) ending .json")
    parts = Path(name).parts
    if Path(name).is_absolute() or not parts or any(p in ("..", ".") for p in parts) or "\\" in name:
        raise CookstateError(f"{name!r} is not a plain path inside the output folder")
    if not name.endswith(".json"):
        raise CookstateError(f"{name!r}: a recogniser file's name ends .json")
    root = out_dir.resolve()
    path = (root / name).resolve()
    if path.parent != root and root not in path.parents:
        raise CookstateError(f"{name!r} leads out of the output folder {out_dir}")
    if path.is_dir():
        raise CookstateError(f"{name!r} is a folder in {out_dir}")
    return out_dir / name  # as given, not resolved: the file's model_dir is written relative to this folder
