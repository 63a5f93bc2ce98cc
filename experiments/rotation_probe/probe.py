"""The rotation-reading probe: learning curves of held-out rotation error per stage on scenes whose
only difficulty is orientation (:mod:`.scenes`), for VIHE head designs and two plain reference learners.

Every training sample is a fresh scene (scene ``i`` of step ``k`` is drawn from a generator seeded by
``(seed, k)``), so "samples seen" is the x axis and nothing is seen twice; or (``--scene-pool N``)
one of a fixed pool of N scenes, as a demonstration set's scenes recur in ``vihe train``; or
(``--data FOLDER``) the keyframe samples of one decision (``--decision``, default the first) of
real demonstrations, held out on another folder's (``--eval-data``): the task's own scenes, with
the probe's question. ``--scene-augmentation`` adds ``vihe train``'s scene augmentations of the
design's config. At every
``--eval-every`` samples the model answers the same held-out scenes (drawn from another seed):

* ``chained``: as it acts, each in-hand rig at the previous stage's prediction. Per stage: median,
  mean and 90th percentile of the rotation error (geodesic, degrees), per axis of the target's
  frame, translation error, and the share within 2.5 degrees and 3 mm.
* ``at_perturbed_truth``: each in-hand rig at the ground truth turned and shifted as training
  places it (the design's own ``augmentation.in_hand_*``, a fixed generator): does the relative
  head read its rig's turn? Beside it the error of answering "no correction" (the turn itself).

Designs (``--design``): ``vihe:<name>`` trains a ``cpu-small`` VIHE through :meth:`VIHEPolicy.forward`
with the overrides of :data:`DESIGNS` (plus ``--set``), at the ``cpu-small`` optimisation settings
(``--train-set`` overrides them, ``init_from`` included: a fine-tuning recipe's start and step size);
``reference:stage0`` is a small CNN reading the five stage-0 renders and regressing the absolute
rotation as 6D (Zhou et al.), ``reference:stage1`` / ``stage2`` the same on that stage's renders at
the perturbed truth, regressing the rig's turn; ``..._crop`` reads only a window of each view
centred on the target (what a head pooling at the position could see). They see the same
renders and samples as VIHE does.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import tempfile
import time

import torch
from torch import nn

from benchmarks.common import require_folders, write_json
from experiments.rotation_probe.scenes import (
    ALL_KINDS,
    OBJECT_KINDS,
    WORKSPACE,
    ScenePool,
    SceneSpec,
    draw_batch,
    draw_scene,
    pad_scenes,
)
from vihe.config import apply_overrides, to_dict
from vihe.data.augment import in_hand_rig_placement
from vihe.data.episodes import declared_settings
from vihe.errors import ConfigError, VIHEError
from vihe.geometry.se3 import (
    euler_to_matrix,
    make_transform,
    matrix_to_euler,
    matrix_to_pose,
    pose_to_matrix,
    rotation_6d_to_matrix,
    rotation_angle,
)
from vihe.policies.vihe.configuration import VIHEConfig, load_config
from vihe.policies.vihe.heads import crop_windows
from vihe.policies.vihe.modeling import stage_input
from vihe.policies.vihe.policy import VIHEPolicy
from vihe.rendering.rasterizer import rasterize
from vihe.rendering.rigs import Workspace, cube_rig, in_hand_frame, stage_half_size, workspace_rig
from vihe.training.config import TRAINING_PRESETS, TrainingConfig
from vihe.training.loop import augment_batch, init_weights_path, initialise_from, load_datasets, step_generator
from vihe.training.optim import autocast_for, build_optimizer, build_scheduler

Tensor = torch.Tensor

DESIGNS: dict[str, list[str]] = {
    "preset": [],
    # the in-hand rigs turned about all three axes in training, not about the fingers only
    "all_axes": ["augmentation.in_hand_rotation_deg=[15,15,45]"],
    # a continuous 6D correction at the relative stages (geodesic loss)
    "continuous": ["action.refinement_rotation_head=continuous"],
    "continuous_all_axes": [
        "action.refinement_rotation_head=continuous",
        "augmentation.in_hand_rotation_deg=[15,15,45]",
    ],
    # half the in-hand rigs at the policy's own previous answer
    "own_prediction": ["augmentation.in_hand_own_prediction=0.5"],
    # the relative stages' 72 classes over +-7.5 degrees (0.21 degrees apart), rigs turned within it
    "fine_classes": ["action.refinement_rotation_span_deg=[15,15]", "augmentation.in_hand_rotation_deg=[7.5,7.5,7.5]"],
    # the heads pool features at the (true / decoded) position, not under the heatmap
    "location": ["action.rotation_feature_weights=location"],
    # RVT-2's rotation head: features at the position, x -> y -> z classes with jittered conditioning
    "rvt2_head": ["action.rotation_feature_weights=location", "action.rotation_head=autoregressive"],
    # a small CNN over each view's decoder features (the layout kept) beside the pooled inputs
    "conv_reader": ["network.rotation_reader=conv"],
    # the same CNN over 24-pixel windows of each view (renders and features) at the stage's position
    "window": ["network.rotation_reader=window"],
    # ... with the in-hand rigs also turned about roll and pitch in training (stage 0 errs there too)
    "window_all_axes": ["network.rotation_reader=window", "augmentation.in_hand_rotation_deg=[15,15,45]"],
    # ... and the relative stages' continuous correction read from the windows alone
    "window_residual": ["network.rotation_reader=window", "action.refinement_rotation_head=continuous"],
    # ... and the in-hand stages' rotation classes from a reader of the windows' renders alone (what
    # the reference CNN reads; none of the transformer's tokens or features)
    "window_renders": ["network.rotation_reader=window", "network.in_hand_rotation_from_renders=true"],
    # ... and the windows centred off the truth in training by about as much as the decoded position
    # errs (std 0.05 of each stage's half size per axis, a median offset of ~0.08 of it in 3D; stage
    # 2's decoded median error on PlugCharger's first decisions is ~0.06 of it)
    "window_jitter": ["network.rotation_reader=window", "augmentation.position_jitter=0.05"],
    # ... and the windows read at the stage's own decoded position in half the training samples
    # (as acting reads), at the truth in the others
    "window_own_position": ["network.rotation_reader=window", "augmentation.position_own_prediction=0.5"],
    # ... and the in-hand windows centred where the rig is attached (placed alike in training and
    # acting, never where the stage itself misplaces the target)
    "window_rig_centre": ["network.rotation_reader=window", "network.rotation_window_centre=rig"],
    # ... and the reader's maps averaged over positions, not flattened (a reading that moves much
    # less when the object sits a pixel or two off the window's centre), without / with the jitter
    "window_average": ["network.rotation_reader=window", "network.rotation_reader_pool=average"],
    "window_average_jitter": [
        "network.rotation_reader=window",
        "network.rotation_reader_pool=average",
        "augmentation.position_jitter=0.05",
    ],
    "conv_reader_continuous_all_axes": [
        "network.rotation_reader=conv",
        "action.refinement_rotation_head=continuous",
        "augmentation.in_hand_rotation_deg=[15,15,45]",
    ],
}
"""VIHE designs by name: ``--set`` overrides of ``cpu-small`` (the ManiSkill workspace is set for all)."""

REFERENCES = ("stage0", "stage1", "stage2", "stage0_crop", "stage1_crop", "stage2_crop")
"""Reference learners: the stage whose renders a plain CNN reads, whole or in windows at the target."""

EVAL_SEED = 99_991
SYNTHETIC_OPTIONS = ("kinds", "yaw_deg", "tilt_deg", "eval_scenes")
"""The synthetic scenes' options (refused with ``--data``)."""
POOL_SEED = 424_243
"""``--scene-pool``' pool is drawn from ``POOL_SEED + --seed`` (never the held-out scenes' seed)."""
LANGUAGE_SEED = 7


