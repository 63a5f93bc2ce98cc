"""A sanity check that can fail: cpu-small, trained briefly on one real episode, must reproduce that
episode's own keyframe actions, and its last stage must be more precise than its first.

About 2 minutes on 2 CPU cores. The thresholds sit well inside what the model reaches at this
budget (see the closing figures in the README's "Learning" section) and far from what an untrained
or broken model gives (a stage that cannot learn, targets in the wrong frame, a rig that does not
follow the pose: tens of centimetres and degrees).
"""

from __future__ import annotations

from vihe.evaluation.offline import evaluate_offline
from vihe.policies.vihe.configuration import load_config
from vihe.policies.vihe.policy import VIHEPolicy
from vihe.training.loop import load_datasets, train

STEPS = 100
MAX_STAGE2_TRANSLATION_CM = 2.0  # median over the episode's keyframe decisions
MAX_STAGE2_ROTATION_DEG = 10.0  # mean


def test_cpu_small_fits_one_episode_and_refines_it(episodes_dir, sample_cache, tmp_path):
    episode = episodes_dir / "episode0"
    # The in-hand stages keep their training-time rig perturbation; the scene augmentation is off
    # so that the check is about fitting, not generalising.
    config = load_config("cpu-small", ["augmentation.scene=false", "training.seed=0"])
    run = tmp_path / "run"
    train(config, [episode], run, STEPS, cache_dir=sample_cache, progress=False)
    policy = VIHEPolicy.from_pretrained(run)
    dataset = load_datasets(policy.config, [episode], sample_cache, keyframes_only=True, progress=False)
    report = evaluate_offline(policy, dataset, progress=False)
    first, last = report["stage0"], report["stage2"]
    summary = {s: (round(report[s]["trans_err_cm_median"], 2), round(report[s]["rot_err_deg_mean"], 1))
               for s in ("stage0", "stage1", "stage2")}
    assert last["trans_err_cm_median"] <= MAX_STAGE2_TRANSLATION_CM, summary
    assert last["rot_err_deg_mean"] <= MAX_STAGE2_ROTATION_DEG, summary
    assert last["trans_err_cm_median"] < first["trans_err_cm_median"], summary
    assert last["open_acc"] == 1.0, summary
