"""The model folder's commands: export one (torch), add prompt sets to it (torch-free), score images with it."""

from __future__ import annotations

import argparse
import sys

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.limits import DEFAULT_THREADS

from .common import THREADS, add_model_args, given_prompts, load_model, number_type, parse_regions, print_json


def cmd_export(args) -> int:
    try:
        from cookstate.export.exporter import export_model
    except ImportError as exc:
        raise CookstateError(f"export needs the exporter's extras ({exc}): pip install 'cookstate[export]'") from None
    pretrained = None if args.pretrained in (None, "none") else args.pretrained
    if args.pretrained is None and args.checkpoint is None:
        pretrained = "openai"
    export_model(
        args.model,
        args.out,
        pretrained=pretrained,
        checkpoint=args.checkpoint,
        pretrained_config=args.pretrained_config,
        prompts_file=args.prompts,
        quantize=args.quantize,
        text_encoder=args.text_encoder,
        overwrite=args.overwrite,
        model_config=args.model_config,
        check_images=args.check_image or (),
        log=lambda m: print(m, file=sys.stderr),
        seed=args.seed,
    )
    return 0


def add_export(sub) -> None:
    p = sub.add_parser("export", help="open_clip model -> ONNX model folder (dev machine, needs torch)")
    p.add_argument("--model", default="ViT-B-32", help="open_clip architecture (default ViT-B-32)")
    p.add_argument(
        "--model-config",
        metavar="JSON",
        help="open_clip config of an architecture open_clip lacks; the model is named after the file",
    )
    weights = p.add_mutually_exclusive_group()
    weights.add_argument(
        "--pretrained", metavar="TAG", help="open_clip tag (default openai), or 'none' for random weights"
    )
    weights.add_argument("--checkpoint", metavar="FILE", help="local open_clip state dict (.pt, .bin, .safetensors)")
    p.add_argument(
        "--pretrained-config",
        metavar="TAG|FILE.json",
        help="preprocessing (and QuickGELU) of the tag the --checkpoint was trained as, from open_clip's own "
        "table (no download), or a JSON file of open_clip preprocess keys",
    )
    p.add_argument(
        "--seed",
        type=number_type("a whole number ≥ 0", integer=True, minimum=0),
        help="seed of random weights (--pretrained none; default 0): one command exports one model_id",
    )
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--prompts", metavar="FILE", help="TOML prompt sets (default: the paper's)")
    p.add_argument("--quantize", choices=["int8"])
    p.add_argument(
        "--text-encoder",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also export the text tower, so the robot can embed new sentences (default on)",
    )
    p.add_argument(
        "--check-image", action="append", metavar="FILE", help="photograph for the ONNX-vs-torch check (repeatable)"
    )
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_export, writes=("out", "folder"))


def cmd_score(args) -> int:
    from cookstate.runtime.stored.recording import score_images

    model = load_model(args)
    prompts = given_prompts(args, model)
    regions = parse_regions(args.region) or None
    failures = 0
    for path, scores, error in score_images(model, args.images, regions, prompts):
        if error is not None:
            failures += 1
            print(f"cookstate: error: {error}", file=sys.stderr)
            continue
        for record in scores.records():
            record = {"image": str(path), **record, "semantic": model.semantic, "encoder": model.encoder.precision}
            if args.json:
                print_json(record)
            else:
                print(
                    f"{record['image']}  {record['region']:<10} {record['prompt']:<18} p_pos={record['p_pos']:.4f}  "
                    f"cos_pos={record['cos_pos']:+.4f} cos_neg={record['cos_neg']:+.4f}"
                )
    return 1 if failures else 0


def add_score(sub) -> None:
    p = sub.add_parser("score", help="P(positive) of images")
    p.add_argument("model_dir")
    p.add_argument("images", nargs="+")
    p.add_argument("--region", action="append", metavar="NAME=x,y,w,h")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    add_model_args(p)
    p.set_defaults(func=cmd_score)


def cmd_embed(args) -> int:
    from cookstate.runtime.towers.addprompts import embed_prompt_file

    for change in embed_prompt_file(args.model_dir, args.prompts, threads=args.threads):
        print(f"embedded {change} into {args.model_dir}", file=sys.stderr)
    return 0


def add_embed(sub) -> None:
    p = sub.add_parser("embed", help="add prompt sets to a model folder, torch-free")
    p.add_argument("model_dir")
    p.add_argument("--prompts", required=True, metavar="FILE")
    p.add_argument("--threads", type=THREADS, default=DEFAULT_THREADS, help="text tower threads (default auto)")
    p.set_defaults(func=cmd_embed, writes=("model_dir", "folder"))
