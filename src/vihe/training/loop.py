"""The training loop: one process or DDP under torchrun, deterministic and resumable.

Randomness of step ``k`` (which samples, point subsets, scene and in-hand perturbations) comes
from generators seeded by ``(seed, k)``, never from global state, so ``--resume`` from a
checkpoint at step ``k`` continues exactly as the uninterrupted run would. Under DDP the global
batch of ``world_size x batch_size`` indices is drawn once and each rank takes its slice; a
sample's point subset and instruction are seeded by its position in the global batch, so without
the (per-rank) augmentations N ranks of batch b compute exactly what one process of batch N*b does.
``update_policy`` is the one optimisation step; ``train`` around it owns resume, logging and
checkpoints (slightly over 300 lines, kept together because the resume rules span all three).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist
from tqdm import tqdm

from vihe.checkpoint import (
    load_training_state,
    load_weights,
    remove_partial_checkpoints,
    resolve_checkpoint,
    save_checkpoint,
)
from vihe.config import to_dict
from vihe.data.augment import color_noise, scene_se3_augmentation
from vihe.data.episodes import declared_settings
from vihe.data.samples import SampleDataset, cache_episodes, check_targets_in_bounds, shift_time
from vihe.errors import ConfigError, VIHEError
from vihe.evaluation.offline import evaluate_offline
from vihe.geometry.se3 import matrix_to_pose, pose_to_matrix
from vihe.io import write_json
from vihe.policies.vihe.configuration import VIHEConfig, load_saved_config
from vihe.policies.vihe.policy import VIHEPolicy
from vihe.policies.vihe.processor_vihe import valid_inside_bounds
from vihe.training.config import TrainConfig, load_train_config, saved_training_settings
from vihe.training.optim import autocast_for, build_optimizer, build_scheduler, resolve_precision

logger = logging.getLogger(__name__)


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Join the torchrun process group when launched by it (``WORLD_SIZE > 1``)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def pick_device(device: str | None, info: DistInfo) -> torch.device:
    """``device`` as given, except that a bare ``cuda`` under torchrun is this process's own GPU
    (``cuda:LOCAL_RANK``): one process per GPU, as the launcher intends."""
    if device:
        chosen = torch.device(device)
        if chosen.type == "cuda" and chosen.index is None and info.world > 1:
            return torch.device("cuda", info.local_rank)
        return chosen
    if torch.cuda.is_available():
        return torch.device("cuda", info.local_rank)
    return torch.device("cpu")


def step_generator(seed: int, step: int, rank: int | None = None) -> torch.Generator:
    value = (seed * 1_000_003 + step) * 131 + (0 if rank is None else rank + 1)
    return torch.Generator().manual_seed(value % (2**63))


def load_training_config(name_or_path: str, data, overrides: list[str] | None = None) -> tuple[TrainConfig, list[str]]:
    """A preset or JSON config with the settings the ``data`` folders declare (a simulator's
    workspace and cameras, :func:`vihe.data.episodes.declared_settings`) applied first, then
    ``overrides`` (which win). Returns the run's config and the declared settings."""
    declared = declared_settings(data)
    return load_train_config(name_or_path, declared + list(overrides or [])), declared


def load_datasets(config: VIHEConfig, data, cache_dir, keyframes_only=False, progress=True) -> SampleDataset:
    d = config.data
    episodes = cache_episodes(
        data,
        cameras=d.cameras,
        bounds=config.workspace,
        frame_stride=d.frame_stride,
        stopping_delta=d.stopping_delta,
        stopped_buffer=d.stopped_buffer,
        keyframes_only=keyframes_only,
        cache_dir=cache_dir,
        progress=progress,
        outliers=(d.outlier_voxel, d.outlier_min_points),
        depth_median=d.depth_median,
    )
    outside = check_targets_in_bounds(episodes, config.workspace)
    if outside and progress:
        logger.warning("note: %d training target(s) lie outside the workspace %s", outside, list(config.workspace))
    return SampleDataset(episodes, d.max_points, d.max_keyframe_steps)


def augment_batch(batch: dict, config: VIHEConfig, generator: torch.Generator) -> None:
    """The scene augmentations of one training batch, in place (CPU tensors)."""
    aug = config.augmentation
    if aug.scene:
        batch["points"], batch["pose"], T = scene_se3_augmentation(
            batch["points"],
            batch["pose"],
            config.workspace,
            aug.scene_translation,
            aug.scene_rotation_deg,
            generator,
            pivot=aug.scene_pivot,
        )
        if "gripper_pose" in batch:  # the gripper moves with the scene it stands in
            batch["gripper_pose"] = matrix_to_pose(T @ pose_to_matrix(batch["gripper_pose"].float()))
        if aug.scene_recrop:
            batch["valid"] = valid_inside_bounds(batch["points"], batch.get("valid"), config.workspace)
    if aug.color_noise > 0:
        batch["colors"] = color_noise(batch["colors"], aug.color_noise, generator)
    if aug.time_jitter > 0:
        B, n = batch["proprio"].shape[0], aug.time_jitter
        shift = torch.randint(-n, n + 1, (B,), generator=generator)
        batch["proprio"] = shift_time(batch["proprio"], shift, config.data.max_keyframe_steps)


