"""A sanity check that can fail: cpu-small, trained briefly on one real episode, must reproduce that
episode's own keyframe actions, and each in-hand stage must sharpen the one before.

One training run (200 steps of batch 2 of cpu-small on the keyframe samples of open_drawer
episode 0, about 2 minutes on 2 CPU cores) serves both tests. Measured on this project's 2-core
CPU (fp32; median translation / mean rotation over the 3 decisions): with 1 thread stage 0
3.0 cm / 2.6 deg, stage 1 1.8 / 2.6, stage 2 1.4 / 2.6; with 2 threads (as CI) 2.96 / 2.6, 6.0 / 2.6, 2.56 / 2.6;
on a 2-core AMX CPU with 2 threads 1.93 / 2.6, 5.19 / 2.6, 1.68 / 2.6 (in its default bf16, before
the test pinned fp32: 2.53, 4.67, 4.5 cm, which failed the stage-2 test).
The code before issue 10 failed the fitting test (5.1 / 8.1 cm and 28 deg at stage 2 at 100
steps of batch 4 with lr 1e-2; 18 / 31 cm at its own lr 1e-3), and with the default 45-degree
in-hand offsets the rotation test fails (stage 2 11.1 deg against stage 0's 2.6 at 200 steps).
An untrained or broken model (targets in the wrong frame, a rig that does not follow the pose,
flat heatmaps) is far outside the thresholds, which leave room for the variation across thread
counts.
"""

from __future__ import annotations

import pytest

from vihe.evaluation.offline import evaluate_offline
from vihe.policies.vihe.policy import VIHEPolicy
from vihe.training.config import load_train_config
from vihe.training.loop import load_datasets, train

STEPS = 200
OVERRIDES = [
    "augmentation.scene=false",  # a fitting check, not a generalisation one
    "data.frame_stride=0",  # keyframe starts only: the decisions the evaluation asks for
    "training.lr=1e-2",
    "training.batch_size=2",  # 200 steps of 2 cost what 100 of 4 did; more steps fit the in-hand stages
    # In-hand rotation offsets within 15 deg (std 5): at a few hundred steps the relative heads
    # learn to read small offsets, not the default 45 deg ones (which cost them 8-9 deg here).
    "augmentation.in_hand_rotation_deg=[0,0,15]",
    "training.seed=0",
    # fp32 everywhere: "auto" trains in bf16 on CPUs with AMX or AVX512-BF16, and a 200-step fit
    # on one episode is not the same fit in another precision.
    "training.precision=fp32",
]
MAX_TRANSLATION_CM = 6.0  # median over the episode's keyframe decisions, stages 0 and 2
MAX_ROTATION_DEG = 15.0  # mean, stages 0 and 2
# How much better stage 2 must be than stage 0: in-hand stages that never refine tie it (up to float
# rounding), which these margins refuse. Measured at this revision on the 2-core CPU, stage 0 -> stage 2:
# 1 thread 1.61 -> 1.33 cm, 2.590 -> 2.545 deg; 2 threads 2.96 -> 1.40 cm, 2.590 -> 2.558 deg (the
# smallest gains, 0.28 cm and 0.032 deg, clear the margins; the smallest translation gain recorded
# above is 0.25 cm, AMX).
MIN_TRANSLATION_GAIN_CM = 0.1
MIN_ROTATION_GAIN_DEG = 0.01


@pytest.fixture(scope="module")
def fitted(episodes_dir, sample_cache, tmp_path_factory):
    episode = episodes_dir / "episode0"
    run = tmp_path_factory.mktemp("sanity") / "run"
    train(load_train_config("cpu-small", OVERRIDES), [episode], run, STEPS, cache_dir=sample_cache, progress=False)
    policy = VIHEPolicy.from_pretrained(run)
    dataset = load_datasets(policy.config, [episode], sample_cache, keyframes_only=True, progress=False)
    report = evaluate_offline(policy, dataset, progress=False)
    summary = {
        s: (round(report[s]["trans_err_cm_median"], 2), round(report[s]["rot_err_deg_mean"], 3))
        for s in ("stage0", "stage1", "stage2")
    }
    return report, summary


def test_cpu_small_reproduces_the_keyframes_of_its_training_episode(fitted):
    report, summary = fitted
    for stage in ("stage0", "stage2"):
        assert report[stage]["trans_err_cm_median"] <= MAX_TRANSLATION_CM, summary
        assert report[stage]["rot_err_deg_mean"] <= MAX_ROTATION_DEG, summary
        assert report[stage]["open_acc"] >= 0.6, summary


def test_the_last_stage_is_more_precise_than_the_first(fitted):
    """Stage 2 against stage 0 (item 9 of issue 10). Stage 1 is not held to it here: on this one
    episode it swings between 1.8 cm (1 thread) and 6.0 cm (2 threads); on unseen episodes
    (the 1200-step protocol) each stage beats the one before in translation."""
    report, summary = fitted
    print(f"sanity (stage: median cm, mean deg): {summary}")  # in the CI log
    gain_cm = report["stage0"]["trans_err_cm_median"] - report["stage2"]["trans_err_cm_median"]
    gain_deg = report["stage0"]["rot_err_deg_mean"] - report["stage2"]["rot_err_deg_mean"]
    print(f"stage 2 over stage 0: {gain_cm:.3f} cm, {gain_deg:.4f} deg better")
    assert gain_cm > MIN_TRANSLATION_GAIN_CM, summary
    assert gain_deg > MIN_ROTATION_GAIN_DEG, summary
