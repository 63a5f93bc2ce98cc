"""The decoded-offset study: its three passes replay the same rigs, the random-direction pass reads
exactly as far off the truth as the decoded position erred, and its truth pass is the probe's."""

from __future__ import annotations

import pytest
import torch

from experiments.rotation_probe.decoded_offsets import PASSES, main, offset_study, summary
from experiments.rotation_probe.probe import HeldOutRigs, evaluate_vihe, held_out_inputs, pose_errors, probe_config
from experiments.rotation_probe.scenes import SceneSpec, draw_scene, pad_scenes
from vihe.policies.vihe.policy import VIHEPolicy


def _scenes(n=3, seed=0):
    spec = SceneSpec(kinds=("peg", "box"))
    return [pad_scenes([draw_scene(spec, torch.Generator().manual_seed(seed + i)) for i in range(n)])]


def test_the_passes_read_where_they_say_and_the_truth_pass_is_the_probes():
    torch.manual_seed(0)
    policy = VIHEPolicy(probe_config(["network.rotation_reader=window", "rig.image_size=32"]), language=None)
    scenes = _scenes()
    per_scene = offset_study(policy, scenes)
    assert set(per_scene) == {"stage1", "stage2"}
    keys = ("offset_px", "random_offset_px", *PASSES)
    for entry in per_scene.values():
        assert all(len(entry[k]) == 3 for k in keys)
        torch.testing.assert_close(torch.tensor(entry["random_offset_px"]), torch.tensor(entry["offset_px"]))
    # the probe's own decoded and windows-at-truth passes, on the same rigs, answer alike
    probe = evaluate_vihe(policy, scenes)
    for s in ("stage1", "stage2"):
        for name, key in (("decoded", "at_perturbed_truth"), ("truth", "at_perturbed_truth_windows_at_truth")):
            median = float(torch.tensor(per_scene[s][name]).quantile(0.5))
            assert probe[key][s]["rotation_median_deg"] == pytest.approx(median, abs=1e-3)
    rows = summary(per_scene)
    assert sum(band["scenes"] for band in rows["stage2"]["by_offset"].values()) == 3


def test_the_random_pass_answers_as_a_pass_at_the_positions_it_read_at():
    torch.manual_seed(0)
    policy = VIHEPolicy(probe_config(["network.rotation_reader=window", "rig.image_size=32"]), language=None)
    scenes = _scenes()
    positions, real = {}, policy.run_stages

    def recording_positions(*args, target_position=None, **kwargs):
        if not callable(target_position):
            return real(*args, target_position=target_position, **kwargs)

        def recording(stage, half, decoded):
            positions[stage] = target_position(stage, half, decoded)
            return positions[stage]

        return real(*args, target_position=recording, **kwargs)

    policy.run_stages = recording_positions
    per_scene = offset_study(policy, scenes)
    policy.run_stages = real
    b = scenes[0]
    args, rigs = held_out_inputs(policy, b), HeldOutRigs(policy, b["pose"], 0)
    policy.run_stages(*args, rigs.place)
    again = policy.run_stages(*args, rigs.replay, target_position=lambda s, _h, _d: positions[s])
    for s in (1, 2):
        errors = pose_errors(again[s].pose, b["pose"])["rotation_deg"]
        torch.testing.assert_close(errors, torch.tensor(per_scene[f"stage{s}"]["random_direction"]))


def test_a_policy_that_reads_at_no_position_is_refused(tmp_path, capsys):
    VIHEPolicy(probe_config([]), language=None).save_pretrained(tmp_path / "pooled")
    (tmp_path / "held").mkdir()
    with pytest.raises(SystemExit) as stop:
        main(["--policy", str(tmp_path / "pooled"), "--eval-data", str(tmp_path / "held"), "--json", "o.json"])
    assert stop.value.code == 2 and "read at no position" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        main(["--policy", str(tmp_path / "pooled"), "--eval-data", str(tmp_path / "none"), "--json", "o.json"])
    assert stop.value.code == 2 and "no such folder" in capsys.readouterr().err
