"""The probe's scenes and metrics: what they claim to draw and to measure."""

from __future__ import annotations

import json
import math

import pytest
import torch

from experiments.rotation_probe.probe import (
    CROP,
    DemonstrationScenes,
    crop_at_target,
    evaluate_window_offsets,
    main,
    pose_errors,
    probe_config,
    scene_blind_error,
    summarise,
    training_settings,
    training_source,
)
from experiments.rotation_probe.scenes import (
    WORKSPACE,
    ScenePool,
    SceneSpec,
    draw_batch,
    draw_scene,
    grasp_in_object,
    pad_scenes,
)
from tests.conftest import rlbench_data  # noqa: F401  (the fixture: the real RLBench episodes)
from vihe.geometry.se3 import euler_to_matrix, make_transform, matrix_to_pose, pose_to_matrix
from vihe.policies.vihe.policy import VIHEPolicy
from vihe.training.config import TRAINING_PRESETS


def test_the_target_is_the_fixed_grasp_in_the_objects_frame():
    for seed in range(6):
        scene = draw_scene(SceneSpec(), torch.Generator().manual_seed(seed))
        expected = scene["T_world_object"] @ grasp_in_object(scene["kind"])
        assert torch.allclose(pose_to_matrix(scene["pose"][None])[0], expected.float(), atol=1e-5)
        # the fingers point down onto the object (the gripper's z about -z of the world, within the tilt)
        z = pose_to_matrix(scene["pose"][None])[0, :3, 2]
        assert z[2] < -math.cos(math.radians(15))


def test_orientations_span_the_declared_ranges_and_scenes_are_reproducible():
    spec = SceneSpec(yaw_deg=60, tilt_deg=10)
    b = [draw_scene(spec, torch.Generator().manual_seed(s)) for s in range(200)]
    R = torch.stack([s["T_world_object"][:3, :3] for s in b])
    yaw = torch.rad2deg(torch.atan2(R[:, 1, 0], R[:, 0, 0]))
    assert yaw.abs().max() <= 60.5 and yaw.max() > 50 and yaw.min() < -50
    tilt = torch.rad2deg(torch.acos(R[:, 2, 2].clamp(-1, 1)))
    assert tilt.max() <= 10 * math.sqrt(2) + 0.5 and tilt.max() > 5
    again = draw_scene(spec, torch.Generator().manual_seed(3))
    assert torch.equal(again["points"], b[3]["points"]) and torch.equal(again["pose"], b[3]["pose"])
    assert {s["kind"] for s in b} == set(spec.kinds)


def test_clouds_rest_on_the_table_inside_the_workspace_without_their_bottoms():
    batch = draw_batch(SceneSpec(depth_noise=0.0), torch.Generator().manual_seed(0), 8)
    lo, hi = torch.tensor(WORKSPACE[:3]), torch.tensor(WORKSPACE[3:])
    pts = batch["points"][batch["valid"]]
    assert ((pts >= lo) & (pts <= hi)).all()
    assert pts[:, 2].min() > -1e-6  # nothing below the table top
    assert ((batch["pose"][:, :3] >= lo) & (batch["pose"][:, :3] <= hi)).all()
    # an upright box's bottom face (z = 0 exactly under it) is not sampled: only table points lie at z = 0
    scene = draw_scene(SceneSpec(kinds=("box",), tilt_deg=0.0, depth_noise=0.0), torch.Generator().manual_seed(1))
    T_obj_world = torch.linalg.inv(scene["T_world_object"]).float()
    local = scene["points"] @ T_obj_world[:3, :3].T + T_obj_world[:3, 3]
    on_box = (local.abs() <= torch.tensor([0.0505, 0.0305, 0.0205])).all(-1)
    low = local[on_box & (local[:, 2] < -0.0195)]  # at the box's bottom: only its side faces' lower rims
    assert on_box.sum() > 100 and len(low) > 0
    assert ((low[:, 0].abs() > 0.0499) | (low[:, 1].abs() > 0.0299)).all()


