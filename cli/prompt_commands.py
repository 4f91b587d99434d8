"""The commands over prompts on stored runs: select (rank prompts by LA slope) and rescore (score new ones
without the video or the image encoder)."""

from __future__ import annotations

import sys
from pathlib import Path

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.frames.ticks import DEFAULT_RATE_HZ

from .common import (
    COUNT,
    WINDOW,
    add_model_args,
    given_prompts,
    load_model,
    open_given_source,
    parse_regions,
    print_json,
    read_table,
    refuse_unused,
    video_args,
    video_flags,
)


def _candidate_prompts(args, text) -> list:
    """--prompt names, every pair of --prompts files, and --positive/--negative pairs, in that order."""
    from cookstate.runtime.stored.rescore import candidates_from_files
    from cookstate.runtime.towers.prompts import unique_prompts

    prompts = [*(args.prompt or []), *candidates_from_files(args.prompts or [])]
    positives, negatives = args.positive or [], args.negative or []
    if len(positives) != len(negatives):
        raise CookstateError("give --positive and --negative in pairs (one --negative per --positive)")
    return unique_prompts(prompts + [text.adhoc_pair(p, n) for p, n in zip(positives, negatives)])


def _text_side(args, runs):
    """The text side of the model that encoded the stored runs (--model, else the first run's model_dir)."""
    from cookstate.runtime.stored.rescore import text_side_of

    return text_side_of(runs, args.model, threads=args.threads)


def _say_text_tower(text) -> None:
    if text.sentences_embedded:
        tower = text.text_encoder
        print(
            f"cookstate: embedded {text.sentences_embedded} new sentences with the {tower.precision} text tower in "
            f"{text.text_tower_s:.2f} s ({1000 * text.text_tower_s / text.sentences_embedded:.0f} ms per sentence, "
            "its loading included); "
            + (f"kept in the sentence cache {text.cache.path}" if text.cache.usable else "the sentence cache is off"),
            file=sys.stderr,
        )
    if text.sentences_from_cache:
        print(
            f"cookstate: {text.sentences_from_cache} sentences from the sentence cache {text.cache.path}",
            file=sys.stderr,
        )


def _slope(value: float) -> str:
    """Four significant digits at any scale: a slope of -1.46e-7 is not `-0.000000`."""
    return f"{value:+.3e}"


def _print_ranking(rows: list[dict], semantic, references: list[str], sentences: dict[str, str], hidden: int) -> None:
    """`sentences`: each prompt's positive sentence, shown for sentences given directly (not adhoc:<hash>)."""
    from cookstate.runtime.towers.prompts import shown_prompt

    if semantic is False:
        print("# random weights: slopes prove the machinery, not which prompt recognises the change")
    shown = {r["prompt"]: shown_prompt(r["prompt"], sentences.get(r["prompt"])) for r in rows}
    if any(r.get("text") == "int8 screen" for r in rows):
        print("# --text-int8: rows marked [int8 screen] were ranked by the int8 text tower only; the others by fp32")
    mark = {id(r): "  [int8 screen]" if r.get("text") == "int8 screen" else "" for r in rows}
    width = max([22, *(len(s) for s in shown.values())])
    if len(references) > 1:
        from cookstate.runtime.stored.rescore import run_labels

        labels = run_labels(references)
        print(f"# {len(references)} references: ranked by the worst slope across them (per second); the mean beside it")
        print(f"{'region':<12} {'prompt':<{width}} {'worst slope':>11} {'mean slope':>11}  worst on")
        for r in rows:
            best = "  <- best" if r["best"] else ""
            print(
                f"{r['region']:<12} {shown[r['prompt']]:<{width}} {_slope(r['slope']):>11} "
                f"{_slope(r['mean_slope']):>11}  {labels[r['worst']]}{best}{mark[id(r)]}"
            )
    else:
        print(f"{'region':<12} {'prompt':<{width}} {'LA slope /s':>11}")
        for r in rows:
            best = "  <- best" if r["best"] else ""
            print(f"{r['region']:<12} {shown[r['prompt']]:<{width}} {_slope(r['slope']):>11}{best}{mark[id(r)]}")
    if hidden:
        print(f"# {hidden} more rows not shown (--top)")