def language_tokens(config, batch: int) -> Tensor:
    """One fixed instruction embedding for every scene (the probe has one task). ``-> (B, L, D)``."""
    g = torch.Generator().manual_seed(LANGUAGE_SEED)
    tokens = torch.randn(1, config.language.max_tokens, config.language.embedding_dim, generator=g) * 0.1
    return tokens.expand(batch, -1, -1)


def proprio(batch: int) -> Tensor:
    """Gripper open, fingers apart, the first decision. ``-> (B, 4)``."""
    return torch.tensor([[1.0, 0.04, 0.04, 1.0]]).expand(batch, 4)


class DemonstrationScenes:
    """The keyframe samples of one decision of real demonstrations (``folders``, read with
    ``config``'s data settings) as the probe's scenes: points, colors, valid, pose and the samples'
    own proprio."""

    def __init__(self, config, folders: list[str], decision: int, cache: str) -> None:
        self.dataset = load_datasets(config, folders, cache, keyframes_only=True, progress=False)
        self.indices = self.dataset.indices_at_decision(decision)
        if not self.indices:
            raise ConfigError(f"{', '.join(folders)}: no keyframe sample at decision {decision}", param="data")

    def _batch(self, indices: list[int], sample_seeds: list[int] | None = None) -> dict:
        b = self.dataset.batch(indices, random_instruction=False, sample_seeds=sample_seeds)
        keys = ("points", "colors", "valid", "pose", "proprio")
        return {**{k: b[k] for k in keys}, "kinds": ["demonstration"] * len(indices)}

    def batch(self, generator: torch.Generator, size: int) -> dict:
        """``size`` samples chosen uniformly with replacement, each with a point subset of its own
        draw (``data.max_points``), as ``vihe train`` draws them."""
        chosen = torch.randint(len(self.indices), (size,), generator=generator)
        seeds = torch.randint(2**62, (size,), generator=generator).tolist()
        return self._batch([self.indices[int(i)] for i in chosen], seeds)

    def held_out(self, size: int = 16) -> list[dict]:
        """Every sample once, in order, in batches of ``size`` (the same point subsets every call)."""
        return [self._batch(self.indices[i : i + size]) for i in range(0, len(self.indices), size)]


