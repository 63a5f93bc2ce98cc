"""What the insertion-keyframe results record of each policy's training."""

from __future__ import annotations

import json
import shutil

from experiments.insertion_precision.insertion_keyframes import training_record


def test_a_shipped_policy_is_described_by_its_provenance():
    assert training_record("pretrained") == {
        "rotation_reader": "pooled",
        "step": 10000,
        "tasks": 10,
        "demos_per_task": 40,
    }
    assert training_record("pretrained:rvt")["step"] == 8000  # RVT: the same network class, one stage


def test_a_run_checkpoint_is_described_by_its_training_config(tmp_path):
    folder = tmp_path / "run" / "checkpoints" / "step_0000800"
    shutil.copytree("experiments/robustness/checkpoints/vihe-dr", folder)
    config = json.loads((folder / "config.json").read_text())
    config["network"]["rotation_reader"] = "window"
    (folder / "config.json").write_text(json.dumps(config))
    record = training_record(str(folder))
    assert record["step"] == 800 and record["rotation_reader"] == "window"
    assert record["init_from"] == "pretrained" and record["init_reshaped"] == "error" and record["lr"] == 0.001
    assert record["tensors"] == {"loaded": 87, "fresh": 0, "reshaped": 0}  # its init_from.json
    aug = config["augmentation"]
    turns = f"{aug['in_hand_rotation_deg']}° {aug['in_hand_rotation_distribution']}"
    assert record["in_hand_turns"] == f"{turns} about the {aug['in_hand_rotation_frame']}"
    assert "decision_weights" not in record  # drawn uniformly


def test_a_run_drawn_with_decision_weights_says_so(tmp_path):
    folder = tmp_path / "run" / "checkpoints" / "step_0000800"
    shutil.copytree("experiments/robustness/checkpoints/vihe-dr", folder)
    train = json.loads((folder / "train_config.json").read_text())
    train["training"]["decision_weights"] = [3.0]
    (folder / "train_config.json").write_text(json.dumps(train))
    config = json.loads((folder / "config.json").read_text())
    config["augmentation"] |= {"in_hand_rotation_deg": [0, 0, 60], "in_hand_rotation_distribution": "uniform"}
    config["augmentation"]["in_hand_rotation_frame"] = "world"
    (folder / "config.json").write_text(json.dumps(config))
    record = training_record(str(folder))
    assert record["decision_weights"] == [3.0]
    assert record["in_hand_turns"] == "[0, 0, 60]° uniform about the world"