def test_pose_errors_read_a_known_turn_and_shift():
    truth = matrix_to_pose(make_transform(torch.eye(3).expand(2, 3, 3), torch.zeros(2, 3)))
    turned = euler_to_matrix(torch.tensor([[0.0, 0.0, math.radians(10)], [math.radians(3), 0.0, 0.0]]))
    pred = matrix_to_pose(make_transform(turned, torch.tensor([[0.003, 0.0, 0.0], [0.0, 0.02, 0.0]])))
    e = pose_errors(pred, truth)
    assert torch.allclose(e["rotation_deg"], torch.tensor([10.0, 3.0]), atol=1e-3)
    assert torch.allclose(e["axes_deg"], torch.tensor([[0.0, 0.0, 10.0], [3.0, 0.0, 0.0]]), atol=1e-3)
    assert torch.allclose(e["translation_cm"], torch.tensor([0.3, 2.0]), atol=1e-4)
    s = summarise(e)
    assert s["within_2.5deg_3mm"] == 0.0 and s["rotation_median_deg"] == 6.5


def test_a_scene_blind_answer_errs_by_the_spread_of_the_targets():
    narrow, wide = SceneSpec(yaw_deg=5, tilt_deg=0), SceneSpec(yaw_deg=60, tilt_deg=10)
    scenes = [draw_batch(narrow, torch.Generator().manual_seed(9), 32)]
    assert scene_blind_error(narrow, scenes) < 3.0
    scenes = [draw_batch(wide, torch.Generator().manual_seed(9), 32)]
    assert 20 < scene_blind_error(wide, scenes) < 40  # uniform yaw over +-60: median |yaw| 30


