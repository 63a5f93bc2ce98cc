"""The closed-loop pipeline end to end: demonstrations -> training -> success rates in simulation.

``vihe quickstart`` runs it small (2 tasks, a few demonstrations, a bounded training time);
``benchmarks/sim_policies.py`` runs it at benchmark size for several configurations.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

EVAL_SEED_OFFSET = 100_000
"""Evaluation seeds start here by default: far from the demonstration seeds (0, 1, ...)."""


@dataclass
class PipelineResult:
    run: Path
    demos: Path
    train_steps: int
    train_minutes: float
    report: dict
    report_path: Path
    videos: Path | None
    stages_png: Path | None


def train_on_demos(
    config_name: str,
    demos: Path,
    tasks: list[str],
    run: Path,
    *,
    steps: int,
    max_minutes: float | None,
    extra_overrides: list[str] | None = None,
    device: str | None = None,
    progress: bool = True,
):
    """Train ``config_name`` (a preset or JSON file) on the demonstrations of ``tasks`` under ``demos``."""
    from vihe.training.loop import load_training_config, train

    data = [demos / task for task in tasks]
    # The episodes declare the scene's workspace and cameras (SCENE_SETTINGS).
    config, _ = load_training_config(config_name, data, [f"training.save_every={steps}"] + list(extra_overrides or []))
    return train(config, data, run, steps, device=device, max_minutes=max_minutes, progress=progress)


def run_pipeline(
    out: str | Path,
    *,
    tasks: list[str],
    demos_per_task: int,
    train_minutes: float,
    eval_episodes: int,
    config: str = "cpu-small",
    max_steps: int = 800,
    workers: int = 2,
    eval_seed: int = EVAL_SEED_OFFSET,
    videos: bool = True,
    device: str | None = None,
    max_keyframe_steps: int = 25,
    log=print,
) -> PipelineResult:
    """Generate (resumable), train ``max_steps`` steps (stopping early after ``train_minutes``),
    evaluate ``eval_episodes`` per task on seeds from ``eval_seed``."""
    from vihe.io import write_json
    from vihe.sim.evaluate import format_table
    from vihe.sim.generate import generate
    from vihe.sim.maniskill import task_spec

    for task in tasks:
        task_spec(task)
    out = Path(out)
    demos = out / "demos"
    log(f"[1/4] expert demonstrations: {demos_per_task} per task of {', '.join(tasks)} -> {demos}")
    summary = generate(tasks, demos_per_task, demos, workers=workers)
    for task, s in summary.items():
        log(f"      {task}: {s['episodes']} demos from {s['seeds_tried']} seeds ({s['seconds_per_episode']} s each)")
    run = out / time.strftime("run-%Y%m%d-%H%M%S")
    log(f"[2/4] training {config} for {max_steps} steps (at most {train_minutes:g} min) -> {run}")
    trained = train_on_demos(config, demos, tasks, run, steps=max_steps, max_minutes=train_minutes, device=device)
    log(f"      {trained.steps} steps in {trained.seconds / 60:.1f} min ({trained.samples_per_second:.1f} samples/s)")
    stages_png = _stage_pictures(run, demos / tasks[0], device, log)
    video_dir = out / "videos" if videos else None
    log(
        f"[4/4] closed-loop evaluation: {eval_episodes} episodes per task, seeds "
        f"{eval_seed}..{eval_seed + eval_episodes - 1}"
    )
    report = _closed_loop(str(run), tasks, eval_episodes, eval_seed, device, video_dir, max_keyframe_steps)
    report.update(
        train_steps=trained.steps,
        train_minutes=round(trained.seconds / 60, 2),
        config=config,
        demos_per_task=demos_per_task,
    )
    report_path = run / "sim_eval.json"
    write_json(report_path, report)
    log(format_table(report))
    return PipelineResult(run, demos, trained.steps, trained.seconds / 60, report, report_path, video_dir, stages_png)


def evaluate_shipped(
    out: str | Path,
    tasks: list[str],
    episodes: int,
    *,
    eval_seed: int = EVAL_SEED_OFFSET,
    videos: bool = True,
    device: str | None = None,
    max_keyframe_steps: int = 12,
    log=print,
) -> dict | None:
    """Closed-loop success of the shipped VIHE policy (``pretrained``) on ``episodes`` unseen
    seeds per task, with videos in ``out/shipped_videos``; None when this install ships none."""
    from vihe.checkpoint import DEFAULT_PRETRAINED, available_pretrained
    from vihe.io import write_json
    from vihe.sim.evaluate import format_table

    if DEFAULT_PRETRAINED not in available_pretrained():
        log("[0/4] no shipped policy in this installation; skipping its evaluation")
        return None
    out = Path(out)
    video_dir = out / "shipped_videos" if videos else None
    log(f"[0/4] the shipped policy (pretrained) on {episodes} unseen seeds per task from {eval_seed}")
    report = _closed_loop("pretrained", tasks, episodes, eval_seed, device, video_dir, max_keyframe_steps)
    report["videos"] = str(video_dir) if video_dir else None
    write_json(out / "shipped_eval.json", report)
    log(format_table(report))
    return report


def _closed_loop(policy, tasks, episodes, seed, device, video_dir, max_keyframe_steps) -> dict:
    """:func:`vihe.sim.evaluate.evaluate` with the quickstart's video folder (None: no videos)."""
    from vihe.sim.evaluate import evaluate

    return evaluate(
        policy,
        tasks,
        episodes,
        seed=seed,
        device=device,
        video_dir=str(video_dir) if video_dir else None,
        max_keyframe_steps=max_keyframe_steps,
    )


def _stage_pictures(run: Path, task_demos: Path, device: str | None, log) -> Path | None:
    """The three stages' views with heatmaps on the first demonstration's first frame."""
    from vihe.data.episodes import find_episodes
    from vihe.evaluation.prediction_sheet import prediction_sheet
    from vihe.policies.vihe.policy import VIHEPolicy

    log("[3/4] stage pictures")
    episode = find_episodes(task_demos)[0]
    policy = VIHEPolicy.from_pretrained(run, device=device)
    out = run / "stages.png"
    prediction_sheet(policy, episode, frame=0).save(out)
    return out
