"""A run's settings apart from the policy's: override routing, files, legacy checkpoints, retention."""

from __future__ import annotations

import json

import pytest

from vihe.config import save_json, to_dict
from vihe.errors import ConfigError
from vihe.policies.vihe.configuration import load_config, load_saved_config
from vihe.training.config import (
    TRAINING_PRESETS,
    TrainConfig,
    load_run_config,
    load_train_config,
    saved_training_settings,
)


def test_overrides_go_to_the_training_settings_or_to_the_policy():
    from vihe.policies.vihe.configuration import PRESETS

    assert set(TRAINING_PRESETS) == set(PRESETS)  # every policy preset names how it trains
    for name in PRESETS:
        assert load_train_config(name).policy == load_config(name)
    config = load_train_config("cpu-small", ["training.lr=5e-4", "network.dim=64", "training.batch_size=8"])
    assert (config.training.lr, config.training.batch_size) == (5e-4, 8)
    assert config.policy.network.dim == 64
    assert config.training.warmup_steps == TRAINING_PRESETS["cpu-small"].warmup_steps  # the preset's, untouched
    assert not hasattr(config.policy, "training")  # from_pretrained needs none of it
    with pytest.raises(ConfigError, match=r"training\.lrr: unknown config key; did you mean 'lr'"):
        load_train_config("cpu-small", ["training.lrr=1"])
    with pytest.raises(ConfigError, match="not a preset"):
        load_train_config("cpu-smol")
    weighted = load_train_config("cpu-small", ["training.decision_weights=[4,2.5]"]).training
    assert weighted.decision_weights == (4.0, 2.5)
    for bad in ("[0]", "[3,-1]"):
        with pytest.raises(ConfigError, match="training.decision_weights: expected finite weights > 0"):
            load_train_config("cpu-small", [f"training.decision_weights={bad}"])


def test_a_train_config_file_and_a_policy_file_with_a_training_section_both_load(tmp_path):
    config = load_train_config("rvt-small", ["training.lr=1e-3"])
    save_json(config, tmp_path / "train_config.json")
    assert load_train_config(tmp_path / "train_config.json") == config
    # A policy config as vihe wrote it up to version 3 (and as users kept them): training inside.
    legacy = {**to_dict(config.policy), "training": {**to_dict(config.training), "num_workers": 0}}
    (tmp_path / "old.json").write_text(json.dumps(legacy))
    assert load_train_config(tmp_path / "old.json") == config
    (tmp_path / "bad.json").write_text(json.dumps({"policy": {}, "training": {"lr": "fast"}}))
    with pytest.raises(ConfigError, match=r"bad.json: training\.lr: expected a number"):
        load_train_config(tmp_path / "bad.json")


def test_a_version_3_checkpoint_keeps_its_training_settings_for_resume(tmp_path):
    """Checkpoints written before the split have ``training`` inside ``config.json`` and no
    ``train_config.json``: the policy loads without it, ``--resume`` still reads it."""
    config = load_train_config("cpu-small", ["training.batch_size=8", "training.warmup_steps=200"])
    old = {**to_dict(config.policy), "version": 3, "training": {**to_dict(config.training), "num_workers": 0}}
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert load_saved_config(tmp_path / "config.json") == config.policy
    assert saved_training_settings(tmp_path) == config.training
    assert load_run_config(tmp_path, ["training.lr=1e-3"]).training.lr == 1e-3
    (tmp_path / "config.json").write_text(json.dumps(to_dict(config.policy)))
    with pytest.raises(ConfigError, match="no train_config.json and no training section"):
        saved_training_settings(tmp_path)


def test_checkpoints_at_multiples_of_keep_every_survive_the_rotation(tiny_config, tmp_path):
    from vihe.checkpoint import save_checkpoint
    from vihe.policies.vihe.policy import VIHEPolicy
    from vihe.training.optim import build_optimizer, build_scheduler

    run_config = TrainConfig(tiny_config, TRAINING_PRESETS["cpu-small"])
    policy = VIHEPolicy(tiny_config)
    optimizer = build_optimizer(policy.parameters(), run_config.training)
    scheduler = build_scheduler(optimizer, run_config.training, 10)
    for step in range(1, 8):
        save_checkpoint(tmp_path, policy, optimizer, scheduler, step, keep_every=3, run_config=run_config)
    kept = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert kept == ["step_0000003", "step_0000006", "step_0000007"]  # the newest two and the milestones
    saved = tmp_path / "checkpoints" / "step_0000007"
    assert load_train_config(saved / "train_config.json") == run_config
    assert load_config(str(saved / "config.json")) == tiny_config