def test_the_crop_is_centred_on_the_targets_pixel_in_every_view_that_sees_it():
    from vihe.rendering.rigs import Workspace, workspace_rig

    cams = workspace_rig(Workspace(WORKSPACE), 48, 2)
    position = torch.tensor([[0.05, 0.0, 0.45], [0.5, 0.45, 0.9]])  # the centre; a corner
    uv, _ = cams.project(position[:, None])
    x = torch.zeros(2, 5, 1, 48, 48)
    for b in range(2):
        for v in range(5):
            u, w = uv[b, v, 0].round().long().clamp(0, 47)
            x[b, v, 0, w, u] = 1.0 + v  # a mark at the target's pixel, its value naming the view
    window = crop_at_target(x, cams, position)
    assert window.shape == (2, 5, 1, CROP, CROP)
    for b in range(2):
        for v in range(5):
            assert window[b, v, 0, CROP // 2, CROP // 2] == 1.0 + v
            assert window[b, v].sum() == 1.0 + v  # nothing else of the view, no other view's mark


def test_the_charger_has_maniskills_shape_and_is_drawn_only_when_asked_for():
    # the default kinds, in their order: scene i of a seed draws its kind by index
    assert SceneSpec().kinds == ("peg", "plug", "box")
    spec = SceneSpec(kinds=("charger",), tilt_deg=0.0, depth_noise=0.0)
    scene = draw_scene(spec, torch.Generator().manual_seed(4))
    T_obj_world = torch.linalg.inv(scene["T_world_object"]).float()
    local = scene["points"] @ T_obj_world[:3, :3].T + T_obj_world[:3, 3]
    on = (local.abs() <= torch.tensor([0.05, 0.05, 0.03])).all(-1) & (scene["points"][:, 2] > 1e-4)
    obj = local[on]
    # the base spans x in [-4, 0] cm, y +-1.5 cm, z +-1.2 cm; the prongs reach 1.6 cm in front of it,
    # 1.5 mm thick at y = +-7 mm, 6.4 mm tall
    base = obj[obj[:, 0] < -1e-4]
    assert torch.allclose(base.min(0).values, torch.tensor([-0.04, -0.015, -0.012]), atol=1.5e-3)
    assert torch.allclose(base.max(0).values, torch.tensor([0.0, 0.015, 0.012]), atol=1.5e-3)
    prongs = obj[obj[:, 0] > 1e-3]
    assert len(prongs) > 0 and prongs[:, 0].max() <= 0.0165
    assert ((prongs[:, 1].abs() - 0.007).abs() <= 0.0008).all() and (prongs[:, 2].abs() <= 0.0033).all()
    # resting on the table, fingers down over the base's centre
    assert abs(float(scene["T_world_object"][2, 3]) - 0.012) < 1e-5
    grasp = grasp_in_object("charger")
    assert torch.allclose(grasp[:3, 3], torch.tensor([-0.02, 0.0, 0.007]))


def test_train_set_overrides_cpu_smalls_optimisation_and_rejects_what_it_cannot_apply(tmp_path, capsys):
    settings = training_settings(["lr=1e-3", "batch_size=8", "init_from=pretrained", "init_reshaped=fresh"])
    assert (settings.lr, settings.batch_size, settings.init_from, settings.init_reshaped) == (
        1e-3,
        8,
        "pretrained",
        "fresh",
    )
    # everything not overridden stays cpu-small's
    assert settings.warmup_steps == TRAINING_PRESETS["cpu-small"].warmup_steps == training_settings([]).warmup_steps
    out = str(tmp_path / "probe.json")
    for argv, says in (
        (["--design", "vihe:window", "--train-set", "learning_rate=1e-3"], "learning_rate"),
        (["--design", "vihe:window", "--train-set", "batch_size=zero"], "batch_size"),
        (["--design", "vihe:window", "--train-set", "training.lr=1e-3"], "no 'training.' prefix"),
        (["--design", "vihe:window", "--train-set", "seed=1"], "not a setting the probe trains with"),
        (["--design", "reference:stage2_crop", "--train-set", "lr=1e-3"], "only VIHE designs"),
        (["--design", "vihe:window", "--train-set", f"init_from={tmp_path}/none"], "init_from"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, "--json", out])
        assert exit_info.value.code == 2
        assert says in capsys.readouterr().err


def test_a_scene_pool_repeats_its_own_scenes_only_and_fresh_batches_never_repeat():
    import argparse

    spec = SceneSpec(kinds=("charger",))

    def pool_of(size, seed):
        return ScenePool(lambda g: draw_scene(spec, g), size, torch.Generator().manual_seed(seed))

    pool = pool_of(3, 11)
    assert [s["pose"].tolist() for s in pool.scenes] == [
        s["pose"].tolist() for s in pool_of(3, 11).scenes
    ]  # the same pool on every machine
    seen = set()
    for step in range(8):
        b = pad_scenes(pool.choose(torch.Generator().manual_seed(step), 4))
        assert b["pose"].shape == (4, 7) and b["points"].shape[0] == 4
        for i in range(4):
            k = int(b["valid"][i].sum())
            match = [j for j, s in enumerate(pool.scenes) if torch.equal(s["pose"], b["pose"][i])]
            assert len(match) == 1 and torch.equal(b["points"][i, :k], pool.scenes[match[0]]["points"])
            seen.add(match[0])
    assert seen == {0, 1, 2}
    # the probe's sources: a pool of --scene-pool scenes, else every batch fresh
    args = argparse.Namespace(scene_pool=2, seed=0)
    source = training_source(args, spec)
    poses = {tuple(source(torch.Generator().manual_seed(s), 4)["pose"][i].tolist()) for s in range(6) for i in range(4)}
    assert len(poses) == 2
    fresh = training_source(argparse.Namespace(scene_pool=0, seed=0), spec)
    poses = {tuple(fresh(torch.Generator().manual_seed(s), 4)["pose"][i].tolist()) for s in range(3) for i in range(4)}
    assert len(poses) == 12
    with pytest.raises(ValueError, match="at least one scene"):
        pool_of(0, 0)


def test_pool_and_augmentation_options_are_checked_before_any_scene_is_drawn(tmp_path, capsys):
    out = str(tmp_path / "probe.json")
    held = tmp_path / "held_out"
    held.mkdir()
    for argv, says in (
        (["--design", "vihe:window", "--scene-pool", "-1"], "--scene-pool"),
        (["--design", "vihe:window", "--data", str(tmp_path)], "--eval-data"),
        (["--design", "vihe:window", "--data", str(tmp_path), "--eval-data", str(tmp_path / "no")], "no such folder"),
        (
            ["--design", "vihe:window", "--data", str(tmp_path), "--eval-data", str(tmp_path), "--scene-pool", "4"],
            "one source of training scenes",
        ),
        (
            ["--design", "vihe:window", "--data", str(tmp_path), "--eval-data", str(tmp_path)],
            "must not be the training",
        ),
        (
            ["--design", "vihe:window", "--data", str(tmp_path), "--eval-data", str(held), "--kinds", "peg"],
            "--kinds: the synthetic scenes' options do nothing with --data",
        ),
        (["--design", "vihe:window", "--decision", "1"], "--decision: only with --data"),
        (["--design", "reference:stage2_crop", "--save-policy", str(tmp_path)], "--save-policy"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, "--json", out])
        assert exit_info.value.code == 2
        assert says in capsys.readouterr().err


def test_demonstration_scenes_are_one_decisions_keyframe_samples_each_held_out_once(rlbench_data, tmp_path):  # noqa: F811
    from vihe.errors import ConfigError
    from vihe.policies.vihe.configuration import load_config

    folder = str(rlbench_data / "open_drawer" / "all_variations" / "episodes")
    config = load_config("cpu-small")
    scenes = DemonstrationScenes(config, [folder], 1, str(tmp_path))
    dataset = scenes.dataset
    assert scenes.indices == [i for i in range(len(dataset)) if dataset.decision(i) == 1]
    assert len(scenes.indices) == len(dataset.episodes)  # one keyframe sample of decision 1 per episode
    held = scenes.held_out(4)
    expected = dataset.batch(scenes.indices, random_instruction=False)["pose"]
    assert [b["pose"].shape[0] for b in held] == [4, len(scenes.indices) - 4]
    assert torch.equal(torch.cat([b["pose"] for b in held]), expected)
    assert set(held[0]) >= {"points", "colors", "valid", "pose", "proprio"}
    drawn = scenes.batch(torch.Generator().manual_seed(0), 3)
    assert drawn["points"].shape[0] == 3 and drawn["proprio"].shape == (3, 4)
    assert all(any(torch.equal(p, q) for q in expected) for p in drawn["pose"])
    again = scenes.held_out(4)  # held out: the same point subsets every call
    assert all(torch.equal(a["points"], b["points"]) for a, b in zip(held, again))
    with pytest.raises(ConfigError, match="no keyframe sample at decision 99"):
        DemonstrationScenes(config, [folder], 99, str(tmp_path))


def test_scene_augmentation_moves_a_probe_batch_as_vihe_train_moves_its_own():
    from experiments.rotation_probe.probe import probe_config, proprio
    from vihe.training.loop import augment_batch

    config = probe_config(["augmentation.time_jitter=1"])
    b = draw_batch(SceneSpec(kinds=("charger",)), torch.Generator().manual_seed(0), 3)
    before = {k: b[k].clone() for k in ("points", "pose")}
    b.setdefault("proprio", proprio(3))  # as the probe gives a reference's batches one
    augment_batch(b, config, torch.Generator().manual_seed(1))
    assert not torch.equal(b["points"], before["points"]) and not torch.equal(b["pose"], before["pose"])
    # scene and target move together: each target keeps its distance to its own cloud's points
    for i in range(3):
        d0 = (before["points"][i] - before["pose"][i, :3]).norm(dim=-1)
        d1 = (b["points"][i] - b["pose"][i, :3]).norm(dim=-1)
        kept = b["valid"][i]
        assert torch.allclose(d0[kept], d1[kept], atol=1e-4)


def test_a_vihe_row_and_a_reference_row_train_and_write_their_reports(tmp_path):
    """End to end through ``main``, a few samples each: the report a row leaves."""
    for design, extra in (("vihe:window", ["--set", "rig.image_size=32"]), ("reference:stage2_crop", [])):
        out = tmp_path / f"{design.replace(':', '_')}.json"
        main(
            ["--design", design, *extra, "--samples", "4", "--eval-every", "4", "--eval-scenes", "1"]
            + ["--threads", "1", "--json", str(out)]
            + (["--save-policy", str(tmp_path / "policy")] if design.startswith("vihe") else [])
        )
        report = json.loads(out.read_text())
        assert report["design"] == design and report["samples"] == 4 and report["curve"][-1]["samples"] == 4
        if design.startswith("vihe"):
            assert report["config_overrides"] == ["network.rotation_reader=window", "rig.image_size=32"]
            assert report["samples_trained"] == 4
            assert set(report["curve"][-1]["chained"]) == {"stage0", "stage1", "stage2"}
            # with the windows on the truth, the offsets' pass is the last point's windows-at-truth
            offsets = report["final_windows_off_truth"]
            assert set(offsets) == {"0px", "1px", "2px", "4px"}
            assert offsets["0px"] == report["curve"][-1]["at_perturbed_truth_windows_at_truth"]
            saved = VIHEPolicy.from_pretrained(tmp_path / "policy")
            assert saved.config.network.rotation_reader == "window" and saved.config.rig.image_size == 32
    # stopped by --max-minutes: the point it stopped at is evaluated too
    for design, extra in (("reference:stage2_crop", []), ("vihe:window", ["--set", "rig.image_size=32"])):
        out = tmp_path / "stopped.json"
        main(
            ["--design", design, *extra, "--samples", "400", "--eval-every", "200", "--eval-scenes", "1"]
            + ["--max-minutes", "1e-9", "--threads", "1", "--json", str(out)]
        )
        report = json.loads(out.read_text())
        assert report["samples_trained"] == 4 and [p["samples"] for p in report["curve"]] == [4], design


def test_turning_a_scene_about_its_target_keeps_the_scene_in_the_targets_frame():
    from experiments.rotation_probe.probe import turned_about_target

    pose = matrix_to_pose(
        make_transform(euler_to_matrix(torch.tensor([[0.3, -0.2, 1.0]])), torch.tensor([[0.1, 0.2, 0.3]]))
    )
    points = torch.tensor([[[0.2, 0.2, 0.3], [0.1, 0.2, 0.5], [0.1, -0.1, 0.3]]])
    batch = {"points": points, "pose": pose, "valid": torch.ones(1, 3, dtype=torch.bool)}
    turned = turned_about_target(batch, 90.0)
    # by hand: about the vertical through (0.1, 0.2, 0.3), +x becomes +y, +y becomes -x
    expected = torch.tensor([[[0.1, 0.3, 0.3], [0.1, 0.2, 0.5], [0.4, 0.2, 0.3]]])
    torch.testing.assert_close(turned["points"], expected)
    torch.testing.assert_close(turned["pose"][:, :3], pose[:, :3])
    assert torch.equal(turned["valid"], batch["valid"])

    # the points in the target's frame are the same: a reading head's answer relative to its rig is too
    def in_target(b):
        T = pose_to_matrix(b["pose"].double())
        return (b["points"].double() - T[:, None, :3, 3]) @ T[:, :3, :3]

    torch.testing.assert_close(in_target(turned), in_target(batch))
    Rz = pose_to_matrix(turned["pose"].double())[0, :3, :3] @ pose_to_matrix(pose.double())[0, :3, :3].T
    torch.testing.assert_close(
        Rz, torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    )


def test_a_vihe_row_on_demonstrations_also_answers_its_training_scenes_turned(rlbench_data, tmp_path):  # noqa: F811
    from vihe.data.pointcloud import DEFAULT_BOUNDS

    episodes = rlbench_data / "open_drawer" / "all_variations" / "episodes"
    train, held = ([str(episodes / f"episode{i}") for i in chosen] for chosen in ((0, 1, 2), (3, 4, 5)))
    out = tmp_path / "row.json"
    main(
        ["--design", "vihe:window", "--set", "rig.image_size=32", "--set", f"workspace={list(DEFAULT_BOUNDS)}"]
        + ["--data", *train, "--eval-data", *held]
        + ["--samples", "4", "--eval-every", "4", "--threads", "1", "--json", str(out)]
    )
    point = json.loads(out.read_text())["curve"][-1]
    for key in ("chained", "at_perturbed_truth_windows_at_truth", "training_scenes", "training_scenes_turned_30deg"):
        assert key in point
    assert set(point["training_scenes_turned_30deg"]["at_perturbed_truth"]) == {"stage1", "stage2"}


def test_the_offset_windows_sit_k_pixels_of_each_stage_off_the_truth(monkeypatch):
    """Every pass reads at the truth moved by ``k`` pixels of the stage's views (2 half / S each),
    in one direction per scene whatever ``k``, on the same rigs."""
    config = probe_config(["network.rotation_reader=window", "rig.image_size=32"])
    policy = VIHEPolicy(config, language=None)
    spec = SceneSpec(kinds=("peg",))
    scenes = [pad_scenes([draw_scene(spec, torch.Generator().manual_seed(i)) for i in range(2)])]
    S, truth, seen = 32, scenes[0]["pose"][:, :3], []
    real = policy.run_stages

    def spy(*args, target_position=None, **kwargs):
        rigs = []
        place = args[6]

        def recording(stage, previous):
            rigs.append(place(stage, previous))
            return rigs[-1]

        positions = {h: target_position(1, h, None) for h in (0.25, 0.125)}
        seen.append((positions, rigs))
        return real(*args[:6], recording, target_position=target_position, **kwargs)

    monkeypatch.setattr(policy, "run_stages", spy)
    out = evaluate_window_offsets(policy, scenes, (0.0, 1.0, 3.0))
    assert set(out) == {"0px", "1px", "3px"} and set(out["1px"]) == {"stage1", "stage2"}
    directions = []
    for (positions, _), k in zip(seen, (0.0, 1.0, 3.0)):
        for half, where in positions.items():
            offset = where - truth
            torch.testing.assert_close(offset.norm(dim=1), torch.full((2,), k * 2 * half / S))
            if k:
                directions.append(offset / offset.norm(dim=1, keepdim=True))
    torch.testing.assert_close(directions[0], directions[-1])
    for _, rigs in seen[1:]:  # the same rigs in every pass
        for r, r0 in zip(rigs, seen[0][1]):
            torch.testing.assert_close(r, r0)
