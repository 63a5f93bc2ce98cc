"""Training throughput against the hardware: samples/s, FLOPs, achieved GFLOP/s and peak memory of
one optimisation step (render + forward + backward + LAMB), per config and precision, VIHE against
the RVT baseline, on CPU and on CUDA when present.

    .venv/bin/python -m benchmarks.train_throughput [--configs cpu-small rvt-small] [--steps 3] [--json OUT]
        [--variants "" "network.conv_kernel=1" --rounds 3] [--batch 8]

``--variants``: override lists (comma-separated; "" is the preset itself) measured on every config,
alternately for ``--rounds`` rounds in the same process (a shared CPU drifts 10-30% over minutes);
the table gives each variant's median round. ``--batch``: every config's batch (default 4 on CPU
for the small configs, 2 for the large; the recipe trains ``cpu-small`` at 8).

FLOPs: ``torch.utils.flop_counter.FlopCounterMode`` over one whole step (matmuls, convolutions,
attention). Peaks: a square matmul in bf16 and in fp32 on the same device in the same run. The
figure to drive down is ``ratio = step time / (FLOPs / peak of the precision used)``: 1 would be a
step that does nothing but arithmetic at the matmul peak. ``auto`` is the precision training picks
(``training.precision=auto``). Peak memory: CUDA ``max_memory_allocated`` over a step; CPU: the
most tensor bytes alive at once during a step (``benchmarks/memory.py``).
"""

from __future__ import annotations

import argparse
import time
from contextlib import nullcontext
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]

from benchmarks.common import (
    add_common_arguments,
    markdown_table,
    median_ms,
    scene_batch,
    setup_devices,
    sync,
    write_json,
)
from benchmarks.memory import PeakTensorMemory
from vihe.policies.vihe.policy import VIHEPolicy
from vihe.training.config import load_train_config
from vihe.training.optim import build_optimizer

CPU_BATCH = {"cpu-small": 4, "rvt-small": 4, "paper": 2, "rvt": 2}
CUDA_BATCH = {"cpu-small": 16, "rvt-small": 16, "paper": 8, "rvt": 8}


def matmul_peak(dtype, device, budget_s: float = 2.0) -> float:
    """GFLOP/s of a square ``dtype`` matmul: 2048, or smaller where the device is too slow for it."""
    for n in (256, 1024, 2048):
        a = torch.randn(n, n, device=device).to(dtype)
        b = torch.randn(n, n, device=device).to(dtype)
        a @ b
        sync(device)
        t0 = time.perf_counter()
        reps = 3
        for _ in range(reps):
            a @ b
        sync(device)
        dt = (time.perf_counter() - t0) / reps
        if n == 2048 or dt * 8 * reps > budget_s:  # the next size would take 8x longer
            return 2 * n**3 / dt / 1e9
    return 0.0


def step_flops(policy, optimizer, batch, precision, device, generator) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        one_step(policy, optimizer, batch, precision, device, generator)
    return counter.get_total_flops()


def one_step(policy, optimizer, batch, precision, device, generator):
    ctx = torch.autocast(device.type, dtype=torch.bfloat16) if precision == "bf16" else nullcontext()
    with ctx:
        loss, _ = policy(batch, generator=generator)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
    optimizer.step()
    return float(loss.detach())


