"""``vihe sim ...``: simulation commands (ManiSkill3; needs the sim extra)."""

from __future__ import annotations

import argparse
import os

from vihe.cli.args import add_device, add_set, add_tasks, add_token_file, read_token
from vihe.sim.perturb import FACTORS
from vihe.sim.variations import INSTRUCTION_MODES


def _cmd_generate(args: argparse.Namespace) -> int:
    from vihe.sim.generate import GenerateOptions, generate

    summary = generate(
        args.tasks,
        args.episodes,
        args.out,
        seed=args.seed,
        workers=args.workers,
        options=GenerateOptions(image_size=args.image_size, frame_stride=args.frame_stride),
        perturb=args.perturb,
    )
    print("| task | episodes | seeds tried | expert success | expert s | render ms/frame | s/episode |")
    print("|---|---|---|---|---|---|---|")
    for task, s in summary.items():
        print(
            f"| {task} | {s['episodes']} | {s['seeds_tried']} | {s['expert_success']:.2f} | {s['expert_s_mean']} | "
            f"{s['render_ms_per_frame']} | {s['seconds_per_episode']} |"
        )
    if args.json:
        from vihe.io import write_json

        write_json(args.json, summary)
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from vihe.sim.evaluate import evaluate, format_table

    report = evaluate(
        args.policy,
        args.tasks,
        args.episodes,
        seed=args.seed,
        image_size=args.image_size,
        device=args.device,
        video_dir=args.video,
        max_keyframe_steps=args.max_keyframe_steps,
        overrides=args.set,
        oracle_frame=args.oracle_frame,
        token=read_token(args.token_file),
        workers=args.workers,
        instructions=args.instructions,
        perturb=args.perturb or (),
    )
    print(format_table(report))
    if args.json:
        from vihe.io import write_json

        write_json(args.json, report)
        print(f"wrote {args.json}")
    return 0


def task_listing() -> dict[str, dict]:
    """Every task of the suite: ``{task: {"variations": [instruction, ...], "paraphrases": [[...], ...],
    "held_out": [[...], ...]}}``, one entry per variation in variation order (a seed's variation:
    :func:`vihe.sim.variations.variation_of_seed`)."""
    from vihe.sim.maniskill import SUITE

    return {
        task: {
            "variations": [v.instruction for v in spec.task_variations],
            "paraphrases": [list(v.paraphrases) for v in spec.task_variations],
            "held_out": [list(v.held_out) for v in spec.task_variations],
        }
        for task, spec in SUITE.items()
    }


def _cmd_tasks(args: argparse.Namespace) -> int:
    listing = task_listing()
    if args.json:
        import json

        print(json.dumps(listing, indent=1))
        return 0
    for task, entry in listing.items():
        count = len(entry["variations"])
        print(f"{task} ({count} variation{'s' if count > 1 else ''})")
        for i, instruction in enumerate(entry["variations"]):
            print(f"  {i}: {instruction}")
    return 0


def add_sim_commands(sub) -> None:
    p = sub.add_parser("sim", help="simulation (ManiSkill3): generate demonstrations")
    simsub = p.add_subparsers(dest="sim_command", required=True)
    g = simsub.add_parser("generate", help="successful expert demonstrations as episodes the train command reads")
    add_tasks(g)
    g.add_argument("--episodes", type=int, required=True, help="successful demonstrations per task")
    g.add_argument("--out", required=True, help="dataset folder (OUT/<task>/episodes/episode<seed>)")
    g.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    g.add_argument("--workers", type=int, default=1, help="parallel processes")
    g.add_argument("--image-size", type=int, default=128)
    g.add_argument("--frame-stride", type=int, default=10, help="images every n-th frame besides the keyframes")
    g.add_argument("--json", help="also write the summary as JSON")
    g.add_argument(
        "--perturb",
        help="demonstrations in perturbed scenes (domain randomisation), as sim eval's --perturb: "
        "FACTOR[:LEVEL][,...] or 'all'; each seed draws its values, each episode records them",
    )
    g.set_defaults(func=_cmd_generate)
    t = simsub.add_parser("tasks", help="the tasks of the suite, their variations and instructions")
    t.add_argument("--json", action="store_true", help="print JSON: per task its variations' instructions")
    t.set_defaults(func=_cmd_tasks)
    e = simsub.add_parser("eval", help="closed-loop success per task: the oracle or a trained policy")
    e.add_argument(
        "--policy",
        required=True,
        help="'oracle' (expert keyframes through the executor), a run or checkpoint folder, pretrained[:<name>], "
        "or ws://HOST:PORT (a vihe serve policy server)",
    )
    add_tasks(e)
    e.add_argument("--episodes", type=int, default=25)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel processes (default: 1 per core)")
    e.add_argument(
        "--image-size",
        type=int,
        default=128,
        help="the cameras' resolution (default 128; a policy trained on demonstrations of another "
        "`vihe sim generate --image-size` sees best at theirs)",
    )
    add_device(e)
    e.add_argument("--json", help="also write the report as JSON")
    e.add_argument("--video", help="write one video per episode into this folder")
    e.add_argument(
        "--max-keyframe-steps", type=int, default=25, help="predicted keyposes per episode at most (default 25)"
    )
    e.add_argument(
        "--oracle-frame",
        choices=("object", "tcp"),
        default="object",
        help="the oracle's held-object keyframes: 'object' (default) puts the object where the "
        "expert had it, 'tcp' replays the expert's TCP poses verbatim",
    )
    e.add_argument(
        "--instructions",
        choices=INSTRUCTION_MODES,
        default="own",
        help="what each episode is told: 'own' (default) its variation's instruction, 'shuffled' another "
        "variation's of the same task, 'paraphrase' a held-out wording of its own (tasks with variations only)",
    )
    e.add_argument(
        "--perturb",
        help="perturb every episode, COLOSSEUM's factors: FACTOR[:LEVEL][,...] of "
        f"{', '.join(FACTORS)} (depth_noise:light|mid|heavy), or 'all'; values drawn from each seed",
    )
    add_set(e, help="policy config override for acting, e.g. inference_stages=1 (repeatable)")
    add_token_file(e, "with --policy ws://...: a file holding the server's token")
    e.set_defaults(func=_cmd_eval)
