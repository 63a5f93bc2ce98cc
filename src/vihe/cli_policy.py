"""``vihe train``, ``vihe evaluate-offline`` and ``vihe predict``: parse, call the library, print."""

from __future__ import annotations

import argparse
import json

import numpy as np

from vihe.errors import VIHEError


def _cmd_train(args: argparse.Namespace) -> int:
    from vihe.policies.vihe.configuration import load_config
    from vihe.training.loop import train

    if args.resume and args.config is None:
        from vihe.training.checkpoint import resolve_checkpoint

        config = load_config(str(resolve_checkpoint(args.out) / "config.json"), args.set)
    else:
        config = load_config(args.config or "cpu-small", args.set)
    summary = train(
        config, args.data, args.out, args.steps, resume=args.resume, val_data=args.val_data, cache_dir=args.cache,
        device=args.device, max_minutes=args.max_minutes, progress=not args.no_progress,
    )
    import torch.distributed as dist

    if not dist.is_initialized() or dist.get_rank() == 0:
        print(f"trained {summary.steps} steps ({summary.samples_per_second:.2f} samples/s, final loss {summary.final_loss:.4f})")
        print(f"run folder: {summary.run_dir} (TensorBoard: tensorboard --logdir {summary.run_dir}/tensorboard)")
        if summary.validation:
            from vihe.evaluation.offline import format_report

            print(format_report(summary.validation))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from vihe.evaluation.offline import evaluate_offline, format_report
    from vihe.io import write_json
    from vihe.policies.vihe.policy import VIHEPolicy
    from vihe.training.loop import load_datasets

    policy = VIHEPolicy.from_pretrained(args.checkpoint, device=args.device, overrides=args.set)
    dataset = load_datasets(policy.config, args.data, args.cache, keyframes_only=True)
    report = evaluate_offline(policy, dataset, batch_size=args.batch_size, num_stages=args.stages)
    report["checkpoint"] = str(args.checkpoint)
    print(format_report(report))
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")
    return 0


def _overlay(rgb: np.ndarray, heat: np.ndarray) -> np.ndarray:
    """Blend a heatmap (H, W) onto an RGB tile (H, W, 3) uint8 in red."""
    h = heat / max(float(heat.max()), 1e-12)
    out = rgb.astype(np.float32) * (1 - 0.6 * h[..., None])
    out[..., 0] += 255 * 0.6 * h
    return np.clip(out, 0, 255).astype(np.uint8)