TURNED_DEG = 30.0
"""How far :func:`turned_about_target` turns the training scenes the ``--data`` rows also answer."""


def turned_about_target(batch: dict, degrees: float) -> dict:
    """The scenes of ``batch`` and their targets turned by ``degrees`` about the vertical through
    each target: the same scene seen from another heading, its rig's turn (relative to the target)
    unchanged. A head that reads the object in its views answers it as before; one that recalls a
    training scene's target heading and subtracts it from its rig's errs by the turn."""
    T = pose_to_matrix(batch["pose"].double())
    Rz = euler_to_matrix(torch.tensor([0.0, 0.0, math.radians(degrees)], dtype=torch.float64))
    pivot = T[:, None, :3, 3]
    points = (batch["points"].double() - pivot) @ Rz.T + pivot
    T_turned = make_transform(Rz @ T[:, :3, :3], T[:, :3, 3])
    pose = matrix_to_pose(T_turned).to(batch["pose"].dtype)
    return {**batch, "points": points.to(batch["points"].dtype), "pose": pose}


def training_source(args, spec: SceneSpec, demonstrations: DemonstrationScenes | None = None):
    """Where training batches come from: ``(generator, size) -> batch`` of fresh scenes, of
    ``--scene-pool``' fixed pool, or of the ``--data`` demonstrations."""
    if demonstrations is not None:
        return demonstrations.batch
    if not args.scene_pool:
        return lambda g, size: draw_batch(spec, g, size)
    pool = ScenePool(
        lambda g: draw_scene(spec, g), args.scene_pool, torch.Generator().manual_seed(POOL_SEED + args.seed)
    )
    return lambda g, size: pad_scenes(pool.choose(g, size))


def probe_config(overrides: list[str]) -> VIHEConfig:
    """``cpu-small`` in the probe's workspace with ``overrides`` (a demonstration folder's declared
    workspace and cameras among them replace the probe's)."""
    return load_config("cpu-small", [f"workspace={list(WORKSPACE)}", *overrides])


# ----------------------------------------------------------------------------------- metrics
def pose_errors(pred: Tensor, truth: Tensor) -> dict[str, Tensor]:
    """Per scene: rotation error (degrees), its extrinsic xyz Euler components in the target's frame
    (degrees, absolute), translation error (cm). ``(B, 7) x 2``."""
    Rp, Rt = pose_to_matrix(pred.double())[:, :3, :3], pose_to_matrix(truth.double())[:, :3, :3]
    return {
        "rotation_deg": torch.rad2deg(rotation_angle(Rp, Rt)).float(),
        "axes_deg": torch.rad2deg(matrix_to_euler(Rt.transpose(-1, -2) @ Rp)).abs().float(),
        "translation_cm": ((pred[:, :3] - truth[:, :3]).norm(dim=-1) * 100).float(),
    }


def summarise(errors: dict[str, Tensor]) -> dict:
    rot, trans = errors["rotation_deg"], errors["translation_cm"]
    return {
        "rotation_median_deg": round(float(rot.quantile(0.5)), 3),
        "rotation_mean_deg": round(float(rot.mean()), 3),
        "rotation_p90_deg": round(float(rot.quantile(0.9)), 3),
        "axes_median_deg": [round(float(a), 3) for a in errors["axes_deg"].quantile(0.5, dim=0)],
        "axes_p90_deg": [round(float(a), 3) for a in errors["axes_deg"].quantile(0.9, dim=0)],
        "translation_median_cm": round(float(trans.quantile(0.5)), 3),
        "within_2.5deg_3mm": round(float(((rot <= 2.5) & (trans <= 0.3)).float().mean()), 3),
    }


def cat_errors(parts: list[dict]) -> dict[str, Tensor]:
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


# --------------------------------------------------------------------------------------- VIHE
class HeldOutRigs:
    """The in-hand rigs every held-out pass over batch ``index`` of the held-out scenes shares: the
    first pass draws each stage's rig as training places it, from a fixed generator (:meth:`place`),
    the others replay them (:meth:`replay`); ``rigs[stage]`` the drawn ``(B, 7)``."""

    def __init__(self, policy: VIHEPolicy, pose: Tensor, index: int) -> None:
        self._place = policy.in_hand_rig_pose(pose, torch.Generator().manual_seed(EVAL_SEED + index))
        self.rigs: dict[int, Tensor] = {}

    def place(self, stage: int, previous) -> Tensor:
        self.rigs[stage] = self._place(stage, previous)
        return self.rigs[stage]

    def replay(self, stage: int, _previous) -> Tensor:
        return self.rigs[stage]


def random_directions(count: int, seed: int) -> Tensor:
    """``count`` unit vectors ``(count, 3)`` uniform on the sphere, from a generator seeded ``seed``."""
    direction = torch.randn(count, 3, generator=torch.Generator().manual_seed(seed))
    return direction / direction.norm(dim=1, keepdim=True)


