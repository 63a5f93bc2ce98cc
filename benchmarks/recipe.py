"""The CPU training recipe, end to end and resumable: expert demonstrations of the ManiSkill suite
-> one multi-task policy -> closed-loop success per task on unseen seeds.

    .venv/bin/python -m benchmarks.recipe [--config cpu-small|rvt-small] [--tasks ...] [--demos 20] \
        [--steps 4000] [--max-minutes 110] [--episodes 25] [--eval-seed 100000] [--out outputs/recipe] \
        [--json benchmarks/results/recipe_<config>.json] [--checkpoints 1000 2000 ...] \
        [--perturb FACTORS --perturbed-demos 40 --perturbed-seed 50000]

Every stage resumes where it stopped: demonstrations (``attempts.json`` per task), training
(``--resume`` of the run folder up to ``--steps``; ``--max-minutes`` guards one sitting), and
evaluation (each task's result is written as soon as it is done and skipped when rerun). Seeds
are fixed: demonstrations from seed 0 up, evaluation from ``--eval-seed`` (far from them).
``--checkpoints`` also evaluates earlier saved steps (the learning curve), each saved as it ends.
Each evaluation records its checkpoint, so ``scripts/ship.py RESULTS --name NAME`` can ship it.

``--perturb FACTORS`` (``vihe sim generate --perturb``'s text, e.g. ``all``) adds domain
randomisation: ``--perturbed-demos`` more demonstrations per task in scenes perturbed by their seeds
(from ``--perturbed-seed``, away from the plain ones and from every evaluation's), in their own
folder ``demos-perturbed-<factors>-from<seed>``; the policy trains on both folders.
"""

from __future__ import annotations

import argparse
import json
import shlex
import time
from pathlib import Path

from benchmarks.common import REPO, markdown_table, write_json
from benchmarks.episode_traces import split_traces
from vihe.sim.maniskill import TASKS


def train_run(
    config: str,
    demos: list[Path],
    tasks: list[str],
    run: Path,
    steps: int,
    minutes: float,
    save_every: int,
    settings: list[str],
    keep_every: int = 0,
):
    """Train (or resume) ``run`` up to ``steps`` on the ``tasks`` of every folder of ``demos``;
    returns the training summary's figures."""
    from vihe.training.loop import load_training_config, train

    data = [folder / t for folder in demos for t in tasks]
    overrides = [f"training.save_every={save_every}", *settings]
    config_obj, _ = load_training_config(config, data, overrides)
    resume = (run / "latest").is_file()
    summary = train(config_obj, data, run, steps, resume=resume, max_minutes=minutes, keep_every=keep_every)
    return {"steps": summary.steps, "minutes": round(summary.seconds / 60, 2), "resumed": resume}


def checkpoint_step(run: Path, step: int | None) -> tuple[Path, int]:
    """The checkpoint folder of ``step`` (None: the latest) and its step."""
    from vihe.checkpoint import resolve_checkpoint

    if step is None:
        ckpt = resolve_checkpoint(run)
        return ckpt, int(ckpt.name.rsplit("_", 1)[-1])
    ckpt = run / "checkpoints" / f"step_{step:07d}"
    if not ckpt.is_dir():
        have = sorted(p.name for p in (run / "checkpoints").iterdir())
        raise SystemExit(f"{run}: no checkpoint at step {step} (have: {', '.join(have)})")
    return ckpt, step


def _evaluate_one(ckpt: str, task: str, episodes: int, seed: int, max_steps: int, act_set: list[str], threads: int):
    import torch

    from vihe.sim.evaluate import evaluate

    torch.set_num_threads(threads)
    report = evaluate(ckpt, [task], episodes, seed=seed, overrides=act_set, max_keyframe_steps=max_steps)
    return task, report["tasks"][task]


def evaluate_tasks(ckpt: str, tasks: list[str], args, workers: int):
    """Yield ``(task, entry)`` as each task's evaluation finishes; ``workers`` processes, one task
    each, one torch thread each (two 2-thread processes on 2 cores run slower than one)."""
    jobs = [(ckpt, t, args.episodes, args.eval_seed, args.max_keyframe_steps, args.act_set) for t in tasks]
    if workers <= 1 or len(tasks) <= 1:
        for job in jobs:
            yield _evaluate_one(*job, threads=args.threads or torch_threads())
        return
    import multiprocessing as mp

    # terminate(), not a clean exit: a worker that ran ManiSkill's expert can hang in its
    # interpreter's teardown after its last result is in.
    pool = mp.get_context("spawn").Pool(workers)
    try:
        yield from pool.imap_unordered(_evaluate_job, [(*job, 1) for job in jobs])
    finally:
        pool.terminate()
        pool.join()


