import json
from dataclasses import dataclass, field
from typing import Literal

import pytest

from vihe.config import apply_overrides, from_dict, load_json, save_json, to_dict
from vihe.errors import ConfigError
from vihe.rendering.rigs import RigConfig, Workspace


@dataclass(frozen=True)
class Optim:
    lr: float = 1e-4
    warmup_steps: int = 2000
    kind: Literal["lamb", "adamw"] = "lamb"


@dataclass(frozen=True)
class Top:
    rig: RigConfig = field(default_factory=RigConfig)
    workspace: Workspace = field(default_factory=Workspace)
    optim: Optim = field(default_factory=Optim)
    stages: int = 3
    cameras: tuple[str, ...] = ("front", "wrist")
    checkpoint: str | None = None


def test_round_trip_through_json(tmp_path):
    cfg = apply_overrides(Top(), ["optim.lr=3e-4", "rig.image_size=220", 'cameras=["front"]', "checkpoint=runs/a"])
    assert cfg.optim.lr == 3e-4 and cfg.rig.image_size == 220 and cfg.cameras == ("front",)
    save_json(cfg, tmp_path / "config.json")
    assert load_json(Top, tmp_path / "config.json") == cfg
    assert json.loads((tmp_path / "config.json").read_text())["workspace"]["bounds"] == list(Workspace().bounds)


def test_unknown_keys_are_errors_with_a_suggestion(tmp_path):
    with pytest.raises(ConfigError, match=r"optim\.lrr: unknown config key; did you mean 'lr'"):
        apply_overrides(Top(), ["optim.lrr=1"])
    with pytest.raises(ConfigError, match="stagez"):
        from_dict(Top, {"stagez": 2})
    (tmp_path / "bad.json").write_text(json.dumps({"rig": {"zoomm": 2}}))
    with pytest.raises(ConfigError, match=r"bad\.json: rig\.zoomm: unknown config key; did you mean 'zoom'"):
        load_json(Top, tmp_path / "bad.json")


def test_values_are_type_checked():
    with pytest.raises(ConfigError, match="stages: expected an integer"):
        apply_overrides(Top(), ["stages=three"])
    with pytest.raises(ConfigError, match="optim.kind: expected one of 'lamb', 'adamw'"):
        apply_overrides(Top(), ["optim.kind=sgd"])
    with pytest.raises(ConfigError, match="in_hand_placement"):
        apply_overrides(Top(), ["rig.in_hand_placement=sideways"])
    with pytest.raises(ConfigError, match="rotate_with_gripper: expected true or false"):
        apply_overrides(Top(), ["rig.rotate_with_gripper=1"])
    with pytest.raises(ConfigError, match="bounds: expected 6 values"):
        apply_overrides(Top(), ["workspace.bounds=[0,0,0,1,1]"])
    with pytest.raises(ConfigError, match="every max must exceed its min"):
        apply_overrides(Top(), ["workspace.bounds=[0,0,0,1,1,-1]"])
    with pytest.raises(ConfigError, match="expected key=value"):
        apply_overrides(Top(), ["stages"])
    with pytest.raises(ConfigError, match="is a value, not a section"):
        apply_overrides(Top(), ["stages.x=1"])
    assert apply_overrides(Top(), ["optim.lr=1"]).optim.lr == 1.0  # ints are fine for floats


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_json(Top, tmp_path / "none.json")
    (tmp_path / "x.json").write_text("{")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_json(Top, tmp_path / "x.json")


def test_to_dict_is_plain():
    d = to_dict(Top())
    assert d["cameras"] == ["front", "wrist"] and isinstance(d["rig"], dict)


