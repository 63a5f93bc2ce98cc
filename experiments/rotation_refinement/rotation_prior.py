"""How much of the offline protocol's rotation target a scene-blind answer already meets.

On the fixed offline protocol (``learning_protocol.py``: RLBench open_drawer episodes 0-3 train,
4-5 test, every sample start as the protocol's ``all_frames``), the rotation error of answers
that never look at the test scene: the training target nearest to each test target (the best any
memoriser could do), the training target nearest in *position* (a policy that finds the place and
recalls that keyframe's rotation), and a training target drawn at random (the mean over all).
A policy whose rotation error is above these is not yet reading what it could simply recall;
one below the second reads orientation from the scene.

    .venv/bin/python -m experiments.rotation_refinement.rotation_prior \
        [--json experiments/rotation_refinement/results/rotation_prior.json]
    .venv/bin/python -m experiments.rotation_refinement.rotation_prior --data outputs/recipe/demos/PlugCharger-v1 ...

With ``--data`` (demonstration folders, e.g. the recipe's), per folder and keyframe by keyframe:
the rotation error of answering with the same keyframe of another demonstration (a memoriser
that knows which keyframe it is at but not the scene): the mean over the other demonstrations
and the best of them. A policy above the mean has not learned to read the scene's orientation.
"""

from __future__ import annotations

import argparse
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import EPISODES, require_folders, write_json
from benchmarks.learning_protocol import TEST, TRAIN


def targets(config, episodes: list[int]):
    """``(poses (N, 7) float64)`` of every sample start of ``episodes``, as ``config`` samples them."""
    from vihe.training.loop import load_datasets

    dataset = load_datasets(config, [EPISODES / f"episode{i}" for i in episodes], None, progress=False)
    return dataset.batch(range(len(dataset)), random_instruction=False)["pose"].double()


def same_keyframe_prior(folder: str, config) -> dict:
    """Rotation error (deg) of each keyframe against the same keyframe of the other episodes."""
    import torch

    from vihe.geometry.se3 import quat_angle
    from vihe.training.loop import load_datasets

    dataset = load_datasets(config, [folder], None, keyframes_only=True, progress=False)
    poses = dataset.batch(range(len(dataset)), random_instruction=False)["pose"].double()
    episode = torch.tensor([e for e, _ in dataset.index])
    step = torch.tensor([i for _, i in dataset.index])
    means, bests = [], []
    for n in range(len(poses)):
        others = ((step == step[n]) & (episode != episode[n])).nonzero()[:, 0]
        if len(others) == 0:
            continue
        angle = torch.rad2deg(quat_angle(poses[n, 3:].expand(len(others), 4), poses[others, 3:]))
        means.append(angle.mean())
        bests.append(angle.min())
    means, bests = torch.stack(means), torch.stack(bests)
    return {
        "keyframes": len(means),
        "episodes": int(episode.max()) + 1,
        "another_episode_same_keyframe_deg": {"mean": float(means.mean()), "median": float(means.median())},
        "best_other_episode_same_keyframe_deg": {"mean": float(bests.mean())},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", default=None, help="default: rotation_prior[_demos].json in the study's results/")
    parser.add_argument("--data", nargs="+", help="demonstration folders instead of the offline protocol")
    args = parser.parse_args()
    results = HERE / "results"

    import torch

    from vihe.geometry.se3 import quat_angle
    from vihe.training.config import load_train_config

    config = load_train_config("cpu-small", []).policy
    if args.data:
        from vihe.training.loop import load_training_config

        require_folders(args.data, distinct_names=True)
        result = {}
        for folder in args.data:  # each folder with the workspace and cameras it declares
            declared = load_training_config("cpu-small", [folder])[0].policy
            result[Path(folder).name] = same_keyframe_prior(folder, declared)
        for name, entry in result.items():
            print(name, entry)
        write_json(args.json or results / "rotation_prior_demos.json", result)
        return
    test, train = targets(config, TEST), targets(config, TRAIN)
    pairs = torch.rad2deg(
        quat_angle(test[:, None, 3:].expand(-1, len(train), 4), train[None, :, 3:].expand(len(test), -1, 4))
    )  # (test, train) degrees
    by_position = pairs.gather(1, torch.cdist(test[:, :3], train[:, :3]).argmin(1, keepdim=True))[:, 0]
    result = {
        "protocol": {"train": TRAIN, "test": TEST, "samples": "every sample start (all_frames)"},
        "test_samples": len(test),
        "train_samples": len(train),
        "nearest_training_rotation_deg": {"mean": float(pairs.min(1).values.mean())},
        "rotation_of_nearest_training_position_deg": {
            "mean": float(by_position.mean()),
            "median": float(by_position.median()),
        },
        "random_training_rotation_deg": {"mean": float(pairs.mean())},
    }
    print(
        f"nearest training rotation {result['nearest_training_rotation_deg']['mean']:.1f} deg; "
        f"rotation at the nearest training position {by_position.mean():.1f} (median {by_position.median():.1f}); "
        f"a random training rotation {pairs.mean():.1f}"
    )
    write_json(args.json or results / "rotation_prior.json", result)


if __name__ == "__main__":
    main()