def held_out_inputs(policy: VIHEPolicy, b: dict) -> tuple:
    """:meth:`VIHEPolicy.run_stages`' first six arguments for a held-out batch ``b`` (all stages)."""
    B = b["pose"].shape[0]
    state = policy.proprio_input(b.get("proprio", proprio(B)), None)
    return b["points"], b["colors"], b["valid"], state, language_tokens(policy.config, B), policy.config.num_stages


def evaluate_vihe(policy: VIHEPolicy, scenes: list[dict]) -> dict:
    """Both evaluation modes (module docstring) on the held-out ``scenes`` (batches)."""
    policy.eval()
    stages = policy.config.num_stages
    chained, perturbed, no_correction, centred = ([[] for _ in range(stages)] for _ in range(4))
    with torch.no_grad():
        for i, b in enumerate(scenes):
            args = held_out_inputs(policy, b)
            state = b.get("proprio", proprio(b["pose"].shape[0]))
            results = policy.act(b["points"], b["colors"], b["valid"], state, args[4])
            for s, r in enumerate(results):
                chained[s].append(pose_errors(r.pose, b["pose"]))
            rigs = HeldOutRigs(policy, b["pose"], i)
            for s, r in enumerate(policy.run_stages(*args, rigs.place)):
                perturbed[s].append(pose_errors(r.pose, b["pose"]))
                if s:
                    no_correction[s].append(pose_errors(rigs.rigs[s], b["pose"]))
            if policy.config.reads_at_position():  # ... and reading its windows at the true position
                for s, r in enumerate(policy.run_stages(*args, rigs.replay, target_position=b["pose"][:, :3])):
                    centred[s].append(pose_errors(r.pose, b["pose"]))
    policy.train()
    out = {"chained": {}, "at_perturbed_truth": {}}
    for s in range(stages):
        out["chained"][f"stage{s}"] = summarise(cat_errors(chained[s]))
        if s:
            entry = summarise(cat_errors(perturbed[s]))
            entry["no_correction_rotation_median_deg"] = summarise(cat_errors(no_correction[s]))["rotation_median_deg"]
            out["at_perturbed_truth"][f"stage{s}"] = entry
            if centred[s]:
                out.setdefault("at_perturbed_truth_windows_at_truth", {})[f"stage{s}"] = summarise(
                    cat_errors(centred[s])
                )
    return out


WINDOW_OFFSETS_PX = (0.0, 1.0, 2.0, 4.0)
"""How far off the true position :func:`evaluate_window_offsets` centres the windows, in pixels of
each stage's views (stage 2 of ``cpu-small``: 48 pixels over 25 cm, 0.52 cm a pixel)."""


def evaluate_window_offsets(policy: VIHEPolicy, scenes: list[dict], offsets_px=WINDOW_OFFSETS_PX) -> dict:
    """A design that reads at a position (:meth:`VIHEConfig.reads_at_position`) answering on the
    perturbed-truth rigs of :func:`evaluate_vihe` with its windows centred off the truth by a 3D
    offset ``k`` pixel lengths long (at most ``k`` pixels in each view, the windows cropped at the
    nearest pixel) in a random direction per scene (fixed per scene, the same for every ``k``): how fast its
    reading decays with the offset that acting's own decoded position brings. ``-> {"<k>px":
    {"stage<s>": summary}}`` for the in-hand stages."""
    policy.eval()
    stages, S = policy.config.num_stages, policy.config.rig.image_size
    errors = {k: [[] for _ in range(stages)] for k in offsets_px}
    with torch.no_grad():
        for i, b in enumerate(scenes):
            args, rigs = held_out_inputs(policy, b), HeldOutRigs(policy, b["pose"], i)
            direction = random_directions(b["pose"].shape[0], EVAL_SEED + 7 * i + 3)
            for n, k in enumerate(offsets_px):

                def off_truth(_stage, half, _decoded, k=k, direction=direction, b=b):
                    return b["pose"][:, :3] + direction * (k * 2.0 * half / S)

                place = rigs.replay if n else rigs.place  # every offset on the same rigs
                for s, r in enumerate(policy.run_stages(*args, place, target_position=off_truth)):
                    errors[k][s].append(pose_errors(r.pose, b["pose"]))
    policy.train()
    in_hand = range(1, stages)
    return {f"{k:g}px": {f"stage{s}": summarise(cat_errors(errors[k][s])) for s in in_hand} for k in offsets_px}


def optimisation_step(policy: VIHEPolicy, batch: dict, generator, optimizer, scheduler, settings, autocast):
    """One step as training takes it: the loss under ``autocast``, backward, the gradient clipped to
    ``settings.grad_clip``, the optimiser and its schedule. ``-> (loss, info)`` of the forward."""
    with autocast:
        loss, info = policy(batch, generator=generator)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), settings.grad_clip)
    optimizer.step()
    scheduler.step()
    return loss, info


TRAIN_SET_KEYS = (
    "lr",
    "batch_size",
    "warmup_steps",
    "weight_decay",
    "final_lr_fraction",
    "optimizer",
    "grad_clip",
    "precision",
    "init_from",
    "init_reshaped",
)
"""The training settings the probe's VIHE rows act on (the others, such as ``seed`` or
``decision_weights``, belong to ``vihe train``'s data and logging)."""