def measure(name, precision, device, steps, batch_size, peaks, overrides=()):
    run_config = load_train_config(name, list(overrides))
    config = run_config.policy
    torch.manual_seed(0)
    policy = VIHEPolicy(config).to(device).train()
    optimizer = build_optimizer(policy.parameters(), run_config.training)
    batch, source = scene_batch(config, batch_size, device)
    g = torch.Generator().manual_seed(0)
    one_step(policy, optimizer, batch, precision, device, g)  # warm-up (allocations, LAMB state)
    flops = step_flops(policy, optimizer, batch, precision, device, g)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        mem = nullcontext()
    else:
        mem = PeakTensorMemory()
    times, cpu_times = [], []
    for i in range(steps):
        sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        with mem if i == 0 else nullcontext():
            one_step(policy, optimizer, batch, precision, device, g)
        sync(device)
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
    peak = (torch.cuda.max_memory_allocated(device) - base) if device.type == "cuda" else mem.peak_bytes
    ms = median_ms(times[1:] if len(times) > 1 and device.type == "cpu" else times)
    # CPU seconds the process ran per step over its threads: leaves out the time it waited for a
    # core (wall ~1.5-2.5x CPU time on a starved VM), though a starved host's slower cores still
    # inflate it (945 against 370 ms for one cpu-small step, two sittings on 2026-12-20).
    cpu_ms = median_ms(cpu_times[1:] if len(cpu_times) > 1 else cpu_times) / torch.get_num_threads()
    S = config.rig.image_size
    tokens = config.language.max_tokens + config.num_stages * 5 * (S // config.network.patch_size) ** 2
    return {
        "device": device.type,
        "config": name,
        "variant": ",".join(overrides),
        "method": "RVT" if config.num_stages == 1 else "VIHE",
        "precision": precision,
        "batch": batch_size,
        "stages": config.num_stages,
        "image_px": S,
        "tokens": tokens,
        "params_M": round(sum(p.numel() for p in policy.parameters()) / 1e6, 2),
        "ms_per_step": round(ms, 1),
        "cpu_ms_per_step": round(cpu_ms, 1),
        "samples_per_s": round(batch_size / (ms / 1e3), 2),
        "gflop_per_step": round(flops / 1e9, 2),
        "achieved_gflops": round(flops / 1e9 / (ms / 1e3), 1),
        "ratio": round((ms / 1e3) / (flops / 1e9 / peaks[precision]), 2),
        "peak_mib": round(peak / 2**20, 1),
        "data": source,
    }


def measure_row(args, name, precision, device, peaks, variant: str) -> dict:
    bs = args.batch or (CUDA_BATCH if device.type == "cuda" else CPU_BATCH).get(name, 2)
    steps = args.steps if device.type == "cuda" or name in ("cpu-small", "rvt-small") else max(2, args.steps - 1)
    if precision == "bf16" and device.type == "cpu" and peaks["bf16"] < 0.05 * peaks["fp32"]:
        steps = 2  # emulated bf16: minutes per step on the large configs, seconds on the small
    overrides = [o.strip() for o in variant.split(",") if o.strip()]
    return measure(name, precision, device, steps, bs, peaks, overrides)


def median_rounds(rounds: list[dict]) -> list[dict]:
    """One row per (device, config, precision, variant): its median round by step time."""
    groups: dict[tuple, list[dict]] = {}
    for row in rounds:
        groups.setdefault((row["device"], row["config"], row["precision"], row["variant"]), []).append(row)
    out = []
    for group in groups.values():
        ranked = sorted(group, key=lambda r: r["ms_per_step"])
        row = dict(ranked[(len(ranked) - 1) // 2])
        row["rounds_ms"] = [r["ms_per_step"] for r in group]
        row.pop("round", None)
        out.append(row)
    return out


def main() -> None:
    from vihe.training.optim import resolve_precision

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(parser, ["cpu-small", "rvt-small"], "train_throughput")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--variants", nargs="+", default=[""], help="override lists, comma-separated")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--batch", type=int, default=0, help="every config's batch (default: per config)")
    parser.add_argument(
        "--precisions",
        nargs="+",
        default=["fp32", "bf16"],
        help="precisions of the small configs (the large ones run in the auto precision only)",
    )
    args = parser.parse_args()
    devices = setup_devices(args)
    rounds, peaks_by_device = [], {}
    for dev in devices:
        device = torch.device(dev)
        peaks = {"bf16": matmul_peak(torch.bfloat16, device), "fp32": matmul_peak(torch.float32, device)}
        peaks_by_device[dev] = {k: round(v, 1) for k, v in peaks.items()}
        auto = resolve_precision("auto", device)
        print(
            f"{dev}: matmul peak bf16 {peaks['bf16']:.1f} GFLOP/s, fp32 {peaks['fp32']:.1f} GFLOP/s; "
            f"training.precision=auto -> {auto}",
            flush=True,
        )
        for round_ in range(args.rounds):
            for name in args.configs:
                small = name in ("cpu-small", "rvt-small") or device.type == "cuda"
                for precision in args.precisions if small else [auto]:
                    for variant in args.variants:
                        row = measure_row(args, name, precision, device, peaks, variant)
                        row.update(auto=precision == auto, round=round_)
                        rounds.append(row)
                        print(
                            f"{dev:>4} {name:<10} {precision} {row['variant'] or '(preset)'}: "
                            f"{row['ms_per_step']:9.1f} ms/step ({row['cpu_ms_per_step']:.1f} CPU)"
                            f"  {row['samples_per_s']:7.2f} samples/s"
                            f"  {row['gflop_per_step']:6.1f} GFLOP  {row['achieved_gflops']:7.1f} GFLOP/s  ratio "
                            f"{row['ratio']:6.2f}  peak {row['peak_mib']:8.1f} MiB",
                            flush=True,
                        )
    rows = median_rounds(rounds)
    cols = [
        "device",
        "config",
        "variant",
        "method",
        "precision",
        "auto",
        "batch",
        "tokens",
        "params_M",
        "ms_per_step",
        "cpu_ms_per_step",
        "samples_per_s",
        "gflop_per_step",
        "achieved_gflops",
        "ratio",
        "peak_mib",
    ]
    print()
    print(markdown_table(rows, cols))
    print(
        "\nmatmul peaks (GFLOP/s): "
        + "; ".join(f"{d}: bf16 {p['bf16']}, fp32 {p['fp32']}" for d, p in peaks_by_device.items())
    )
    write_json(
        args.json,
        {
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "peaks_gflops": peaks_by_device,
            "rows": rows,
            **({"rounds": rounds} if args.rounds > 1 else {}),
        },
    )


if __name__ == "__main__":
    main()
