"""Where the time of one training step goes: data, augmentation, rendering, network, heads, loss,
backward, optimiser; plus PyTorch's top operators.

    .venv/bin/python -m experiments.training_speed.profile_step \
        [--config cpu-small] [--steps 5] [--ops 25] [--json OUT] \
        [--data DIR ...]

``--data``: episode folders to sample from, with the settings they declare (a simulator's
workspace and cameras) applied as training applies them; default one open_drawer episode.

Phases are timed with the device synchronised at each boundary (the step is slower than unprofiled
by that much); ``--ops`` prints torch.profiler's table of the most expensive operators.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import EPISODES, Stopwatch, markdown_table, sync, write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="cpu-small")
    parser.add_argument("--set", action="append", default=[])
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--ops", type=int, default=25)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--data", nargs="+", default=None, help="episode folders (default: one open_drawer episode)")
    parser.add_argument("--json", default=str(HERE / "results" / "profile_step_new.json"))
    args = parser.parse_args()

    from vihe.policies.vihe.policy import VIHEPolicy
    from vihe.training.config import load_train_config
    from vihe.training.loop import augment_batch, load_datasets, load_training_config, step_generator
    from vihe.training.optim import autocast_for, build_optimizer, resolve_precision

    device = torch.device(args.device)
    data = args.data or [EPISODES / "episode0"]
    run_config = (
        load_training_config(args.config, data, args.set)[0] if args.data else load_train_config(args.config, args.set)
    )
    config, tc = run_config.policy, run_config.training
    dataset = load_datasets(config, data, None, progress=False)
    torch.manual_seed(0)
    policy = VIHEPolicy(config).to(device).train()
    policy.language.get(dataset.instructions())
    optimizer = build_optimizer(policy.parameters(), tc)
    autocast = autocast_for(tc.precision, device)
    phases: dict[str, float] = {}

    def lap(name: str, t0: float) -> float:
        sync(device)
        now = time.perf_counter()
        phases[name] = phases.get(name, 0.0) + now - t0
        return now

    def step(k: int, timed: bool) -> None:
        g = step_generator(tc.seed, k)
        t = time.perf_counter()
        batch = dataset.batch(torch.randint(len(dataset), (tc.batch_size,), generator=g).tolist(), generator=g)
        t = lap("data", t)
        augment_batch(batch, config, g)
        batch = {key: v.to(device) if torch.is_tensor(v) else v for key, v in batch.items()}
        t = lap("augmentation + copy", t)
        with autocast:
            language = policy.encode_language(batch["instruction"])
            results = policy.run_stages(
                batch["points"],
                batch["colors"],
                batch["valid"],
                policy.proprio_input(batch["proprio"], batch["gripper_pose"]),
                language,
                config.num_stages,
                policy.in_hand_rig_pose(batch["pose"], g),
                predict=False,
                on_lap=Stopwatch(phases, device) if timed else None,
            )
            t = time.perf_counter()
            loss = sum(
                sum(v.mean() for v in policy.stage_losses(r, batch["pose"], batch["open"], batch["collision"]).values())
                for r in results
            )
        t = lap("loss (targets + CE)", t)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t = lap("backward", t)
        torch.nn.utils.clip_grad_norm_(policy.parameters(), tc.grad_clip)
        optimizer.step()
        lap("clip + optimiser", t)

    step(0, False)
    phases.clear()
    t0 = time.perf_counter()
    for k in range(1, args.steps + 1):
        step(k, True)
    total = (time.perf_counter() - t0) / args.steps
    rows = [
        {"phase": name, "ms_per_step": round(1e3 * v / args.steps, 1), "share": round(v / args.steps / total, 3)}
        for name, v in sorted(phases.items(), key=lambda kv: -kv[1])
    ]
    print(markdown_table(rows, ["phase", "ms_per_step", "share"]))
    print(
        f"\ntotal {1e3 * total:.1f} ms per step ({args.config}, batch {tc.batch_size}, "
        f"{resolve_precision(tc.precision, device)}, "
        f"{torch.get_num_threads()} threads); render/network/head are forward only"
    )
    ops = ""
    if args.ops:
        from torch.profiler import ProfilerActivity, profile

        activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
        with profile(activities=activities) as prof:
            step(args.steps + 1, False)
        ops = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.ops)
        print(ops)
    write_json(
        args.json,
        {
            "config": args.config,
            "set": args.set,
            "data": [str(d) for d in data] if args.data else "open_drawer episode0",
            "threads": torch.get_num_threads(),
            "ms_per_step": round(1e3 * total, 1),
            "phases": rows,
            "top_ops": ops,
        },
    )


if __name__ == "__main__":
    main()
