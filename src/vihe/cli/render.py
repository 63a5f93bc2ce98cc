"""``vihe render``: the orthographic views of one recorded frame, workspace or in-hand, as a
contact sheet (``vihe.rendering``)."""

from __future__ import annotations

import argparse

from vihe.cli.args import (
    add_cameras,
    add_device,
    add_episode,
    add_frame,
    add_image_size,
    add_keyframe_thresholds,
    add_out,
    check_bounds,
    check_output_file,
    finite_float,
)


def _cmd_render(args: argparse.Namespace) -> int:
    check_output_file("--out", args.out)
    check_output_file("--npz", args.npz)
    check_bounds("--bounds", args.bounds)
    from vihe.data.episodes import open_episode
    from vihe.rendering.rigs import RigConfig
    from vihe.rendering.stage_views import describe, render_episode_frame

    rig = RigConfig(
        image_size=args.image_size,
        zoom=args.zoom,
        rotate_with_gripper=not args.fixed_rotation,
        in_hand_placement=args.placement,
        in_hand_frame=args.in_hand_frame,
        splat_radius=args.splat_radius,
    )
    written, notes = render_episode_frame(
        open_episode(args.episode),
        args.frame,
        args.stage,
        rig,
        args.out,
        npz=args.npz,
        pose=args.pose,
        bounds=args.bounds,
        cameras=args.cameras,
        keyframe_thresholds=(args.stopping_delta, args.stopped_buffer),
        device=args.device,
    )
    print("\n".join(notes + describe(written)))
    return 0


def add_render_command(sub) -> None:
    p = sub.add_parser("render", help="render the 5 orthographic views of a frame to a contact sheet")
    add_episode(p, "an RLBench episode folder")
    add_frame(p, "frame index")
    p.add_argument("--stage", type=int, choices=(0, 1, 2), default=0, help="0: workspace views, 1-2: in-hand views")
    p.add_argument(
        "--pose",
        type=finite_float,
        nargs=7,
        metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
        help="in-hand rig pose (default: the gripper pose of the next keyframe)",
    )
    add_image_size(p, "pixels per side (default 110)")
    p.add_argument("--splat-radius", type=int, default=1, help="point sprite radius in pixels (default 1)")
    p.add_argument("--zoom", type=float, default=2.0, help="in-hand zoom per stage (1 = no zoom)")
    p.add_argument("--fixed-rotation", action="store_true", help="in-hand rig keeps world axes")
    p.add_argument(
        "--placement", choices=("inside_out", "outside_in"), default="inside_out", help="in-hand camera placement"
    )
    p.add_argument(
        "--in-hand-frame",
        choices=("approach", "gripper"),
        default="approach",
        help="approach: the in-hand top view looks along the fingers; gripper: the unturned gripper frame",
    )
    add_cameras(p, "cameras fused into the point cloud (default: the episode's declared cameras, else RLBench's)")
    p.add_argument(
        "--bounds",
        type=finite_float,
        nargs=6,
        help="workspace bounds x0 y0 z0 x1 y1 z1 (default: the episode's declared workspace, else RLBench's)",
    )
    add_device(p, default="cpu")
    add_out(p, "contact sheet PNG")
    p.add_argument("--npz", help="also save images (5, 7, H, W), mask and camera parameters")
    add_keyframe_thresholds(p)
    p.set_defaults(func=_cmd_render)
