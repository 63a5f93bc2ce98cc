"""A sanity check that can fail: cpu-small, trained briefly on one real episode, must reproduce that
episode's own keyframe actions.

One training run (100 steps of cpu-small on the keyframe samples of open_drawer episode 0, about
2 minutes on 2 CPU cores) serves both tests. Measured on this project's 2-core CPU (fp32; median
translation / mean rotation): with 1 thread stage 0 1.7 cm / 2.6 deg, stage 1 4.0 / 2.6, stage 2
1.9 / 9.5; with 2 threads (as CI) 2.96 / 2.6, 2.36 / 2.6, 4.18 / 9.5, and one of the three gripper
decisions wrong. An untrained or broken model (targets in the wrong frame, a rig that does not
follow the pose, a learning rate that leaves the heatmaps flat: 100 steps at the old lr gave
22-28 cm) is far outside the thresholds, which leave room for the variation across thread counts.
"""

from __future__ import annotations

import pytest

from vihe.evaluation.offline import evaluate_offline
from vihe.policies.vihe.configuration import load_config
from vihe.policies.vihe.policy import VIHEPolicy
from vihe.training.loop import load_datasets, train

STEPS = 100
OVERRIDES = [
    "augmentation.scene=false",  # a fitting check, not a generalisation one
    "data.frame_stride=0",  # keyframe starts only: the decisions the evaluation asks for
    "training.lr=1e-2",
    "training.seed=0",
]
MAX_TRANSLATION_CM = 6.0  # median over the episode's keyframe decisions, stages 0 and 2
MAX_ROTATION_DEG = 15.0  # mean, stages 0 and 2


@pytest.fixture(scope="module")
def fitted(episodes_dir, sample_cache, tmp_path_factory):
    episode = episodes_dir / "episode0"
    run = tmp_path_factory.mktemp("sanity") / "run"
    train(load_config("cpu-small", OVERRIDES), [episode], run, STEPS, cache_dir=sample_cache, progress=False)
    policy = VIHEPolicy.from_pretrained(run)
    dataset = load_datasets(policy.config, [episode], sample_cache, keyframes_only=True, progress=False)
    report = evaluate_offline(policy, dataset, progress=False)
    summary = {
        s: (round(report[s]["trans_err_cm_median"], 2), round(report[s]["rot_err_deg_mean"], 1))
        for s in ("stage0", "stage1", "stage2")
    }
    return report, summary


def test_cpu_small_reproduces_the_keyframes_of_its_training_episode(fitted):
    report, summary = fitted
    for stage in ("stage0", "stage2"):
        assert report[stage]["trans_err_cm_median"] <= MAX_TRANSLATION_CM, summary
        assert report[stage]["rot_err_deg_mean"] <= MAX_ROTATION_DEG, summary
        assert report[stage]["open_acc"] >= 0.6, summary


@pytest.mark.xfail(
    strict=True,
    reason="at this budget the in-hand stages do not refine yet (stage 2 1.9-4.2 cm vs stage "
    "0 1.7-3.0 cm, 9.5 vs 2.6 deg): open in issue 10, item 9",
)
def test_the_last_stage_is_more_precise_than_the_first(fitted):
    report, summary = fitted
    assert report["stage2"]["trans_err_cm_median"] < report["stage0"]["trans_err_cm_median"], summary
    assert report["stage2"]["rot_err_deg_mean"] <= report["stage0"]["rot_err_deg_mean"], summary
