"""Renderer benchmark: 65,536 real RLBench points (4 cameras x 128 x 128) into the 5 views.

Times the vectorised rasterizer at 110 and 220 px, batch 1 and 24, for the global stage and both
in-hand stages, on CPU (and CUDA when present), against the slow reference kept in the tests and
against the memory-bandwidth floor of the bytes the render must touch. Prints a table and writes
JSON (default benchmarks/results/render.json).

    .venv/bin/python -m benchmarks.render [--episode DIR] [--threads 2] [--repeats 20] [--json OUT]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]

from benchmarks.common import write_json
from benchmarks.memory import PeakTensorMemory
from vihe.data.pointcloud import fuse_point_cloud
from vihe.data.rlbench import RLBenchEpisode
from vihe.rendering.rasterizer import rasterize
from vihe.rendering.rigs import RigConfig, Workspace, stage_rig

DEFAULT_EPISODE = (
    Path(os.environ.get("VIHE_RLBENCH_DATA", REPO.parent / "shared" / "data" / "rlbench"))
    / "open_drawer"
    / "all_variations"
    / "episodes"
    / "episode0"
)


def load_scene(episode: Path):
    """The real cloud of ``episode`` frame 0, or the synthetic tabletop (65,536 points) without it."""
    if not episode.is_dir():
        from vihe.data.synthetic import tabletop_scene

        print(f"no episode at {episode}: using the synthetic tabletop scene", file=sys.stderr)
        points, colors, pose = tabletop_scene(n_points=65536)
        return torch.from_numpy(points), torch.from_numpy(colors), torch.tensor(pose, dtype=torch.float32)
    ep = RLBenchEpisode(episode)
    obs = ep.observation(0, ("front", "left_shoulder", "right_shoulder", "wrist"))
    points, colors = fuse_point_cloud(obs, bounds=None)  # uncropped: all 4 x 128 x 128 points
    pose = ep.states[ep.keyframes[0]].gripper_pose
    return torch.from_numpy(points), torch.from_numpy(colors), torch.tensor(pose, dtype=torch.float32)


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_config(points, colors, pose, batch, size, stage, device, repeats, splat_radius=1):
    """Median milliseconds of one render, and its peak live tensor memory (MiB) beyond the inputs."""
    ws = Workspace()
    p = points.to(device)[None].expand(batch, -1, -1).contiguous()
    c = colors.to(device)[None].expand(batch, -1, -1).contiguous()
    cams = stage_rig(ws, RigConfig(image_size=size), stage, pose.to(device)[None].expand(batch, 7), batch, device)
    with PeakTensorMemory() as memory:
        render = rasterize(p, c, cams, splat_radius=splat_radius)
        del render
    peak = memory.peak_bytes / 2**20
    for _ in range(3):
        rasterize(p, c, cams, splat_radius=splat_radius)
    sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rasterize(p, c, cams, splat_radius=splat_radius)
        sync(device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3, peak


def bandwidth_gbps(device) -> float:
    """Sustained copy bandwidth (read + write bytes per second) of a 256 MiB tensor."""
    x = torch.empty(64 * 2**20, dtype=torch.float32, device=device).fill_(1.0)
    y = torch.empty_like(x)
    for _ in range(2):
        y.copy_(x)
    sync(device)
    t0 = time.perf_counter()
    for _ in range(5):
        y.copy_(x)
    sync(device)
    return 2 * x.numel() * 4 * 5 / (time.perf_counter() - t0) / 1e9


def floor_bytes(n_points, batch, size, views=5):
    """Bytes any renderer must move: read points + colours, write 7 channels + mask."""
    return batch * (n_points * 6 * 4 + views * size * size * (7 * 4 + 1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episode", default=str(DEFAULT_EPISODE))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "render.json"))
    parser.add_argument("--skip-reference", action="store_true")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    points, colors, pose = load_scene(Path(args.episode))
    n = len(points)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    rows = []
    for device in devices:
        bw = bandwidth_gbps(torch.device(device))
        for size in (110, 220):
            for batch in (1, 24):
                for stage in (0, 1, 2):
                    repeats = args.repeats if batch == 1 or device == "cuda" else max(3, args.repeats // 4)
                    ms, peak = time_config(points, colors, pose, batch, size, stage, torch.device(device), repeats)
                    res = {"ms": ms, "peak_mib": peak}
                    fb = floor_bytes(n, batch, size)
                    floor_ms = fb / (bw * 1e9) * 1e3
                    rows.append(
                        {
                            "device": device,
                            "image_size": size,
                            "batch": batch,
                            "stage": stage,
                            "points": n,
                            "ms": round(res["ms"], 3),
                            "ms_per_scene": round(res["ms"] / batch, 3),
                            "points_per_s": round(batch * n / (res["ms"] / 1e3)),
                            "peak_mib": round(res["peak_mib"], 1),
                            "floor_ms": round(floor_ms, 3),
                            "x_floor": round(res["ms"] / floor_ms, 1),
                            "bandwidth_gbps": round(bw, 1),
                        }
                    )
                    r = rows[-1]
                    print(
                        f"{device:>4} {size:>4}px batch {batch:>2} stage {stage}: {r['ms']:9.2f} ms  "
                        f"{r['points_per_s'] / 1e6:7.1f} Mpts/s  peak {r['peak_mib']:7.1f} MiB  floor "
                        f"{r['floor_ms']:.3f} ms",
                        flush=True,
                    )

    reference = None
    if not args.skip_reference:
        from vihe.testing.reference_rasterizer import reference_rasterize

        ws = Workspace()
        cams = stage_rig(ws, RigConfig(image_size=110), 0, None, 1)
        t0 = time.perf_counter()
        for v in range(5):
            reference_rasterize(
                points.numpy(),
                colors.numpy(),
                cams.T_world_cam[0, v].numpy(),
                float(cams.half_extent[0, v]),
                float(cams.near[0, v]),
                float(cams.far[0, v]),
                110,
                1,
            )
        ref_ms = (time.perf_counter() - t0) * 1e3
        ours = next(
            r for r in rows if r["device"] == "cpu" and r["image_size"] == 110 and r["batch"] == 1 and r["stage"] == 0
        )
        reference = {
            "image_size": 110,
            "batch": 1,
            "stage": 0,
            "ms": round(ref_ms, 1),
            "speedup": round(ref_ms / ours["ms"], 1),
        }

    print()
    print("| device | px | batch | stage | ms | ms/scene | Mpoints/s | peak MiB | floor ms | x floor |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['device']} | {r['image_size']} | {r['batch']} | {r['stage']} | {r['ms']:.2f} | "
            f"{r['ms_per_scene']:.2f} | "
            f"{r['points_per_s'] / 1e6:.1f} | {r['peak_mib']:.1f} | {r['floor_ms']:.3f} | {r['x_floor']:.0f} |"
        )
    if reference:
        print(
            f"\nslow reference (Python loop, 110 px, batch 1, stage 0): {reference['ms']:.0f} ms, "
            f"vectorised is {reference['speedup']:.0f}x faster"
        )
    result = {
        "scene": str(args.episode) if Path(args.episode).is_dir() else "synthetic tabletop",
        "points": n,
        "threads": args.threads,
        "torch": torch.__version__,
        "splat_radius": 1,
        "peak_memory": "CUDA: max_memory_allocated growth; CPU: peak RSS growth of a fresh process "
        "(large buffers mmapped)",
        "rows": rows,
        "reference": reference,
    }
    write_json(args.json, result)


if __name__ == "__main__":
    main()