START_ONLY_SETTINGS = ("training.init_from:", "training.init_reshaped:")
"""Settings that act only where a run starts: a resumed run continues from its own checkpoint
whatever they say now."""


def _config_diff(a: dict, b: dict, prefix="") -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _config_diff(va, vb, f"{prefix}{key}.")
        elif va != vb:
            out.append(f"{prefix}{key}: {vb!r} in the checkpoint, {va!r} now")
    return out


def _check_optimizer_state(optimizer) -> None:
    """A loaded optimizer state whose tensors have other shapes than their parameters would only
    fail inside the first step: refuse it here (ValueError)."""
    for param, values in optimizer.state.items():
        for key, value in values.items():
            if torch.is_tensor(value) and value.ndim > 0 and value.shape != param.shape:
                raise ValueError(f"state {key!r}: shape {tuple(value.shape)} for a parameter of {tuple(param.shape)}")


@dataclass
class TrainSummary:
    run_dir: str
    steps: int
    start_step: int
    seconds: float
    samples_per_second: float
    final_loss: float
    validation: dict = field(default_factory=dict)


def update_policy(model, policy, batch: dict, optimizer, scheduler, autocast, grad_clip: float, generator, step: int):
    """One optimisation step on ``batch`` (already on the device): forward under ``autocast``,
    backward, clip, step. ``model`` is ``policy`` or its DDP wrapper. Returns (loss, metrics,
    gradient norm or None)."""
    with autocast:
        loss, metrics = model(batch, generator=generator)
    if not torch.isfinite(loss):
        raise VIHEError(
            f"step {step}: the loss is {float(loss)}; lower training.lr or use --set training.precision=fp32"
        )
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), grad_clip) if grad_clip > 0 else None
    optimizer.step()
    scheduler.step()
    return loss.detach(), metrics, grad_norm


def initialise_from(policy: VIHEPolicy, name_or_path: str, reshaped: str = "error") -> dict:
    """Load into ``policy`` the weights of ``name_or_path`` (``pretrained[:name]``, a run or a
    checkpoint folder) it shares with them (:func:`vihe.checkpoint.load_matching`). Returns what
    the run's ``init_from.json`` records: the source as given and resolved, its weights' SHA-256
    (a shipped policy's name may later stand for other weights), and the tensor names loaded,
    fresh, reshaped, widened (``reshaped``: ``error``, ``fresh`` or ``widen``) and unused."""
    import hashlib

    from vihe.checkpoint import load_matching

    path = init_weights_path(name_or_path)
    directory = path.parent
    source_config = json.loads((directory / "config.json").read_text()) if (directory / "config.json").is_file() else {}
    net, act = policy.config.network, policy.config.action
    source_reader = source_config.get("network", {}).get("rotation_reader", "pooled")
    if (
        reshaped == "widen"
        and net.rotation_reader == "window" != source_reader
        and act.refinement_rotation_head == "continuous"
    ):
        # with windows the continuous correction reads the (new) window features instead of the
        # shared MLP's: its source weights would act on another input, nothing to widen
        raise VIHEError(
            f"training.init_from={name_or_path}: training.init_reshaped=widen cannot keep a {source_reader!r} "
            "policy's answers under network.rotation_reader=window with action.refinement_rotation_head=continuous "
            "(the correction then reads the windows); use training.init_reshaped=fresh"
        )
    if (
        reshaped == "widen"
        and net.in_hand_rotation_from_renders
        and not source_config.get("network", {}).get("in_hand_rotation_from_renders", False)
    ):
        # the in-hand stages' rotation then comes from a new head: the source's answers cannot be kept
        raise VIHEError(
            f"training.init_from={name_or_path}: training.init_reshaped=widen cannot keep the source's answers "
            "under network.in_hand_rotation_from_renders (the in-hand rotation comes from a new head); "
            "use training.init_reshaped=fresh"
        )
    report = load_matching(policy, load_weights(path), f"training.init_from={name_or_path} ({path})", reshaped)
    if source_config.get("name") not in (None, policy.config.name):
        logger.warning(
            "training.init_from=%s is a %r policy, this run a %r one: "
            "only the tensors they share by name and shape load",
            name_or_path,
            source_config.get("name"),
            policy.config.name,
        )
    return {
        "init_from": name_or_path,
        "resolved": str(directory),
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "source_config": source_config.get("name"),
        **report,
    }