def _evaluate_job(job: tuple):
    return _evaluate_one(*job)


def torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def perturbed_folder(out: Path, perturb: str, seed: int) -> Path:
    """Where the demonstrations perturbed by ``perturb`` from ``seed`` go: one folder per set of
    factors and first seed (a recipe with other seeds never counts another's episodes)."""
    slug = "".join(c if c.isalnum() or c in "_-" else "+" for c in perturb.replace(":", "-"))
    return out / f"demos-perturbed-{slug}-from{seed}"


def reproduce_commands(protocol: dict, args, results: Path) -> dict:
    """The commands that remake a shipped policy: demonstrations + training, evaluation, shipping."""
    base = f"python -m benchmarks.recipe --config {protocol['config']}" + "".join(
        f" --set {shlex.quote(o)}" for o in protocol["set"]
    )
    base += f" --tasks {' '.join(protocol['tasks'])} --demos {protocol['demos']} --steps {protocol['steps']}"
    if "perturb" in protocol:
        base += (
            f" --perturb {shlex.quote(protocol['perturb'])} --perturbed-demos {protocol['perturbed_demos']}"
            f" --perturbed-seed {protocol['perturbed_seed']}"
        )
    return {
        "demonstrations_and_training": f"{base} --max-minutes {args.max_minutes:g} --train-only",
        "evaluation": f"{base} --skip-train --episodes {args.episodes}"
        + "".join(f" --act-set {shlex.quote(o)}" for o in args.act_set),
        "shipping": f"python scripts/ship.py {shlex.quote(str(results))} --name NAME",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="cpu-small")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--eval-tasks", nargs="+", help="evaluate only these of --tasks (e.g. the ablation subset)")
    parser.add_argument("--demos", type=int, default=20, help="demonstrations per task")
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--max-minutes", type=float, default=110.0, help="training time of one sitting")
    parser.add_argument("--save-every", type=int, default=500)
    parser.add_argument(
        "--keep-every", type=int, default=0, help="keep the checkpoints at multiples of this (learning curve)"
    )
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--eval-seed", type=int, default=100_000)
    parser.add_argument("--checkpoints", type=int, nargs="*", default=[], help="earlier steps to evaluate too")
    parser.add_argument(
        "--skip-latest",
        action="store_true",
        help="evaluate only --checkpoints, not the latest save (a run that --max-minutes stopped mid-schedule)",
    )
    parser.add_argument("--skip-train", action="store_true", help="evaluate what is saved")
    parser.add_argument(
        "--oracle", action="store_true", help="also run the expert and the oracle on the evaluation seeds"
    )
    parser.add_argument("--oracle-only", action="store_true", help="only the expert and the oracle (no training)")
    parser.add_argument("--train-only", action="store_true", help="stop after this training sitting")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config change for training (the recipe's)"
    )
    parser.add_argument(
        "--act-set", action="append", default=[], metavar="KEY=VALUE", help="config change for acting (ablations)"
    )
    parser.add_argument(
        "--max-keyframe-steps", type=int, default=15, help="keyposes a policy episode may take (demos: 3-12)"
    )
    parser.add_argument(
        "--perturb",
        default=None,
        help="also train on demonstrations in perturbed scenes ('all', ...)",
    )
    parser.add_argument("--perturbed-demos", type=int, default=None, help="per task (default --demos)")
    parser.add_argument("--perturbed-seed", type=int, default=50_000, help="first seed of the perturbed demonstrations")
    parser.add_argument("--workers", type=int, default=2, help="processes for demonstrations and evaluation")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", default=str(REPO / "outputs" / "recipe"))
    parser.add_argument("--json", default=None)
    parser.add_argument("--run-name", default=None, help="run folder under --out (default run-<config>)")
    args = parser.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    from vihe.sim.generate import generate

    out = Path(args.out)
    path = Path(args.json or REPO / "benchmarks" / "results" / f"recipe_{args.config}.json")
    results = json.loads(path.read_text()) if path.is_file() else {}
    protocol = {"config": args.config, "set": args.set, "tasks": args.tasks, "demos": args.demos, "steps": args.steps}
    if args.perturb:  # absent otherwise: the protocols recorded before perturbations still match
        from vihe.errors import VIHEError
        from vihe.sim.perturb import parse_perturbations

        try:  # a typo stops here, not after the plain demonstrations
            parse_perturbations(args.perturb)
        except VIHEError as exc:
            raise SystemExit(f"--perturb: {exc}") from None
        protocol.update(
            perturb=args.perturb,
            perturbed_demos=args.demos if args.perturbed_demos is None else args.perturbed_demos,
            perturbed_seed=args.perturbed_seed,
        )
    if results.get("protocol", protocol) != protocol:
        raise SystemExit(f"{path} holds another recipe ({results['protocol']}); pass another --json")
    results["protocol"] = protocol
    if not set(args.eval_tasks or []) <= set(args.tasks):
        raise SystemExit(f"--eval-tasks: {sorted(set(args.eval_tasks) - set(args.tasks))} not among --tasks")
    results.setdefault("evaluations", {})

    t0 = time.perf_counter()
    results["demos"] = generate(args.tasks, args.demos, out / "demos", workers=args.workers)
    folders = [out / "demos"]
    if args.perturb:
        folders.append(perturbed_folder(out, args.perturb, args.perturbed_seed))
        results["perturbed_demos"] = generate(
            args.tasks,
            protocol["perturbed_demos"],
            folders[-1],
            seed=args.perturbed_seed,
            workers=args.workers,
            perturb=args.perturb,
        )
    print(f"demonstrations ready in {time.perf_counter() - t0:.0f} s", flush=True)
    run = out / (args.run_name or f"run-{args.config}")
    if not (args.skip_train or args.oracle_only):
        trained = train_run(
            args.config,
            folders,
            args.tasks,
            run,
            args.steps,
            args.max_minutes,
            args.save_every,
            args.set,
            keep_every=args.keep_every,
        )
        results.setdefault("training", []).append(trained)
        write_json(path, results)
    if args.train_only:
        print(f"trained to step {trained['steps']} of {args.steps}; rerun to resume or evaluate")
        return
    steps = [*args.checkpoints] + ([] if args.skip_latest else [None]) + (["oracle"] if args.oracle else [])
    if args.oracle_only:
        steps = ["oracle"]
    final = None
    for step in steps:
        if step == "oracle":  # the expert and its keyframes replayed, on the same seeds
            ckpt, at, key = "oracle", "oracle", "oracle"
        else:
            ckpt, at = checkpoint_step(run, step)
            key = f"step_{at}" + "".join(f"+{o}" for o in args.act_set)
        done = results["evaluations"].setdefault(key, {"eval_seed": args.eval_seed, "episodes": args.episodes})
        done.setdefault("max_keyframe_steps", args.max_keyframe_steps)
        if step != "oracle":  # what scripts/ship.py copies, and the acting it writes into the shipped config
            done.update(checkpoint=str(Path(ckpt).resolve()), acting=list(args.act_set))
        seeds = (done["eval_seed"], done["episodes"], done["max_keyframe_steps"])
        if seeds != (args.eval_seed, args.episodes, args.max_keyframe_steps):
            raise SystemExit(f"{path}: {key} was evaluated on other seeds; pass another --json")
        todo = [t for t in args.eval_tasks or args.tasks if t not in done.get("tasks", {})]
        for task, entry in evaluate_tasks(str(ckpt), todo, args, workers=args.workers):
            done.setdefault("tasks", {})[task] = split_traces(path, key, task, entry)  # traces beside, gzipped
            write_json(path, results)  # each task as soon as it is done
        rows = [
            {"task": t, "success": f"{r['success']:.2f}", "episodes": r["episodes"], "causes": r.get("failure_causes")}
            for t, r in done["tasks"].items()
        ]
        done["mean"] = sum(r["success"] for r in done["tasks"].values()) / len(done["tasks"])
        write_json(path, results)
        print(f"\n{args.config} at step {at}:\n" + markdown_table(rows, list(rows[0])) + f"\nmean {done['mean']:.3f}")
        if step is None:
            final = (ckpt, at, done)
    if final is not None:
        results["reproduce"] = reproduce_commands(protocol, args, path)
        write_json(path, results)
        print(f"ship it with: {results['reproduce']['shipping']}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