def cmd_select(args) -> int:
    inputs = [Path(str(i)) for i in args.inputs]
    if len(inputs) == 2 and (inputs[0] / "manifest.json").is_file():  # MODEL_DIR VIDEO: score first
        if args.out is None:
            raise CookstateError("select MODEL_DIR VIDEO needs --out DIR for the series it records")
        from cookstate.runtime.stored.recording import record_series

        if args.text_int8:
            raise CookstateError("--text-int8 screens candidates on stored runs; select MODEL_DIR VIDEO scores the "
                                 "video's prompts as they are: drop --text-int8")  # fmt: skip
        args.model_dir, args.video = inputs
        model = load_model(args)
        prompts = given_prompts(args, model) or model.prompt_names
        with open_given_source(args) as source:
            result = record_series(
                model,
                source,
                parse_regions(args.region),
                prompts,
                args.out,
                progress=sys.stderr.isatty(),
                overwrite=args.overwrite,
            )
        if result.status == "interrupted":
            return 130
        if result.status != "complete":
            raise CookstateError(result.error or f"scoring stopped ({result.status}); nothing ranked")
        inputs = [Path(args.out)]
        args.prompts = args.prompt = args.positive = None  # scored just now: rank that series as it is
    else:  # stored runs or a series: no frame is encoded, so the image encoder's flags would be ignored
        refuse_unused(
            [*video_flags(args), ("--region", args.region), ("--rate", args.rate != DEFAULT_RATE_HZ)],
            "select MODEL_DIR VIDEO, which encodes a video",
            f"{inputs[0]} is a stored run or series",
        )
    candidates = bool(args.prompts or args.prompt or args.positive or len(inputs) > 1)
    if args.text_int8 and not candidates:
        raise CookstateError(
            "--text-int8 screens candidate sentences on stored runs (--prompts FILE, --positive/--negative, or "
            f"several runs); {inputs[0]} is ranked by the series it holds: drop --text-int8"
        )
    if candidates:  # candidates on stored embeddings
        from cookstate.runtime.stored.embeddingfile import Embeddings
        from cookstate.runtime.stored.rescore import rank_candidates

        runs = [Embeddings.load(path) for path in inputs]
        text = _text_side(args, runs)
        prompts = _candidate_prompts(args, text) or text.prompt_names
        if args.text_int8:
            from cookstate.runtime.stored.rescore import screen_then_rank
            from cookstate.runtime.towers.scoring import TextSide

            screen = TextSide.open(text.folder, threads=args.threads, text_precision="int8")
            rows = screen_then_rank(runs, text, screen, prompts, top=args.top or 10)
            _say_text_tower(screen)
            confirmed = len({r["prompt"] for r in rows if r["text"] == "fp32"})
            print(
                f"cookstate: --text-int8: {confirmed} of {len({r['prompt'] for r in rows})} candidates ranked again "
                "with the fp32 text tower (the rest could not reach the top rows)",
                file=sys.stderr,
            )
        else:
            rows = rank_candidates(runs, text, prompts)
        references = [str(run.folder) for run in runs]  # the keys of each row's `slopes`
        _say_text_tower(text)
        semantic = text.semantic
        sentences = {p.name: p.positive for p in prompts if not isinstance(p, str)}
    else:
        from cookstate.runtime.stored.experiment import (
            rank_prompts,  # OpenCV and Pillow with it: not for candidates on stored runs
        )

        table = read_table(inputs[0])
        rows = rank_prompts(table)
        references = [str(inputs[0])]
        semantic = table.meta.get("semantic")
        sentences = {name: pair.get("positive") for name, pair in table.meta.get("prompts", {}).items()}
    hidden = max(0, len(rows) - args.top) if args.top else 0
    rows = rows[: args.top] if args.top else rows
    if args.json:
        # several references: `slopes` by reference (as given), `worst` the one that gave `slope`
        across = ("mean_slope", "slopes", "worst") if len(inputs) > 1 else ()  # one: its slope is the slope
        print_json(
            [
                {key: r[key] for key in ("region", "prompt", "slope", *across, "text") if key in r}
                | {"semantic": semantic}
                for r in rows
            ]
        )
    else:
        _print_ranking(rows, semantic, references, sentences, hidden)
    return 0


def _candidate_args(p) -> None:
    p.add_argument("--prompts", action="append", metavar="FILE.toml", help="candidate prompt sets (paper.toml's shape)")
    p.add_argument("--model", metavar="MODEL_DIR", help="default: the folder the stored run was encoded with")


def add_select(sub) -> None:
    p = sub.add_parser(
        "select",
        help="rank prompts by LA slope: RUN_DIR... [--prompts FILE] on stored embeddings, SERIES_CSV, "
        "or MODEL_DIR VIDEO --out DIR",
        description="Rank prompts by LA slope. --int8, --require-int8, --max-pixels, --region, --rate, --live, "
        "--topic, --out, --overwrite and --timeout apply to MODEL_DIR VIDEO only (it encodes the video); "
        "--prompts, --positive/--negative, --model and --text-int8 to stored runs. A flag that does nothing for "
        "the inputs given is refused.",
    )
    p.add_argument("inputs", nargs="+", metavar="RUN_DIR|SERIES_CSV|MODEL_DIR VIDEO")
    p.add_argument("--json", action="store_true")
    p.add_argument("--top", type=COUNT, metavar="K", help="show the K best rows only (default: every row)")
    _candidate_args(p)
    p.add_argument(
        "--text-int8",
        action="store_true",
        help="screen new candidates with the int8 text tower (export with --quantize int8; fewer CPU-ms a sentence, "
        "see benchmarks/lab.py), then rank the best again with fp32: per region the top K (--top, default 10) and "
        "every row that could still reach them are fp32's, the rest say 'int8 screen'. The int8 tower is checked "
        "on this CPU first; where it is not accurate here, fp32 ranks everything",
    )
    video_args(p, False)
    add_model_args(p)
    p.set_defaults(func=cmd_select, writes=("out", "folder"))


def cmd_rescore(args) -> int:
    from cookstate.runtime.stored.embeddingfile import Embeddings
    from cookstate.runtime.stored.rescore import rescore

    run = Embeddings.load(args.run_dir)
    text = _text_side(args, [run])
    prompts = _candidate_prompts(args, text)
    if not prompts:
        raise CookstateError("rescore needs --prompt CHANGE:STYLE, --prompts FILE.toml or --positive/--negative")
    path = rescore(run, text, prompts, args.out, window=args.window, overwrite=args.overwrite)
    _say_text_tower(text)
    print(f"wrote {path}: {len(run.t)} samples x {len(run.regions)} regions x {len(prompts)} prompts", file=sys.stderr)
    return 0


def add_rescore(sub) -> None:
    p = sub.add_parser("rescore", help="score new prompts on a stored run, without its video or the image encoder")
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--overwrite", action="store_true", help="replace the run --out holds already")
    p.add_argument("--window", type=WINDOW, help="SMA window (default: the stored run's)")
    _candidate_args(p)
    add_model_args(p, image_encoder=False)
    p.set_defaults(func=cmd_rescore, writes=("out", "folder"))
