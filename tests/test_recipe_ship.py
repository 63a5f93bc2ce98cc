"""``benchmarks/recipe.py --ship``: the shipped policy acts as its shipped evaluation did."""

from __future__ import annotations

import json

import torch
from safetensors.torch import save_file

from benchmarks.recipe import ship
from vihe.config import save_json
from vihe.policies.vihe.configuration import load_config, load_saved_config


def test_ship_writes_the_evaluated_acting_changes_into_the_shipped_config(tmp_path):
    ckpt = tmp_path / "run" / "checkpoints" / "step_0000010"
    ckpt.mkdir(parents=True)
    save_json(load_config("cpu-small"), ckpt / "config.json")
    save_file({"w": torch.arange(6.0)}, str(ckpt / "model.safetensors"))
    acting = ["action.test_time_yaws_deg=[-20,-10,10,20]", "inference_stages=2"]

    target = ship(ckpt, "mine", {"checkpoint_step": 10, "acting": acting}, acting, root=tmp_path / "pretrained")

    shipped = load_saved_config(target / "config.json")
    assert shipped.action.test_time_yaws_deg == (-20.0, -10.0, 10.0, 20.0)
    assert shipped.inference_stages == 2
    trained = load_saved_config(ckpt / "config.json")  # the checkpoint itself is untouched
    assert trained.action.test_time_yaws_deg == () and trained.inference_stages == 3
    assert (target / "model.safetensors").read_bytes() == (ckpt / "model.safetensors").read_bytes()
    assert json.loads((target / "provenance.json").read_text())["acting"] == acting
    assert not list(target.glob(".*.tmp"))