def _cmd_predict(args: argparse.Namespace) -> int:
    import torch
    from PIL import Image, ImageDraw

    from vihe.data.episodes import open_episode
    from vihe.io import atomic_open
    from vihe.policies.vihe.policy import VIHEPolicy
    from vihe.rendering.contact_sheet import contact_sheet

    policy = VIHEPolicy.from_pretrained(args.checkpoint, device=args.device, overrides=args.set)
    episode = open_episode(args.episode)
    if not 0 <= args.frame < episode.num_frames:
        raise VIHEError(f"--frame {args.frame}: {episode.path} has frames 0..{episode.num_frames - 1}")
    cfg = policy.config
    observation = episode.observation(args.frame, cameras=tuple(cfg.data.cameras))
    keyframes = episode.find_keyframes(cfg.data.stopping_delta, cfg.data.stopped_buffer)
    step = sum(1 for k in keyframes if k <= args.frame)
    instruction = args.instruction or episode.instructions[0]
    prediction = policy.predict(observation, instruction, step=step)
    next_keyframe = next((k for k in keyframes if k > args.frame), None)
    target = None if next_keyframe is None else episode.states[next_keyframe].gripper_pose
    rows, names = [], []
    for result, heat, views in zip(prediction.stages, prediction.heatmaps, prediction.views):
        pose = torch.as_tensor(prediction.stage_poses[result.stage], dtype=torch.float32, device=policy.device)[None, None, :3]
        uv, _ = result.cameras.project(pose)
        gt_uv = None
        if target is not None:
            gt_uv, _ = result.cameras.project(torch.as_tensor(target[:3], dtype=torch.float32, device=policy.device)[None, None])
        row = []
        for v in range(views.shape[0]):
            rgb = (np.clip(views[v, 0:3].transpose(1, 2, 0), 0, 1) * 255).astype(np.uint8)
            tile = Image.fromarray(_overlay(rgb, heat[v])).resize((220, 220), Image.NEAREST)
            draw = ImageDraw.Draw(tile)
            scale = 220 / views.shape[-1]
            px, py = (uv[0, v, 0].cpu().numpy() + 0.5) * scale
            draw.ellipse((px - 6, py - 6, px + 6, py + 6), outline=(0, 255, 0), width=2)
            if gt_uv is not None:
                gx, gy = (gt_uv[0, v, 0].cpu().numpy() + 0.5) * scale
                draw.line((gx - 6, gy, gx + 6, gy), fill=(0, 120, 255), width=2)
                draw.line((gx, gy - 6, gx, gy + 6), fill=(0, 120, 255), width=2)
            row.append(np.asarray(tile))
        rows.append(row)
        names.append(f"stage {result.stage}")
    a = prediction.action
    title = (f"{instruction!r} frame {args.frame}: xyz {np.round(a.position, 3).tolist()} open={a.gripper_open} "
             f"collision_avoidance={a.collision_avoidance} (green: prediction, blue cross: recorded keyframe)")
    sheet = contact_sheet(rows, list(prediction.stages[0].cameras.names), names, title)
    with atomic_open(args.out) as handle:
        sheet.save(handle, format="PNG")
    print(json.dumps({"pose": a.pose.tolist(), "gripper_open": a.gripper_open,
                      "collision_avoidance": a.collision_avoidance,
                      "stage_poses": [p.tolist() for p in prediction.stage_poses],
                      "target_pose": None if target is None else np.asarray(target).tolist()}, indent=2))
    print(f"wrote {args.out}")
    return 0


def add_policy_commands(sub) -> None:
    p = sub.add_parser("train", help="train a VIHE (or RVT-baseline) policy on RLBench-format episodes")
    p.add_argument("--data", nargs="+", required=True, help="episode, task or dataset folders")
    p.add_argument("--val-data", nargs="+", help="held-out episodes validated every training.val_every steps")
    p.add_argument("--config", help="cpu-small | paper | rvt | rvt-small | a config JSON (default cpu-small)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key, e.g. training.lr=3e-4")
    p.add_argument("--steps", type=int, required=True, help="optimisation steps (the schedule's length)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, TensorBoard events, summary)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    p.add_argument("--max-minutes", type=float, help="stop (and checkpoint) after this much wall time")
    p.add_argument("--cache", help="preprocessing cache folder (default $VIHE_CACHE_DIR or ~/.cache/vihe/samples)")
    p.add_argument("--device", help="torch device (default: cuda when present, else cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("evaluate-offline", help="per-stage keyframe errors of a checkpoint on recorded episodes")
    p.add_argument("--checkpoint", required=True, help="a run folder or a checkpoint folder")
    p.add_argument("--data", nargs="+", required=True, help="episode, task or dataset folders")
    p.add_argument("--json", help="also write the report as JSON")
    p.add_argument("--stages", type=int, choices=(1, 2, 3), help="run this many stages (default: all trained)")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    p.add_argument("--cache", help="preprocessing cache folder")
    p.add_argument("--device", default=None)
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("predict", help="draw every stage's views, heatmaps and predicted gripper for one frame")
    p.add_argument("--checkpoint", required=True, help="a run folder or a checkpoint folder")
    p.add_argument("episode", help="an RLBench episode folder")
    p.add_argument("--frame", type=int, required=True)
    p.add_argument("--instruction", help="default: the episode's first instruction")
    p.add_argument("--out", required=True, help="PNG of the stages")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    p.add_argument("--device", default=None)
    p.set_defaults(func=_cmd_predict)
