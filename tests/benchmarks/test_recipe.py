"""``benchmarks/recipe``: where perturbed demonstrations go and the commands that remake a run."""

from argparse import Namespace
from pathlib import Path

from benchmarks.recipe import perturbed_folder, reproduce_commands


def test_perturbed_folders_are_one_per_set_of_factors_and_stay_inside_out():
    out = Path("/runs/x")
    assert perturbed_folder(out, "all", 50000) == out / "demos-perturbed-all-from50000"
    mixed = perturbed_folder(out, "depth_noise:mid,table_color", 7)
    assert mixed == out / "demos-perturbed-depth_noise-mid+table_color-from7"
    assert perturbed_folder(out, "all", 50000) != perturbed_folder(out, "all", 60000)  # never another's episodes
    assert perturbed_folder(out, "../../etc", 0).parent == out  # a slug, never a path


def test_reproduce_commands_carry_the_perturbed_demonstrations_only_when_there_are_some():
    args = Namespace(max_minutes=60.0, episodes=25, act_set=["action.test_time_yaws_deg=[-20,-10,10,20]"])
    plain = {"config": "cpu-small", "set": ["training.lr=1e-3"], "tasks": ["PickCube-v1"], "demos": 40, "steps": 2000}
    commands = reproduce_commands(plain, args, Path("r.json"))
    assert "--perturb" not in commands["demonstrations_and_training"]
    perturbed = plain | {"perturb": "all", "perturbed_demos": 40, "perturbed_seed": 50000}
    train = reproduce_commands(perturbed, args, Path("r.json"))["demonstrations_and_training"]
    assert train.endswith("--perturb all --perturbed-demos 40 --perturbed-seed 50000 --max-minutes 60 --train-only")
    assert "--set training.lr=1e-3" in train
