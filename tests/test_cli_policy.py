"""``vihe train``, ``vihe evaluate-offline`` and ``vihe predict`` end to end on a real episode."""

from __future__ import annotations

import json

import pytest
from PIL import Image

from tests.conftest import TINY
from vihe.cli import main


def _sets(items):
    out = []
    for item in items:
        out += ["--set", item]
    return out


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory, rlbench_data):
    episodes = rlbench_data / "open_drawer" / "all_variations" / "episodes"
    run = tmp_path_factory.mktemp("cli") / "run"
    cache = run.parent / "cache"
    args = [
        "train",
        "--data",
        str(episodes / "episode0"),
        "--config",
        "cpu-small",
        "--steps",
        "2",
        "--out",
        str(run),
        "--cache",
        str(cache),
        "--no-progress",
        *_sets(TINY),
    ]
    assert main(args) == 0
    return run, cache, episodes


def test_evaluate_offline_json_has_every_stage_and_metric(trained_run, tmp_path, capsys):
    run, cache, episodes = trained_run
    out = tmp_path / "eval.json"
    assert (
        main(
            [
                "evaluate-offline",
                "--checkpoint",
                str(run),
                "--data",
                str(episodes / "episode4"),
                "--cache",
                str(cache),
                "--json",
                str(out),
            ]
        )
        == 0
    )
    report = json.loads(out.read_text())
    keys = {
        "trans_err_cm_mean",
        "trans_err_cm_median",
        "rot_err_deg_mean",
        "open_acc",
        "collision_acc",
        "within_1cm_10deg",
    }
    for stage in ("stage0", "stage1", "stage2"):
        assert keys <= set(report[stage])
    assert report["samples"] == 3  # frame 0 and the first two of episode4's three keyframes
    # the same figures from an independent computation: one sample at a time, scipy's rotations
    import numpy as np
    from scipy.spatial.transform import Rotation

    from vihe.policies.vihe.policy import VIHEPolicy
    from vihe.training.loop import load_datasets

    policy = VIHEPolicy.from_pretrained(run)
    dataset = load_datasets(policy.config, [episodes / "episode4"], cache, keyframes_only=True, progress=False)
    errors = {s: ([], [], []) for s in range(3)}
    for i in range(len(dataset)):
        b = dataset.batch([i], random_instruction=False)
        for r in policy.act(b["points"], b["colors"], b["valid"], b["proprio"], b["instruction"]):
            pose, gt = r.pose[0].double().numpy(), b["pose"][0].double().numpy()
            errors[r.stage][0].append(np.linalg.norm(pose[:3] - gt[:3]) * 100)
            angle = (Rotation.from_quat(pose[3:]).inv() * Rotation.from_quat(gt[3:])).magnitude()
            errors[r.stage][1].append(np.degrees(angle))
            errors[r.stage][2].append(float(r.logits["open"][0].argmax() == b["open"][0]))
    for s, (t, rot, opened) in errors.items():
        got = report[f"stage{s}"]
        assert got["trans_err_cm_mean"] == pytest.approx(np.mean(t), abs=1e-3)
        assert got["trans_err_cm_median"] == pytest.approx(np.median(t), abs=1e-3)
        assert got["rot_err_deg_mean"] == pytest.approx(np.mean(rot), abs=1e-2)
        assert got["open_acc"] == pytest.approx(np.mean(opened))
    assert "| stage2 |" in capsys.readouterr().out
    # Stage-1 inference (the ablation) from the same checkpoint.
    assert (
        main(
            [
                "evaluate-offline",
                "--checkpoint",
                str(run),
                "--data",
                str(episodes / "episode4"),
                "--cache",
                str(cache),
                "--stages",
                "2",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    assert "stage2" not in json.loads(out.read_text())


def test_predict_draws_the_stages(trained_run, tmp_path, capsys):
    run, _, episodes = trained_run
    out = tmp_path / "stages.png"
    assert (
        main(["predict", "--checkpoint", str(run), str(episodes / "episode4"), "--frame", "0", "--out", str(out)]) == 0
    )
    image = Image.open(out)
    assert image.width > 5 * 220 and image.height > 3 * 220
    printed = capsys.readouterr().out
    info = json.loads(printed[: printed.rindex("}") + 1])
    assert len(info["stage_poses"]) == 3 and len(info["pose"]) == 7 and info["target_pose"] is not None


def test_policy_command_errors_are_clear(trained_run, tmp_path, capsys):
    run, _, episodes = trained_run
    assert (
        main(
            [
                "train",
                "--data",
                str(episodes / "episode0"),
                "--steps",
                "1",
                "--out",
                str(tmp_path / "x"),
                "--set",
                "network.dpeth=2",
            ]
        )
        == 2
    )
    assert "did you mean 'depth'" in capsys.readouterr().err
    assert (
        main(
            [
                "train",
                "--data",
                str(episodes / "episode0"),
                "--steps",
                "1",
                "--out",
                str(tmp_path / "x"),
                "--config",
                "nonexistent",
            ]
        )
        == 2
    )
    assert "not a preset" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "nothing"), "--steps", "1", "--out", str(tmp_path / "x")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["evaluate-offline", "--checkpoint", str(tmp_path), "--data", str(episodes / "episode4")]) == 2
    assert "no checkpoint here" in capsys.readouterr().err
    assert (
        main(
            [
                "predict",
                "--checkpoint",
                str(run),
                str(episodes / "episode4"),
                "--frame",
                "999",
                "--out",
                str(tmp_path / "p.png"),
            ]
        )
        == 2
    )
    assert "frames 0.." in capsys.readouterr().err


def _copy_checkpoint(run, to):
    import shutil

    from vihe.checkpoint import resolve_checkpoint

    shutil.copytree(run, to)
    return resolve_checkpoint(to)


def test_reachable_tracebacks_are_clear_errors(trained_run, tmp_path, capsys):
    """Each of these ended in a raw traceback once: they must name the problem, exit code 2."""
    import dataclasses
    import os

    import torch

    from vihe.policies.vihe.policy import VIHEPolicy

    run, cache, episodes = trained_run
    ep = str(episodes / "episode4")
    one = tmp_path / "one_stage"
    config = dataclasses.replace(VIHEPolicy.from_pretrained(run).config, num_stages=1, inference_stages=1)
    VIHEPolicy(config).save_pretrained(one)
    assert (
        main(["evaluate-offline", "--checkpoint", str(one), "--data", ep, "--cache", str(cache), "--stages", "3"]) == 2
    )
    assert "--stages 3" in (err := capsys.readouterr().err) and "1 stage(s)" in err
    # an override that changes a trained size: the file and the first tensor are named
    assert main(["evaluate-offline", "--checkpoint", str(run), "--data", ep, "--set", "network.dim=64"]) == 2
    assert "model.safetensors" in (err := capsys.readouterr().err) and "other shapes than the config" in err
    # 'latest' naming a folder that is not there
    (tmp_path / "stale").mkdir()
    (tmp_path / "stale" / "latest").write_text("step_0000099\n")
    assert main(["evaluate-offline", "--checkpoint", str(tmp_path / "stale"), "--data", ep]) == 2
    assert "step_0000099" in capsys.readouterr().err
    # --resume with nothing to resume
    assert main(["train", "--data", ep, "--steps", "1", "--out", str(tmp_path / "empty"), "--resume"]) == 2
    assert "no checkpoint to continue" in capsys.readouterr().err
    # a truncated model.safetensors
    ckpt = _copy_checkpoint(run, tmp_path / "truncated")
    data = (ckpt / "model.safetensors").read_bytes()
    (ckpt / "model.safetensors").write_bytes(data[: len(data) // 2])
    assert main(["evaluate-offline", "--checkpoint", str(tmp_path / "truncated"), "--data", ep]) == 2
    assert "not a readable safetensors file" in (err := capsys.readouterr().err) and "model.safetensors" in err

    # a training state that holds a pickled call: refused, and the call never runs
    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'ran'}",))

    ckpt = _copy_checkpoint(run, tmp_path / "malicious")
    torch.save({"step": 1, "optimizer": Payload()}, ckpt / "training_state.pt")
    resume = ["train", "--data", str(episodes / "episode0"), "--steps", "4", "--out", str(tmp_path / "malicious")]
    resume += ["--cache", str(cache), "--resume", "--no-progress"]
    assert main(resume) == 2
    assert "training_state.pt" in (err := capsys.readouterr().err) and "refused" in err
    assert not (tmp_path / "ran").exists()
    # and a truncated one
    (ckpt / "training_state.pt").write_bytes(b"PK\x03\x04 not a zip")
    assert main(resume) == 2
    assert "not a readable training state" in capsys.readouterr().err


def test_resume_refuses_corrupt_tampered_or_finished_runs(trained_run, tmp_path, capsys):
    """A run at step 2: each broken or finished resume is a clean error naming the file, exit 2."""
    import torch

    run, cache, episodes = trained_run

    def resume(name: str, steps: int = 4) -> list[str]:
        out = str(tmp_path / name)
        data = ["--data", str(episodes / "episode0"), "--cache", str(cache)]
        return ["train", *data, "--steps", str(steps), "--out", out, "--resume", "--no-progress"]

    def refused(argv, *messages) -> None:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert all(m in err for m in messages) and "Traceback" not in err, err

    ckpt = _copy_checkpoint(run, tmp_path / "weights")
    (ckpt / "model.safetensors").write_bytes(b"not safetensors at all")
    refused(resume("weights"), "model.safetensors", "not a readable safetensors file")

    state = torch.load(resolve_state(run), weights_only=True)
    assert state["step"] == 2
    for name, change, message in (
        ("word", {"step": "three"}, "step: expected a non-negative integer, got 'three'"),
        ("huge", {"step": 10**9}, "step 1000000000, but the checkpoint folder step_0000002 is step 2"),
        ("junk", {"optimizer": {"state": {}, "param_groups": [{"junk": 1}]}}, "optimizer or scheduler state"),
        ("shapes", {"optimizer": _reshaped(state["optimizer"])}, "optimizer or scheduler state"),
        ("nodict", {"scheduler": [1, 2]}, "scheduler: expected a state dict"),
    ):
        ckpt = _copy_checkpoint(run, tmp_path / name)
        torch.save({**state, **change}, ckpt / "training_state.pt")
        refused(resume(name), "training_state.pt", message)

    _copy_checkpoint(run, tmp_path / "done")
    for steps in (1, 2):  # at step 2 already: --steps 1 or 2 has nothing left to train
        refused(resume("done", steps), f"--steps: the run in {tmp_path / 'done'} is already at step 2")


def resolve_state(run):
    from vihe.checkpoint import resolve_checkpoint

    return resolve_checkpoint(run) / "training_state.pt"


def _reshaped(optimizer_state: dict) -> dict:
    """The optimizer state with its first moment tensor replaced by one of another shape."""
    import copy

    import torch

    state = copy.deepcopy(optimizer_state)
    first = next(iter(state["state"].values()))
    key = next(k for k, v in first.items() if torch.is_tensor(v) and v.ndim > 0)
    first[key] = torch.zeros(3, 3, 3)
    return state


def test_a_checkpoint_folder_left_half_written_is_removed_on_the_next_start(trained_run, tmp_path, capsys):
    run, cache, episodes = trained_run
    _copy_checkpoint(run, tmp_path / "killed")
    partial = tmp_path / "killed" / "checkpoints" / ".step_0000003.x1y2"  # what a kill during a save leaves
    partial.mkdir()
    (partial / "model.safetensors").write_bytes(b"half")
    argv = ["train", "--data", str(episodes / "episode0"), "--cache", str(cache), "--steps", "3"]
    assert main([*argv, "--out", str(tmp_path / "killed"), "--resume", "--no-progress"]) == 0
    capsys.readouterr()
    assert not partial.exists()
    assert (tmp_path / "killed" / "latest").read_text().strip() == "step_0000003"


def test_train_init_starts_from_a_run_and_refuses_with_resume_or_a_wrong_source(trained_run, tmp_path, capsys):
    run, cache, episodes = trained_run
    common = ["train", "--data", str(episodes / "episode0"), "--steps", "1", "--cache", str(cache), "--no-progress"]
    assert main([*common, "--out", str(tmp_path / "tuned"), "--init", str(run), *_sets(TINY)]) == 0
    assert json.loads((tmp_path / "tuned" / "init_from.json").read_text())["init_from"] == str(run)
    capsys.readouterr()
    assert main([*common, "--out", str(run), "--init", str(run), "--resume"]) == 2
    assert "--init starts a new run" in capsys.readouterr().err
    assert main([*common, "--out", str(tmp_path / "y"), "--init", "pretrained:nothing", *_sets(TINY)]) == 2
    err = capsys.readouterr().err
    assert "training.init_from: pretrained:nothing: no shipped policy named 'nothing'" in err and "Traceback" not in err
