"""``scripts/ship.py``: a recipe's evaluated checkpoint becomes a shipped policy that acts as it was measured."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from vihe.config import save_json
from vihe.policies.vihe.configuration import load_config, load_saved_config

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "ship.py"
spec = importlib.util.spec_from_file_location("ship_script", SCRIPT)
ship_script = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ship_script)

ACTING = ["action.test_time_yaws_deg=[-20,-10,10,20]", "inference_stages=2"]


def recipe_results(tmp_path: Path) -> Path:
    """A recipe's results with two evaluations of step 10 (plain, with acting changes) and one of step 5."""
    ckpts = {}
    for step in (5, 10):
        ckpt = tmp_path / "run" / "checkpoints" / f"step_{step:07d}"
        ckpt.mkdir(parents=True)
        save_json(load_config("cpu-small"), ckpt / "config.json")
        save_file({"w": torch.full((3,), float(step))}, str(ckpt / "model.safetensors"))
        ckpts[step] = str(ckpt)
    tasks = {"PickCube-v1": {"success": 0.8, "episodes": 5, "records": []}}
    evaluation = {"eval_seed": 100000, "episodes": 5, "tasks": tasks}
    results = {
        "protocol": {"config": "cpu-small", "set": [], "tasks": ["PickCube-v1"], "demos": 2, "steps": 10},
        "demos": {"PickCube-v1": {"episodes": 2, "records": [1, 2]}},
        "training": [{"steps": 10, "minutes": 1.0, "resumed": False}],
        "evaluations": {
            "step_5": {**evaluation, "checkpoint": ckpts[5], "acting": []},
            "step_10": {**evaluation, "checkpoint": ckpts[10], "acting": []},
            "step_10+" + "+".join(ACTING): {**evaluation, "checkpoint": ckpts[10], "acting": ACTING},
            "oracle": {**evaluation},
        },
        "reproduce": {"shipping": "python scripts/ship.py RESULTS --name NAME"},
    }
    path = tmp_path / "recipe_cpu-small.json"
    path.write_text(json.dumps(results))
    return path


def test_ship_copies_the_latest_evaluation_with_its_acting_changes_into_the_shipped_config(tmp_path):
    results = recipe_results(tmp_path)
    ship_script.main([str(results), "--name", "mine", "--pretrained-dir", str(tmp_path / "pretrained")])

    target = tmp_path / "pretrained" / "mine"
    shipped = load_saved_config(target / "config.json")
    assert shipped.action.test_time_yaws_deg == (-20.0, -10.0, 10.0, 20.0)
    assert shipped.inference_stages == 2
    ckpt = tmp_path / "run" / "checkpoints" / "step_0000010"
    trained = load_saved_config(ckpt / "config.json")  # the checkpoint itself is untouched
    assert trained.action.test_time_yaws_deg == () and trained.inference_stages == 3
    assert (target / "model.safetensors").read_bytes() == (ckpt / "model.safetensors").read_bytes()
    provenance = json.loads((target / "provenance.json").read_text())
    assert provenance["acting"] == ACTING and provenance["checkpoint_step"] == 10
    assert provenance["evaluation"] == {"PickCube-v1": {"success": 0.8, "episodes": 5}}
    assert provenance["demos"] == {"PickCube-v1": {"episodes": 2}}  # the per-demo records stay in the results
    assert not list(target.glob(".*.tmp"))


def test_ship_records_the_randomised_demonstrations_a_recipe_trained_on(tmp_path):
    results = recipe_results(tmp_path)
    data = json.loads(results.read_text())
    data["protocol"] |= {"perturb": "all", "perturbed_demos": 3, "perturbed_seed": 50000}
    data["perturbed_demos"] = {"PickCube-v1": {"episodes": 3, "records": [1]}}
    results.write_text(json.dumps(data))
    ship_script.main([str(results), "--name", "dr", "--pretrained-dir", str(tmp_path / "pretrained")])
    provenance = json.loads((tmp_path / "pretrained" / "dr" / "provenance.json").read_text())
    assert provenance["perturbed_demos"] == {"PickCube-v1": {"episodes": 3}}
    assert provenance["protocol"]["perturb"] == "all"


def test_ship_ships_the_evaluation_it_is_told(tmp_path):
    results = recipe_results(tmp_path)
    ship_script.main([str(results), "--name", "old", "--evaluation", "step_5", "--pretrained-dir", str(tmp_path)])
    weights = (tmp_path / "old" / "model.safetensors").read_bytes()
    assert weights == (tmp_path / "run" / "checkpoints" / "step_0000005" / "model.safetensors").read_bytes()
    assert load_saved_config(tmp_path / "old" / "config.json").action.test_time_yaws_deg == ()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--evaluation", "step_7"], "no evaluation 'step_7'"),
        (["--evaluation", "oracle"], "no evaluation 'oracle'"),
        (["--name", "../escape"], "letters, digits"),
    ],
)
def test_ship_refuses_what_it_cannot_ship_with_a_message(tmp_path, capsys, argv, message):
    results = recipe_results(tmp_path)
    args = [str(results), "--pretrained-dir", str(tmp_path / "pretrained"), *argv]
    if "--name" not in argv:
        args += ["--name", "x"]
    with pytest.raises(SystemExit) as stop:
        ship_script.main(args)
    assert stop.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "pretrained").exists()
