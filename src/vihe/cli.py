"""The ``vihe`` command line: parse, call the library, print. No logic lives here."""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import numpy as np

from vihe.errors import VIHEError


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


# ------------------------------------------------------------------------------------- inspect
def _cmd_inspect(args: argparse.Namespace) -> int:
    from vihe.data.rlbench import find_episodes

    path = Path(args.path)
    episodes = find_episodes(path)
    single = len(episodes) == 1 and episodes[0].path.resolve() == path.resolve()
    summaries = [episode.describe() for episode in episodes]
    if args.json:
        print(json.dumps(summaries[0] if single else summaries, indent=2))
        return 0
    header = f"{'episode':<12} {'var':>3} {'frames':>6}  {'keyframes':<24} {'cameras':<44} instruction"
    print(header)
    print("-" * len(header))
    for s in summaries:
        keyframes = ",".join(map(str, s["keyframes"]))
        cameras = ",".join(s["cameras"])
        variation = "-" if s["variation"] is None else s["variation"]
        print(f"{Path(s['path']).name:<12} {variation:>3} {s['frames']:>6}  {keyframes:<24} {cameras:<44} {s['instructions'][0]}")
    return 0


# -------------------------------------------------------------------------------------- render
def _cmd_render(args: argparse.Namespace) -> int:
    import torch

    from vihe.data.pointcloud import fuse_point_cloud
    from vihe.data.rlbench import RLBenchEpisode
    from vihe.io import atomic_open
    from vihe.rendering.contact_sheet import render_sheet
    from vihe.rendering.rasterizer import CHANNELS, rasterize
    from vihe.rendering.rigs import RigConfig, Workspace, stage_rig

    episode = RLBenchEpisode(args.episode)
    if not 0 <= args.frame < episode.num_frames:
        raise VIHEError(f"--frame {args.frame}: {episode.path} has frames 0..{episode.num_frames - 1}")
    workspace = Workspace(tuple(args.bounds))
    rig = RigConfig(
        image_size=args.image_size,
        zoom=args.zoom,
        rotate_with_gripper=not args.fixed_rotation,
        in_hand_placement=args.placement,
        splat_radius=args.splat_radius,
    )
    pose = None
    if args.stage > 0:
        if args.pose is not None:
            pose = np.asarray(args.pose, dtype=np.float64)
            pose_source = "--pose"
        else:
            later = [k for k in episode.keyframes if k > args.frame] or episode.keyframes[-1:]
            pose = episode.states[later[0]].gripper_pose
            pose_source = f"keyframe {later[0]}"
    elif args.pose is not None:
        raise VIHEError("--pose is only used by the in-hand stages (--stage 1 or 2)")

    observation = episode.observation(args.frame, tuple(args.cameras))
    points, colors = fuse_point_cloud(observation, args.cameras, workspace.bounds)
    device = torch.device(args.device)
    cameras = stage_rig(workspace, rig, args.stage, None if pose is None else torch.tensor(pose[None], dtype=torch.float32), 1, device)
    render = rasterize(
        torch.from_numpy(points)[None].to(device),
        torch.from_numpy(colors)[None].to(device),
        cameras,
        splat_radius=rig.splat_radius,
    )
    images = render.images[0].cpu().numpy().astype(np.float32)
    mask = render.mask[0].cpu().numpy()
    title = f"{episode.path.name} frame {args.frame} stage {args.stage}"
    if pose is not None:
        title += f" at {pose_source} ({', '.join(f'{x:.3f}' for x in pose[:3])})"
    title += f" - {len(points)} points"
    sheet = render_sheet(images, mask, list(cameras.names), title)
    with atomic_open(args.out) as handle:
        sheet.save(handle, format="PNG")
    print(f"wrote {args.out} ({len(cameras.names)} views, {args.image_size}x{args.image_size}, {len(points)} points)")
    if args.npz:
        params = {k: v[0] if v.ndim and k not in ("image_size", "view_names") else v for k, v in cameras.as_dict().items()}
        buffer = io.BytesIO()
        np.savez_compressed(
            buffer,
            images=images,
            mask=mask,
            channels=np.asarray(CHANNELS),
            stage=np.asarray(args.stage),
            pose=np.asarray(pose if pose is not None else np.full(7, np.nan), np.float64),
            **params,
        )
        with atomic_open(args.npz) as handle:
            handle.write(buffer.getvalue())
        print(f"wrote {args.npz} (images {images.shape} float32, mask {mask.shape} bool)")
    return 0


# ---------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    from vihe import __version__
    from vihe.data.pointcloud import DEFAULT_BOUNDS, DEFAULT_CAMERAS

    parser = argparse.ArgumentParser(prog="vihe", description="VIHE policies: data, rendering, training, evaluation.")
    parser.add_argument("--version", action="version", version=f"vihe {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("inspect", help="summarise an RLBench episode or task folder")
    p.add_argument("path", help="an episode folder, or a task/variation folder holding episodes")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_cmd_inspect)

    p = sub.add_parser("render", help="render the 5 orthographic views of a frame to a contact sheet")
    p.add_argument("episode", help="an RLBench episode folder")
    p.add_argument("--frame", type=int, required=True, help="frame index")
    p.add_argument("--stage", type=int, choices=(0, 1, 2), default=0, help="0: workspace views, 1-2: in-hand views")
    p.add_argument("--pose", type=float, nargs=7, metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
                   help="in-hand rig pose (default: the gripper pose of the next keyframe)")
    p.add_argument("--image-size", type=_positive_int, default=110, help="pixels per side (default 110)")
    p.add_argument("--splat-radius", type=int, default=1, help="point sprite radius in pixels (default 1)")
    p.add_argument("--zoom", type=float, default=2.0, help="in-hand zoom per stage (1 = no zoom)")
    p.add_argument("--fixed-rotation", action="store_true", help="in-hand rig keeps world axes")
    p.add_argument("--placement", choices=("inside_out", "outside_in"), default="inside_out", help="in-hand camera placement")
    p.add_argument("--cameras", nargs="+", default=list(DEFAULT_CAMERAS), help="cameras fused into the point cloud")
    p.add_argument("--bounds", type=float, nargs=6, default=list(DEFAULT_BOUNDS), help="workspace bounds x0 y0 z0 x1 y1 z1")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    p.add_argument("--out", required=True, help="contact sheet PNG")
    p.add_argument("--npz", help="also save images (5, 7, H, W), mask and camera parameters")
    p.set_defaults(func=_cmd_render)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except VIHEError as exc:
        print(f"vihe {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
