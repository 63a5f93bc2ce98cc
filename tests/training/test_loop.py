"""The training loop: resume gives the same result, TensorBoard events, checkpoints, DDP (gloo)."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file

from vihe.checkpoint import resolve_checkpoint
from vihe.errors import ConfigError, VIHEError
from vihe.training.loop import train
from vihe.training.optim import build_optimizer, warmup_cosine


def _weights(run):
    return load_file(str(resolve_checkpoint(run) / "model.safetensors"))


def test_resume_continues_to_the_same_result(tiny_run_config, episode_dir, sample_cache, tmp_path):
    # Dropout on: its masks must come from the step's seed too, not from the process's history.
    cfg = tiny_run_config.override(["training.save_every=0", "training.val_every=0", "network.dropout=0.1"])
    straight = train(cfg, [episode_dir], tmp_path / "straight", 4, cache_dir=sample_cache, progress=False)
    assert straight.steps == 4
    # "Interrupted" after 2 of 4 steps (same schedule length), then resumed.
    first = train(cfg, [episode_dir], tmp_path / "resumed", 4, cache_dir=sample_cache, progress=False, max_minutes=0.0)
    assert first.steps == 1
    again = train(cfg, [episode_dir], tmp_path / "resumed", 4, resume=True, cache_dir=sample_cache, progress=False)
    assert again.start_step == 1 and again.steps == 4
    a, b = _weights(tmp_path / "straight"), _weights(tmp_path / "resumed")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=0, rtol=0, msg=k)
    # Checkpoint layout, and the two guards.
    ckpt = resolve_checkpoint(tmp_path / "resumed")
    assert {p.name for p in ckpt.iterdir()} == {
        "model.safetensors",
        "config.json",
        "train_config.json",
        "training_state.pt",
    }
    assert "training" not in json.loads((ckpt / "config.json").read_text())  # the policy's config only
    with pytest.raises(VIHEError, match="already holds a run"):
        train(cfg, [episode_dir], tmp_path / "straight", 4, cache_dir=sample_cache, progress=False)
    with pytest.raises(ConfigError, match="differs from the checkpoint"):
        train(
            cfg.override(["training.lr=0.5"]),
            [episode_dir],
            tmp_path / "straight",
            6,
            resume=True,
            cache_dir=sample_cache,
            progress=False,
        )


def test_training_draws_its_samples_with_the_configured_decision_weights(
    tiny_run_config, episode_dir, sample_cache, tmp_path, monkeypatch
):
    from vihe.data.samples import SampleDataset

    calls, draw = [], SampleDataset.draw

    def recording_draw(self, count, generator, decision_weights=()):
        calls.append((count, tuple(decision_weights)))
        return draw(self, count, generator, decision_weights)

    monkeypatch.setattr(SampleDataset, "draw", recording_draw)
    cfg = tiny_run_config.override(["training.save_every=0", "training.val_every=0", "training.decision_weights=[3,2]"])
    train(cfg, [episode_dir], tmp_path / "weighted", 2, cache_dir=sample_cache, progress=False)
    assert calls == [(cfg.training.batch_size, (3.0, 2.0))] * 2


def test_resume_with_the_autoregressive_rotation_head_continues_to_the_same_result(
    tiny_run_config, episode_dir, sample_cache, tmp_path
):
    """The conditioning jitter is drawn from the step's generator: one the policy kept of its own
    (not in the checkpoint) would draw other shifts after the resume."""
    cfg = tiny_run_config.override(
        ["training.save_every=0", "training.val_every=0", "action.rotation_head=autoregressive"]
    )
    train(cfg, [episode_dir], tmp_path / "straight", 3, cache_dir=sample_cache, progress=False)
    train(cfg, [episode_dir], tmp_path / "resumed", 3, cache_dir=sample_cache, progress=False, max_minutes=0.0)
    train(cfg, [episode_dir], tmp_path / "resumed", 3, resume=True, cache_dir=sample_cache, progress=False)
    a, b = _weights(tmp_path / "straight"), _weights(tmp_path / "resumed")
    assert any("conditioned_rotation" in k for k in a)
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=0, rtol=0, msg=k)


def test_tensorboard_events_and_validation(tiny_run_config, episode_dir, sample_cache, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = tiny_run_config.override(["training.val_every=2", "training.save_every=2", "training.precision=bf16"])
    summary = train(
        cfg, [episode_dir], tmp_path / "run", 3, val_data=[episode_dir], cache_dir=sample_cache, progress=False
    )
    events = EventAccumulator(str(tmp_path / "run" / "tensorboard"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"train/loss", "train/lr", "train/stage2/translation", "val/stage2/trans_err_cm_mean"} <= tags
    assert [e.step for e in events.Scalars("val/stage0/within_1cm_10deg")] == [2, 3]
    assert [e.step for e in events.Scalars("val/stage0/rot_err_axes_deg_median/z")] == [2, 3]
    assert set(summary.validation) == {"samples", "stage0", "stage1", "stage2"}
    assert (tmp_path / "run" / "train_summary.json").is_file()


def test_lamb_comes_from_pytorch_optimizer_and_the_schedule_warms_up_then_decays(tiny_run_config):
    from pytorch_optimizer import Lamb

    opt = build_optimizer(torch.nn.Linear(2, 2).parameters(), tiny_run_config.training)
    assert isinstance(opt, Lamb)
    values = [warmup_cosine(s, 100, 10, 0.0) for s in range(100)]
    assert values[0] == pytest.approx(0.1) and values[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in itertools.pairwise(values[10:])) and values[-1] < 0.01


def test_ddp_two_gloo_processes_match_one_process_of_twice_the_batch(tiny_config, episode_dir, sample_cache, tmp_path):
    common = [
        "--data",
        str(episode_dir),
        "--config",
        "cpu-small",
        "--steps",
        "2",
        "--cache",
        str(sample_cache),
        "--no-progress",
        "--device",
        "cpu",
        "--set",
        "augmentation.in_hand=false",
        "--set",
        "augmentation.scene=false",
        "--set",
        "data.max_points=0",
        "--set",
        "training.precision=fp32",
    ]
    from tests.conftest import TINY

    for item in TINY:
        if not item.startswith(("training.batch_size", "data.max_points")):
            common += ["--set", item]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ddp = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node=2",
            "--master_port=29517",
            "-m",
            "vihe.cli",
            "train",
            *common,
            "--set",
            "training.batch_size=1",
            "--out",
            str(tmp_path / "ddp"),
        ],
        check=False,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    single = subprocess.run(
        [
            sys.executable,
            "-m",
            "vihe.cli",
            "train",
            *common,
            "--set",
            "training.batch_size=2",
            "--out",
            str(tmp_path / "one"),
        ],
        check=False,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert single.returncode == 0, single.stderr[-3000:]
    a, b = _weights(tmp_path / "ddp"), _weights(tmp_path / "one")
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-4, msg=k)


def test_a_bare_cuda_device_under_torchrun_is_the_process_own_gpu():
    from vihe.training.loop import DistInfo, pick_device

    assert pick_device("cuda", DistInfo(rank=3, world=4, local_rank=1)) == torch.device("cuda", 1)
    assert pick_device("cuda:0", DistInfo(rank=3, world=4, local_rank=1)) == torch.device("cuda", 0)  # as asked
    assert pick_device("cuda", DistInfo()) == torch.device("cuda")  # one process: torch's current device
    assert pick_device("cpu", DistInfo(rank=1, world=2, local_rank=1)) == torch.device("cpu")


def test_ctrl_c_says_where_training_stopped_and_how_to_resume(episode_dir, sample_cache, tmp_path):
    """SIGINT to a `vihe train` subprocess after its first checkpoint: no traceback, exit 130, the last
    saved step and the exact command that resumes the run."""
    import shlex
    import signal
    import time

    from tests.conftest import TINY
    from vihe.cli import build_parser

    out = tmp_path / "run"
    argv = ["train", "--data", str(episode_dir), "--steps", "1000", "--out", str(out), "--cache", str(sample_cache)]
    argv += ["--no-progress", "--device", "cpu", "--set", "training.save_every=1"]
    for item in TINY:
        argv += ["--set", item]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(sys.path)}
    # A shell without job control starts background jobs with SIGINT ignored, and a child inherits
    # that: the child takes Python's own Ctrl-C handler back first, as a terminal's Ctrl-C finds it.
    launch = (
        "import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "sys.argv[0] = 'vihe'; runpy.run_module('vihe.cli', run_name='__main__')"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", launch, *argv], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 240
        while not (out / "latest").is_file() and child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert child.poll() is None, child.communicate()
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    saved = (out / "latest").read_text().strip()
    step = int(saved.rsplit("_", 1)[-1])
    assert f"interrupted; the last checkpoint is step {step} ({out / 'checkpoints' / saved})" in err
    command = err.strip().splitlines()[-1].strip()
    words = shlex.split(command)
    assert words[:2] == ["vihe", "train"]
    resumed = build_parser().parse_args(words[1:])
    assert resumed.resume and resumed.out == str(out) and resumed.steps == 1000
    assert resumed.data == [str(episode_dir)] and resumed.cache == str(sample_cache) and resumed.device == "cpu"
    assert resumed.set == ["training.save_every=1", *TINY]


def test_init_from_loads_the_shared_tensors_keeps_a_new_heads_fresh_and_records_it(
    tiny_run_config, episode_dir, sample_cache, tmp_path
):
    from vihe.policies.vihe.policy import VIHEPolicy
    from vihe.training.loop import initialise_from

    cfg = tiny_run_config.override(["training.save_every=0", "training.val_every=0"])
    train(cfg, [episode_dir], tmp_path / "source", 1, cache_dir=sample_cache, progress=False)
    source = _weights(tmp_path / "source")

    windowed = cfg.override(["network.rotation_reader=window"]).policy
    torch.manual_seed(0)
    policy = VIHEPolicy(windowed)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    with pytest.raises(
        VIHEError, match=r"tensor\(s\) of another shape .*heads.0.mlp.0.weight \(32, 128\) vs \(32, 160\)"
    ):
        initialise_from(policy, str(tmp_path / "source"))  # the window features widen the heads' input
    report = initialise_from(policy, str(tmp_path / "source"), reshaped="fresh")
    after = policy.state_dict()
    assert report["fresh"] and set(report["fresh"]) == set(after) - set(source)  # the window reader's
    # the widened layers start fresh whole: their biases too, though those kept their shape
    assert report["reshaped"] == [f"heads.{i}.mlp.0.{p}" for i in range(3) for p in ("weight", "bias")]
    assert set(report["loaded"]) == (set(after) & set(source)) - set(report["reshaped"])
    assert report["unused"] == [k for k in source if k not in after]
    for k in report["loaded"]:
        torch.testing.assert_close(after[k], source[k], atol=0, rtol=0, msg=k)
    for k in report["fresh"] + report["reshaped"]:
        torch.testing.assert_close(after[k], before[k], atol=0, rtol=0, msg=k)
    assert len(report["sha256"]) == 64

    # through train(): the run records it, and a resumed run keeps its own weights
    run = train(
        cfg.override(
            [
                "network.rotation_reader=window",
                f"training.init_from={tmp_path / 'source'}",
                "training.init_reshaped=fresh",
            ]
        ),
        [episode_dir],
        tmp_path / "tuned",
        2,
        cache_dir=sample_cache,
        progress=False,
    )
    assert run.steps == 2
    saved = json.loads((tmp_path / "tuned" / "init_from.json").read_text())
    assert saved["init_from"] == str(tmp_path / "source") and saved["fresh"] == report["fresh"]
    assert saved["source_config"] == cfg.policy.name
    tuned = _weights(tmp_path / "tuned")
    import shutil

    shutil.rmtree(tmp_path / "source")  # a resumed run reads its own checkpoint, not the source
    windowed_cfg = cfg.override(["network.rotation_reader=window"])  # as `--config ... --resume` would give it
    again = train(
        windowed_cfg, [episode_dir], tmp_path / "tuned", 3, resume=True, cache_dir=sample_cache, progress=False
    )
    assert again.start_step == 2 and again.steps == 3 and _weights(tmp_path / "tuned").keys() == tuned.keys()


def test_init_from_refuses_weights_of_another_shape_and_a_missing_source(
    tiny_run_config, episode_dir, sample_cache, tmp_path
):
    cfg = tiny_run_config.override(["training.save_every=0", "training.val_every=0"])
    train(cfg, [episode_dir], tmp_path / "source", 1, cache_dir=sample_cache, progress=False)
    wider = cfg.override([f"training.init_from={tmp_path / 'source'}", f"network.dim={cfg.policy.network.dim * 2}"])
    with pytest.raises(VIHEError, match=r"tensor\(s\) of another shape than this policy's .*init_reshaped=fresh"):
        train(wider, [episode_dir], tmp_path / "wider", 1, cache_dir=sample_cache, progress=False)
    with pytest.raises(VIHEError, match="training.init_from: .*no such run or checkpoint folder"):
        train(
            cfg.override([f"training.init_from={tmp_path / 'nowhere'}"]),
            [episode_dir],
            tmp_path / "x",
            1,
            cache_dir=sample_cache,
            progress=False,
        )
    assert not (tmp_path / "x").exists()  # refused before anything was written