def training_settings(overrides: list[str]) -> TrainingConfig:
    """``cpu-small``'s optimisation settings with ``--train-set`` overrides (``key=value``, keys of
    :data:`TRAIN_SET_KEYS`; values checked and typed as ``vihe train --set training.KEY=VALUE``)."""
    for item in overrides:
        key = item.partition("=")[0].strip()
        if key not in TRAIN_SET_KEYS:
            raise ConfigError(
                f"{item!r}: {key!r} is not a setting the probe trains with; expected one of "
                f"{', '.join(TRAIN_SET_KEYS)} (no 'training.' prefix)",
                param="train_set",
            )
    return apply_overrides(TRAINING_PRESETS["cpu-small"], overrides)


def train_vihe(args, config: VIHEConfig, spec: SceneSpec, scenes: list[dict], log, demonstrations=None) -> dict:
    torch.manual_seed(args.seed)
    next_batch = training_source(args, spec, demonstrations)
    policy = VIHEPolicy(config, language=None)
    settings = training_settings(args.train_set)
    init = None
    if settings.init_from:
        report = initialise_from(policy, settings.init_from, settings.init_reshaped)
        init = {k: report[k] if not isinstance(report[k], list) else len(report[k]) for k in report}
    steps = math.ceil(args.samples / settings.batch_size)
    optimizer = build_optimizer(policy.parameters(), settings)
    scheduler = build_scheduler(optimizer, settings, steps)
    autocast = autocast_for(settings.precision, torch.device("cpu"))
    seen_scenes, turned_scenes = [], []
    if demonstrations is not None:  # read once: the training scenes every evaluation also answers
        seen_scenes = demonstrations.held_out()
        turned_scenes = [turned_about_target(b, TURNED_DEG) for b in seen_scenes]
    curve, losses, start = [], [], time.time()
    policy.train()
    for step in range(steps):
        g = step_generator(args.seed, step)
        b = next_batch(g, settings.batch_size)
        B = b["pose"].shape[0]
        batch = {
            "points": b["points"],
            "colors": b["colors"],
            "valid": b["valid"],
            "proprio": b.get("proprio", proprio(B)),
            "language": language_tokens(policy.config, B),
            "pose": b["pose"],
            "open": torch.zeros(B, dtype=torch.long),
            "collision": torch.ones(B, dtype=torch.long),
        }
        if args.scene_augmentation:
            augment_batch(batch, policy.config, g)
        _, info = optimisation_step(policy, batch, g, optimizer, scheduler, settings, autocast)
        losses.append({k: float(v) for k, v in info.items() if k.endswith("rotation") or k == "loss"})
        seen = (step + 1) * settings.batch_size
        out_of_time = bool(args.max_minutes) and time.time() - start > args.max_minutes * 60
        # every --eval-every samples, at the end, and where --max-minutes stops the run
        if seen % args.eval_every < settings.batch_size or step == steps - 1 or out_of_time:
            window = losses[-100:]
            mean_loss = {k: round(sum(w[k] for w in window) / len(window), 4) for k in window[0]}
            point = {"samples": seen, "seconds": round(time.time() - start, 1), "train_loss_last_100": mean_loss}
            point.update(evaluate_vihe(policy, scenes))
            if demonstrations is not None:  # learnt by heart, or read? (turned_about_target)
                point["training_scenes"] = evaluate_vihe(policy, seen_scenes)
                point[f"training_scenes_turned_{TURNED_DEG:g}deg"] = evaluate_vihe(policy, turned_scenes)
            curve.append(point)
            log(point)
        if out_of_time:
            log(f"stopped at {seen} samples: --max-minutes {args.max_minutes}")
            break
    # The same weights acting with sub-pixel translation decoding (how much of the position error
    # is the candidate grid's).
    trained = policy.config
    policy.config = trained.replace(action=dataclasses.replace(trained.action, translation_decoding="local_mean"))
    local_mean = evaluate_vihe(policy, scenes)["chained"]
    policy.config = trained
    offsets = evaluate_window_offsets(policy, scenes) if trained.reads_at_position() else None
    if args.save_policy:
        policy.save_pretrained(args.save_policy)
    return {
        "samples_trained": seen,  # fewer than --samples where --max-minutes stopped the run
        "extra_overrides": args.set,
        "optimisation": "cpu-small preset" + (f" with {' '.join(args.train_set)}" if args.train_set else ""),
        "training_settings": to_dict(settings),
        "init_from": init,
        "curve": curve,
        "final_with_local_mean_decoding": local_mean,
        "final_windows_off_truth": offsets,
    }


