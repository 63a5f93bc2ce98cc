"""The offline quickstart on an RLBench episode (``vihe quickstart --mode rlbench``): the three
stages' contact sheets, a short ``cpu-small`` training on the task's episodes (the last one held
out), its offline errors and the stage pictures. Without RLBench data it renders a built-in
synthetic tabletop instead."""

from __future__ import annotations

import os
import time
from pathlib import Path

from vihe.rendering.stage_views import describe, write_stage_views


def default_episode() -> Path | None:
    """The first sample episode: under $VIHE_RLBENCH_DATA, else ../shared/data/rlbench."""
    if os.environ.get("VIHE_RLBENCH_DATA"):
        roots = [Path(os.environ["VIHE_RLBENCH_DATA"])]
    else:
        repo = Path(__file__).resolve().parents[2]  # src/vihe/quickstart.py -> the checkout
        roots = [Path.cwd().parent / "shared" / "data" / "rlbench", repo.parent / "shared" / "data" / "rlbench"]
    for root in roots:
        candidates = sorted(root.glob("*/all_variations/episodes/episode0")) + sorted(
            root.glob("*/variation*/episodes/episode0")
        )
        if candidates:
            return candidates[0]
    return None


def run_rlbench_quickstart(
    out: str | Path,
    episode: str | Path | None = None,
    image_size: int = 128,
    train_steps: int = 200,
    device: str = "cpu",
    log=print,
) -> None:
    """Contact sheets of the three stages into ``out``, then (with an episode and ``train_steps``
    > 0) a short training run in ``out/run-<time>`` with its offline report and ``stages.png``."""
    from vihe.data.pointcloud import DEFAULT_CAMERAS, fuse_point_cloud
    from vihe.data.rlbench import RLBenchEpisode
    from vihe.data.synthetic import tabletop_scene
    from vihe.rendering.rigs import RigConfig, Workspace

    out = Path(out)
    workspace, rig = Workspace(), RigConfig(image_size=image_size)
    episode_path = Path(episode) if episode else default_episode()
    if episode_path is not None:
        ep = RLBenchEpisode(episode_path)
        frame = 0
        pose = ep.states[ep.keyframes[0]].gripper_pose
        log(f"episode {ep.path}: {ep.num_frames} frames, keyframes {ep.keyframes}, instruction {ep.instructions[0]!r}")
        points, colors = fuse_point_cloud(ep.observation(frame, DEFAULT_CAMERAS), bounds=workspace.bounds)
        name = f"{ep.path.name} frame {frame}"
    else:
        log("no RLBench episodes found (set VIHE_RLBENCH_DATA); rendering the built-in synthetic tabletop")
        points, colors, pose = tabletop_scene()
        name = "synthetic tabletop"
    for stage in (0, 1, 2):
        title = f"{name} stage {stage}" + ("" if stage == 0 else " (in-hand at the next keyframe pose)")
        written = write_stage_views(
            points,
            colors,
            workspace,
            rig,
            stage,
            None if stage == 0 else pose,
            title,
            out / f"stage{stage}.png",
            out / f"stage{stage}.npz",
            device,
        )
        for line in describe(written):
            log(line)
    log(f"the contact sheets are in {out}/")
    if episode_path is not None and train_steps > 0:
        _train_briefly(episode_path, out, train_steps, device, log)


def _train_briefly(episode_path: Path, out: Path, train_steps: int, device: str, log) -> None:
    """Train cpu-small briefly on the task's episodes (the last one held out), evaluate, predict."""
    from vihe.data.episodes import find_episodes, open_episode
    from vihe.evaluation.offline import evaluate_offline, format_report
    from vihe.evaluation.prediction_sheet import prediction_sheet
    from vihe.policies.vihe.policy import VIHEPolicy
    from vihe.training.config import load_train_config
    from vihe.training.loop import load_datasets, train

    episodes = find_episodes(episode_path.parent)
    train_eps, val_eps = (
        ([e.path for e in episodes[:-1]], [episodes[-1].path])
        if len(episodes) > 1
        else ([episodes[0].path], [episodes[0].path])
    )
    run = out / time.strftime("run-%Y%m%d-%H%M%S")
    run_config = load_train_config(
        "cpu-small", [f"training.val_every={train_steps}", f"training.save_every={train_steps}"]
    )
    config = run_config.policy
    log(f"training cpu-small for {train_steps} steps on {len(train_eps)} episodes, validating on {val_eps[0].name} ...")
    summary = train(run_config, train_eps, run, train_steps, val_data=val_eps, device=device)
    log(f"trained {summary.steps} steps in {summary.seconds / 60:.1f} min ({summary.samples_per_second:.1f} samples/s)")
    policy = VIHEPolicy.from_pretrained(run, device=device)
    report = evaluate_offline(
        policy, load_datasets(config, val_eps, None, keyframes_only=True, progress=False), progress=False
    )
    log(format_report(report))
    prediction_sheet(policy, open_episode(val_eps[0]), frame=0).save(run / "stages.png")
    log(f"done: run folder {run} (checkpoints, TensorBoard events in {run / 'tensorboard'}, stages.png)")