def test_a_checkpoint_config_without_a_version_keeps_the_behaviour_it_was_trained_with(tmp_path):
    """Version-1 checkpoints (before the issue-10 switches) read with their own behaviour, not
    today's defaults; a current one round-trips; a newer version is a clear error."""
    from vihe.policies.vihe.configuration import CONFIG_VERSION, load_config, load_saved_config

    current = to_dict(load_config("cpu-small"))
    old = json.loads(json.dumps(current))
    del old["version"], old["rig"]["in_hand_frame"], old["network"]["learned_positions"]
    del old["augmentation"]["in_hand_rotation_frame"], old["augmentation"]["scene_pivot"]
    del old["action"]["refinement_rotation_decoding"]
    (tmp_path / "old.json").write_text(json.dumps(old))
    config = load_saved_config(tmp_path / "old.json")
    assert config.version == CONFIG_VERSION
    assert config.rig.in_hand_frame == "gripper" and config.network.learned_positions == "off"
    assert config.augmentation.in_hand_rotation_frame == "world" and config.augmentation.scene_pivot == "workspace"
    assert config.network.detach_heatmap_weights is True  # present in the file: the file wins
    assert config.action.refinement_rotation_decoding == "argmax"  # as every checkpoint before version 3
    v2 = json.loads(json.dumps(current))
    v2["version"] = 2
    del v2["action"]["refinement_rotation_decoding"]
    (tmp_path / "v2.json").write_text(json.dumps(v2))
    migrated = load_saved_config(tmp_path / "v2.json")
    assert migrated.action.refinement_rotation_decoding == "argmax" and migrated.rig.in_hand_frame == "approach"
    (tmp_path / "now.json").write_text(json.dumps(current))
    assert to_dict(load_saved_config(tmp_path / "now.json", ["rig.in_hand_frame=gripper"]))["rig"]["in_hand_frame"] == (
        "gripper"
    )
    assert to_dict(load_saved_config(tmp_path / "now.json")) == current
    (tmp_path / "new.json").write_text(json.dumps({**current, "version": CONFIG_VERSION + 1}))
    newer = rf"new\.json: version {CONFIG_VERSION + 1}: this vihe reads versions 1\.\.{CONFIG_VERSION}"
    with pytest.raises(ConfigError, match=newer):
        load_saved_config(tmp_path / "new.json")
    # a hand-written partial config takes today's defaults, whatever its age
    (tmp_path / "partial.json").write_text(json.dumps({"num_stages": 1, "inference_stages": 1}))
    assert load_config(str(tmp_path / "partial.json")).rig.in_hand_frame == "approach"


def test_refinement_rotation_spans_are_checked():
    from vihe.policies.vihe.configuration import load_config

    config = load_config("cpu-small", ["action.refinement_rotation_span_deg=[90,45]"])
    assert [config.rotation_span_deg(s) for s in range(3)] == [360.0, 90.0, 45.0]
    absolute = load_config(
        "cpu-small", ["action.refinement_rotation_span_deg=[90,45]", "action.relative_refinement=false"]
    )
    assert [absolute.rotation_span_deg(s) for s in range(3)] == [360.0] * 3  # absolute stages see the circle
    with pytest.raises(ConfigError, match=r"refinement_rotation_span_deg: each span must be in \(0, 360\], got 400"):
        load_config("cpu-small", ["action.refinement_rotation_span_deg=[400,90]"])
    with pytest.raises(ConfigError, match="refinement_rotation_span_deg: expected one value per in-hand stage"):
        load_config("cpu-small", ["action.refinement_rotation_span_deg=[90]"])


def test_rotation_head_switches_are_checked():
    from vihe.policies.vihe.configuration import load_config

    assert load_config("cpu-small", ["action.rotation_label_sigma_deg=5"]).action.rotation_label_sigma_deg == 5.0
    with pytest.raises(ConfigError, match="rotation_label_sigma_deg: expected >= 0"):
        load_config("cpu-small", ["action.rotation_label_sigma_deg=-1"])
    with pytest.raises(ConfigError, match="rotation_feature_weights: expected one of 'heatmap', 'location', got 'gt'"):
        load_config("cpu-small", ["action.rotation_feature_weights=gt"])
    assert load_config("cpu-small", ["network.xyz_frame=world"]).network.xyz_frame == "world"
    with pytest.raises(ConfigError, match="xyz_frame: expected one of 'rig', 'world', got 'camera'"):
        load_config("cpu-small", ["network.xyz_frame=camera"])