# --------------------------------------------------------------------------------- references
def render_inputs(config, b: dict, stage: int, rig_pose: Tensor | None):
    """The network input of one stage's five views, as VIHE renders it, and the cameras.
    ``-> (B, 5, 10, S, S), OrthographicCameras``."""
    ws, S, B = Workspace(tuple(config.workspace)), config.rig.image_size, b["pose"].shape[0]
    if stage == 0:
        cams = workspace_rig(ws, S, B)
        T = make_transform(torch.eye(3).expand(B, 3, 3), torch.tensor(ws.center).expand(B, 3))
        half = ws.half_size
    else:
        T = in_hand_frame(rig_pose, config.rig.rotate_with_gripper, config.rig.in_hand_frame)
        half = stage_half_size(ws, stage, config.rig.zoom)
        cams = cube_rig(T, half, S, config.rig.in_hand_placement)
    render = rasterize(b["points"], b["colors"], cams, valid=b["valid"], splat_radius=config.rig.splat_radius)
    return stage_input(render.images, render.mask, torch.linalg.inv(T), torch.full((B,), half), cams.far), cams


CROP = 24
"""Pixels per side of ``reference:<stage>_crop``'s window around the target in each view."""


def crop_at_target(x: Tensor, cams, position: Tensor) -> Tensor:
    """Each view's ``CROP``-pixel window centred on the target's projection (zeros outside the image
    and in the views that do not see it): what a head pooling at the position could read, cut as
    the window reader cuts it (:func:`vihe.policies.vihe.heads.crop_windows`).
    ``x (B, V, C, S, S), position (B, 3) -> (B, V, C, CROP, CROP)``."""
    uv, depth = cams.project(position[:, None].float())
    return crop_windows(x, uv[:, :, 0], cams.in_view(uv, depth)[..., 0], CROP)


class ReferenceCNN(nn.Module):
    """Five views through one small CNN (stride 2 three times, the layout kept by flattening),
    concatenated, an MLP to a 6D rotation. ``(B, 5, 10, S, S) -> (B, 3, 3)``."""

    def __init__(self, image_size: int, width: int = 32) -> None:
        super().__init__()
        self.encoder = nn.Sequential(
            nn.Conv2d(10, width, 5, 2, 2),
            nn.GELU(),
            nn.Conv2d(width, 2 * width, 3, 2, 1),
            nn.GELU(),
            nn.Conv2d(2 * width, 2 * width, 3, 2, 1),
            nn.GELU(),
        )
        side = math.ceil(image_size / 8)
        self.mlp = nn.Sequential(nn.Linear(5 * 2 * width * side * side, 256), nn.GELU(), nn.Linear(256, 6))
        with torch.no_grad():  # start at the identity
            self.mlp[-1].bias.copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0]))

    def forward(self, x: Tensor) -> Tensor:
        B = x.shape[0]
        return rotation_6d_to_matrix(self.mlp(self.encoder(x.flatten(0, 1)).reshape(B, -1)))


def train_reference(
    args, which: str, config: VIHEConfig, spec: SceneSpec, scenes: list[dict], log, demonstrations=None
) -> dict:
    torch.manual_seed(args.seed)
    next_batch = training_source(args, spec, demonstrations)
    stage, _, crop = which.partition("_")
    stage = int(stage.removeprefix("stage"))
    model = ReferenceCNN(CROP if crop else config.rig.image_size)
    settings = TRAINING_PRESETS["cpu-small"]
    batch_size = settings.batch_size
    steps = math.ceil(args.samples / batch_size)
    scheduler = None
    if args.reference_optimizer == "lamb":  # VIHE's optimisation: LAMB, warm-up and cosine, clipping
        optimizer = build_optimizer(model.parameters(), settings)
        scheduler = build_scheduler(optimizer, settings, steps)
    else:
        optimizer = torch.optim.AdamW(model.parameters(), lr=args.reference_lr)
    aug = config.augmentation

    def inputs_and_target(b: dict, g: torch.Generator) -> tuple[Tensor, Tensor]:
        R_gt = pose_to_matrix(b["pose"])[:, :3, :3]
        if stage == 0:
            x, cams = render_inputs(config, b, 0, None)
            target = R_gt
        else:  # the stage's rig at the ground truth perturbed as training perturbs it; its turn
            place = in_hand_rig_placement(
                b["pose"],
                g,
                enabled=True,
                translation=tuple(aug.in_hand_translation),
                rotation_deg=tuple(aug.in_hand_rotation_deg),
                distribution=aug.in_hand_rotation_distribution,
                frame=aug.in_hand_rotation_frame,
            )
            rig = place(stage, None)
            x, cams = render_inputs(config, b, stage, rig)
            target = pose_to_matrix(rig)[:, :3, :3].transpose(-1, -2) @ R_gt
        if crop:
            x = crop_at_target(x, cams, b["pose"][:, :3])
        return x, target

    def evaluate() -> dict:
        model.eval()
        errs = []
        with torch.no_grad():
            for i, b in enumerate(scenes):
                x, target = inputs_and_target(b, torch.Generator().manual_seed(EVAL_SEED + i))
                errs.append(torch.rad2deg(rotation_angle(model(x).double(), target.double())).float())
        model.train()
        err = torch.cat(errs)
        return {
            "rotation_median_deg": round(float(err.quantile(0.5)), 3),
            "rotation_mean_deg": round(float(err.mean()), 3),
            "rotation_p90_deg": round(float(err.quantile(0.9)), 3),
        }

    curve, losses, start = [], [], time.time()
    for step in range(steps):
        g = step_generator(args.seed, step)
        b = next_batch(g, batch_size)
        if args.scene_augmentation:
            b.setdefault("proprio", proprio(batch_size))  # augment_batch's time jitter shifts it
            augment_batch(b, config, g)
        x, target = inputs_and_target(b, g)
        loss = ((model(x) - target) ** 2).sum((-1, -2)).mean()  # chordal: smooth, as 6D regressors train
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if scheduler is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), settings.grad_clip)
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        losses.append(float(loss.detach()))
        seen = (step + 1) * batch_size
        out_of_time = bool(args.max_minutes) and time.time() - start > args.max_minutes * 60
        if seen % args.eval_every < batch_size or step == steps - 1 or out_of_time:  # (as train_vihe)
            point = {
                "samples": seen,
                "seconds": round(time.time() - start, 1),
                "train_loss_last_100": round(sum(losses[-100:]) / len(losses[-100:]), 4),
                "held_out": evaluate(),
            }
            curve.append(point)
            log(point)
        if out_of_time:
            log(f"stopped at {seen} samples: --max-minutes {args.max_minutes}")
            break
    target = "the absolute rotation" if stage == 0 else f"the stage-{stage} rig's turn"
    target += f" from stage {stage}'s renders" + (f", {CROP}-pixel windows at the target" if crop else "")
    optimiser = "cpu-small's LAMB schedule" if scheduler is not None else f"AdamW {args.reference_lr}"
    return {
        "regresses": target,
        "optimiser": optimiser,
        "config_overrides": args.set,
        "samples_trained": seen,
        "curve": curve,
    }