def init_weights_path(name_or_path: str) -> Path:
    """The ``model.safetensors`` that ``training.init_from=name_or_path`` loads (a clear
    :class:`VIHEError` when it names none), so a caller can check the name before loading data."""
    from vihe.checkpoint import resolve_policy_path

    try:
        directory = resolve_checkpoint(resolve_policy_path(name_or_path))
    except VIHEError as exc:
        raise VIHEError(f"training.init_from: {exc}", param="init_from") from exc
    path = directory / "model.safetensors"
    if not path.is_file():
        raise VIHEError(f"training.init_from={name_or_path}: {directory} holds no model.safetensors", param="init_from")
    return path


def _module_names(names: list[str]) -> list[str]:
    """The modules ``names`` (dotted tensor names) belong to, two levels deep, in order."""
    return list(dict.fromkeys(".".join(n.split(".")[:2]) for n in names))


def train(
    run_config: TrainConfig,
    data: list[str | Path],
    out: str | Path,
    steps: int,
    *,
    resume: bool = False,
    val_data: list[str | Path] | None = None,
    cache_dir: str | Path | None = None,
    device: str | None = None,
    max_minutes: float | None = None,
    progress: bool = True,
    keep_every: int = 0,
) -> TrainSummary:
    """Train ``run_config`` on the episodes under ``data`` for ``steps`` steps into run folder ``out``;
    ``keep_every`` > 0 also keeps every checkpoint at a multiple of it (the newest two are always kept)."""
    info = init_distributed()
    out = Path(out)
    dev = pick_device(device, info)
    config, tc = run_config.policy, run_config.training
    if steps < 1:
        raise ConfigError(f"steps: expected >= 1, got {steps}", param="steps")
    start_step, state = 0, None
    if resume:
        if not (out / "latest").is_file():
            raise VIHEError(f"resume: {out} holds no checkpoint to continue (no {out / 'latest'})", param="resume")
        ckpt = resolve_checkpoint(out)
        saved = {
            "policy": to_dict(load_saved_config(ckpt / "config.json")),
            "training": to_dict(saved_training_settings(ckpt)),
        }
        diff = [
            d for d in _config_diff({"policy": to_dict(config), "training": to_dict(tc)}, saved)
            if not d.startswith(START_ONLY_SETTINGS)
        ]  # fmt: skip
        if diff:
            raise ConfigError(
                f"resume: the config differs from the checkpoint's ({'; '.join(diff[:5])})", param="resume"
            )
        state = load_training_state(ckpt)
        start_step = state["step"]
        if start_step >= steps:
            raise ConfigError(
                f"steps: the run in {out} is already at step {start_step} ({ckpt}), not before step {steps}; "
                f"pass a larger --steps to train it further (the schedule then spans the new length)",
                param="steps",
            )
        weights = load_weights(ckpt / "model.safetensors")  # read (and checked) before the data
    elif (out / "latest").exists():
        raise VIHEError(f"{out}: already holds a run; pass --resume to continue it or choose another --out")
    elif tc.init_from:
        init_weights_path(tc.init_from)  # a wrong name fails before the data loads

    if info.main:
        for partial in remove_partial_checkpoints(out):
            logger.info("removed %s (a checkpoint whose writing was interrupted)", partial)
    show = progress and info.main
    if info.main:
        train_set = load_datasets(config, data, cache_dir, progress=show)
    if info.world > 1:
        dist.barrier()  # rank 0 writes the cache; the others then only read it
    if not info.main:
        train_set = load_datasets(config, data, cache_dir, progress=False)
    val_set = (
        load_datasets(config, val_data, cache_dir, keyframes_only=True, progress=show)
        if val_data and info.main
        else None
    )
    if len(train_set) == 0:
        raise VIHEError("no training samples found in --data")

    torch.manual_seed(tc.seed)
    policy = VIHEPolicy(config).to(dev)
    instructions = train_set.instructions() + (val_set.instructions() if val_set else [])
    policy.language.get(instructions)  # encode every instruction once, before the first step
    if state is not None:
        try:
            policy.load_state_dict(weights)
        except RuntimeError as exc:  # missing, unexpected or reshaped tensors
            raise VIHEError(f"{ckpt / 'model.safetensors'}: does not fit the run's config ({str(exc)[:300]})") from exc
    elif tc.init_from:
        init_report = initialise_from(policy, tc.init_from, tc.init_reshaped)
        if info.main:
            out.mkdir(parents=True, exist_ok=True)
            write_json(out / "init_from.json", init_report)
            logger.info(
                "started from %s: %d tensors loaded, %d widened, %d fresh%s",
                init_report["resolved"],
                len(init_report["loaded"]),
                len(init_report["widened"]),
                len(fresh := init_report["fresh"] + init_report["reshaped"]),
                f" ({', '.join(_module_names(fresh))})" if fresh else "",
            )
    model = policy
    if info.world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            policy, device_ids=[dev.index] if dev.type == "cuda" else None
        )
    optimizer = build_optimizer(policy.parameters(), tc)
    scheduler = build_scheduler(optimizer, tc, steps)
    if state is not None:
        try:
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            _check_optimizer_state(optimizer)
        except (KeyError, ValueError, TypeError, RuntimeError, IndexError, AttributeError) as exc:
            raise VIHEError(
                f"{ckpt / 'training_state.pt'}: the optimizer or scheduler state does not fit this run "
                f"({type(exc).__name__}: {str(exc)[:200]})"
            ) from exc

    writer = None
    if info.main:
        from tensorboardX import SummaryWriter

        out.mkdir(parents=True, exist_ok=True)
        writer = SummaryWriter(str(out / "tensorboard"), purge_step=start_step if resume else None)
    autocast = autocast_for(tc.precision, dev)
    if show:
        logger.info(
            "training on %s in %s (training.precision=%s)", dev, resolve_precision(tc.precision, dev), tc.precision
        )
    t0, last_loss, done = time.perf_counter(), float("nan"), start_step
    validation: dict = {}
    bar = tqdm(range(start_step, steps), desc="train", unit="step", disable=not show, initial=start_step, total=steps)
    model.train()
    for step in bar:
        g_global, g_local = step_generator(tc.seed, step), step_generator(tc.seed, step, info.rank)
        torch.manual_seed(
            int(torch.randint(2**62, (1,), generator=step_generator(tc.seed, step, 20_000 + info.rank)))
        )  # dropout
        indices = train_set.draw(tc.batch_size * info.world, g_global, tc.decision_weights)
        mine = range(info.rank * tc.batch_size, (info.rank + 1) * tc.batch_size)
        seeds = [int(torch.randint(2**62, (1,), generator=step_generator(tc.seed, step, 10_000 + j))) for j in mine]
        batch = train_set.batch(indices[mine.start : mine.stop], sample_seeds=seeds)
        augment_batch(batch, config, g_local)
        batch = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in batch.items()}
        loss, metrics, grad_norm = update_policy(
            model, policy, batch, optimizer, scheduler, autocast, tc.grad_clip, g_local, step
        )
        done = step + 1
        last_loss = float(loss)
        if writer is not None:
            if step % max(1, tc.log_every) == 0 or done == steps:
                for k, v in metrics.items():
                    writer.add_scalar(f"train/{k}", float(v), done)
                writer.add_scalar("train/lr", scheduler.get_last_lr()[0], done)
                if grad_norm is not None:
                    writer.add_scalar("train/grad_norm", float(grad_norm), done)
            bar.set_postfix(loss=f"{last_loss:.3f}", lr=f"{scheduler.get_last_lr()[0]:.2e}")
        out_of_time = max_minutes is not None and (time.perf_counter() - t0) > max_minutes * 60
        if info.world > 1 and max_minutes is not None:
            flag = torch.tensor([float(out_of_time)], device=dev)
            dist.all_reduce(flag)  # every rank stops at the same step
            out_of_time = bool(flag.item() > 0)
        final = done == steps or out_of_time
        if info.main and val_set is not None and ((tc.val_every and done % tc.val_every == 0) or final):
            validation = evaluate_offline(policy, val_set, batch_size=tc.batch_size, progress=False)
            for stage, values in validation.items():
                if isinstance(values, dict):
                    for k, v in values.items():
                        if k == "by_decision":  # a table per decision: in the summary, not a curve
                            continue
                        if isinstance(v, list):  # per axis: one scalar each
                            for axis, value in zip("xyz", v):
                                writer.add_scalar(f"val/{stage}/{k}/{axis}", value, done)
                        else:
                            writer.add_scalar(f"val/{stage}/{k}", v, done)
            model.train()
        if info.main and ((tc.save_every and done % tc.save_every == 0) or final):
            save_checkpoint(
                out,
                policy,
                optimizer,
                scheduler,
                done,
                {"loss": last_loss},
                keep_every=keep_every,
                run_config=run_config,
            )
        if out_of_time:
            break
    bar.close()
    seconds = time.perf_counter() - t0
    summary = TrainSummary(
        run_dir=str(out),
        steps=done,
        start_step=start_step,
        seconds=seconds,
        samples_per_second=(done - start_step) * tc.batch_size * info.world / max(seconds, 1e-9),
        final_loss=last_loss,
        validation=validation,
    )
    if writer is not None:
        writer.close()
        write_json(out / "train_summary.json", summary.__dict__)
    if info.world > 1:
        dist.barrier()
    return summary