# -------------------------------------------------------------------------------------- main
def scene_blind_error(spec: SceneSpec, scenes: list[dict], demonstrations: DemonstrationScenes | None = None) -> float:
    """Median rotation error of one fixed answer (the chordal mean of 512 training targets, or of
    every ``--data`` sample's)."""
    if demonstrations is not None:
        poses = torch.cat([b["pose"] for b in demonstrations.held_out(64)])
    else:
        poses = draw_batch(spec, torch.Generator().manual_seed(12345), 512)["pose"]
    M = pose_to_matrix(poses)[:, :3, :3].double().mean(0)
    U, _, Vh = torch.linalg.svd(M)
    mean = U @ torch.diag(torch.tensor([1.0, 1.0, float(torch.det(U @ Vh))], dtype=torch.float64)) @ Vh
    truth = torch.cat([pose_to_matrix(s["pose"])[:, :3, :3] for s in scenes]).double()
    return round(float(torch.rad2deg(rotation_angle(mean.expand_as(truth), truth)).median()), 2)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--design", required=True, help=f"vihe:<{'|'.join(DESIGNS)}> or reference:<{'|'.join(REFERENCES)}>"
    )
    parser.add_argument("--set", action="append", default=[], help="more config overrides (key=value)")
    parser.add_argument(
        "--train-set",
        action="append",
        default=[],
        help="VIHE designs: overrides of cpu-small's optimisation settings (key=value without vihe train's "
        "'training.' prefix, e.g. lr=1e-3, batch_size=8, init_from=pretrained, init_reshaped=fresh)",
    )
    parser.add_argument("--samples", type=int, default=8000)
    parser.add_argument("--eval-every", type=int, default=2000)
    parser.add_argument("--eval-scenes", type=int, default=96)
    parser.add_argument("--yaw-deg", type=float, default=60.0)
    parser.add_argument("--tilt-deg", type=float, default=10.0)
    parser.add_argument(
        "--kinds", default=",".join(OBJECT_KINDS), help=f"objects drawn, comma-separated, of {', '.join(ALL_KINDS)}"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--scene-pool",
        type=int,
        default=0,
        help="train on a fixed pool of this many scenes, drawn with replacement (0: every sample a fresh scene)",
    )
    parser.add_argument(
        "--scene-augmentation",
        action="store_true",
        help="vihe train's augmentations (the design's augmentation.scene*, colour noise, time jitter) on "
        "every training batch",
    )
    parser.add_argument("--data", nargs="+", help="train on these demonstrations' samples of --decision")
    parser.add_argument("--eval-data", nargs="+", help="with --data: the held-out demonstrations")
    parser.add_argument("--decision", type=int, default=0, help="with --data: which decision (0: the first)")
    parser.add_argument("--reference-lr", type=float, default=1e-3)
    parser.add_argument("--reference-optimizer", choices=("adamw", "lamb"), default="adamw")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--max-minutes", type=float, default=None)
    parser.add_argument("--json", required=True)
    parser.add_argument(
        "--save-policy", help="VIHE designs: save the trained policy to this folder (as vihe train saves one)"
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    kind, _, name = args.design.partition(":")
    known = kind == "vihe" and name in DESIGNS or kind == "reference" and name in REFERENCES
    if not known:
        choices = f"vihe:<{'|'.join(DESIGNS)}> or reference:<{'|'.join(REFERENCES)}>"
        parser.error(f"--design {args.design!r}: expected {choices}")
    if args.save_policy and kind != "vihe":
        parser.error("--save-policy: only VIHE designs train a policy")
    if args.train_set:
        if kind != "vihe":
            parser.error("--train-set: only VIHE designs train with VIHE's optimisation settings")
        try:
            settings = training_settings(args.train_set)
            if settings.init_from:
                init_weights_path(settings.init_from)  # a wrong name fails before any scene is drawn
        except VIHEError as exc:
            parser.error(f"--train-set: {exc}")
    if args.scene_pool < 0:
        parser.error(f"--scene-pool: expected a number of scenes >= 0, got {args.scene_pool}")
    if bool(args.data) != bool(args.eval_data):
        parser.error("--data and --eval-data: give both (training and held-out demonstrations) or neither")
    if args.data and args.scene_pool:
        parser.error("--data and --scene-pool: one source of training scenes")
    if args.data:
        require_folders(args.data + args.eval_data)
        if set(map(os.path.realpath, args.data)) & set(map(os.path.realpath, args.eval_data)):
            parser.error("--data and --eval-data: the held-out demonstrations must not be the training ones")
        synthetic = [f"--{k.replace('_', '-')}" for k in SYNTHETIC_OPTIONS if getattr(args, k) != parser.get_default(k)]
        if synthetic:
            parser.error(f"{', '.join(synthetic)}: the synthetic scenes' options do nothing with --data")
    elif args.decision != 0:
        parser.error("--decision: only with --data (the synthetic scenes have one decision)")
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
    unknown = sorted(set(kinds) - set(ALL_KINDS))
    if unknown or not kinds:
        parser.error(f"--kinds {args.kinds!r}: expected some of {', '.join(ALL_KINDS)}")
    spec = SceneSpec(kinds=kinds, yaw_deg=args.yaw_deg, tilt_deg=args.tilt_deg)
    demonstrations = None
    # demonstrations are read, and the design trained, with the workspace and cameras they declare
    # and the design's data settings (--set data.*)
    declared = declared_settings(args.data + args.eval_data) if args.data else []
    try:
        config = probe_config(declared + (DESIGNS[name] if kind == "vihe" else []) + args.set)
    except VIHEError as exc:
        parser.error(str(exc))
    with tempfile.TemporaryDirectory() as cache:
        if args.data:
            try:
                demonstrations = DemonstrationScenes(config, args.data, args.decision, cache)
                scenes = DemonstrationScenes(config, args.eval_data, args.decision, cache).held_out()
            except VIHEError as exc:
                parser.error(str(exc))
        else:
            g = torch.Generator().manual_seed(EVAL_SEED)
            scenes = [draw_batch(spec, g, 16) for _ in range(math.ceil(args.eval_scenes / 16))]
        run(args, kind, name, config, spec, scenes, demonstrations)


def run(args, kind: str, name: str, config: VIHEConfig, spec: SceneSpec, scenes: list[dict], demonstrations) -> None:
    """Train the design on its source, evaluate on ``scenes`` along the way, write the report."""

    partial: list[dict] = []

    def log(point) -> None:
        print(point if isinstance(point, str) else {k: point[k] for k in ("samples", "seconds")}, flush=True)
        if not isinstance(point, str):  # the curve so far, in case the run is stopped
            partial.append(point)
            write_json(args.json, {"design": args.design, "partial": True, "curve": partial})
        if not isinstance(point, str):
            for mode in ("chained", "at_perturbed_truth", "held_out"):
                if mode in point:
                    print(f"  {mode}: {point[mode]}", flush=True)
            for seen in (k for k in point if k.startswith("training_scenes")):
                print(f"  {seen}, at the perturbed truth: {point[seen]['at_perturbed_truth']}", flush=True)

    start = time.time()
    if kind == "vihe":
        result = {
            "config_overrides": DESIGNS[name] + args.set,
            **train_vihe(args, config, spec, scenes, log, demonstrations),
        }
    else:
        result = train_reference(args, name, config, spec, scenes, log, demonstrations)
    write_json(
        args.json,
        {
            "design": args.design,
            "scenes": (
                {"data": args.data, "eval_data": args.eval_data, "decision": args.decision}
                if demonstrations is not None
                else {"yaw_deg": spec.yaw_deg, "tilt_deg": spec.tilt_deg, "kinds": list(spec.kinds)}
            ),
            "samples": args.samples,
            "eval_scenes": sum(s["pose"].shape[0] for s in scenes),
            "seed": args.seed,
            "scene_pool": None if demonstrations is not None else args.scene_pool or "fresh",
            "scene_augmentation": args.scene_augmentation,
            "threads": torch.get_num_threads(),
            "scene_blind_rotation_median_deg": scene_blind_error(spec, scenes, demonstrations),
            "minutes": round((time.time() - start) / 60, 2),
            **result,
        },
    )


if __name__ == "__main__":
    main()
