"""The factory that resolves a policy's name, the policy types it loads saved configs with, and
the imports it must not need."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from vihe.checkpoint import available_pretrained, policy_digest, resolve_policy_path, saved_policy_type
from vihe.errors import ConfigError, VIHEError
from vihe.policies import registry
from vihe.policies.base import Action
from vihe.policies.factory import make_policy
from vihe.policies.registry import get_policy_class, register_policy
from vihe.policies.vihe.policy import VIHEPolicy


def _weights_equal(a: VIHEPolicy, b: VIHEPolicy) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_make_policy_resolves_run_checkpoint_and_shipped_names(tiny_config, tmp_path):
    torch.manual_seed(0)
    saved = VIHEPolicy(tiny_config)
    saved.save_pretrained(tmp_path / "ckpt")
    loaded = make_policy(tmp_path / "ckpt")
    assert isinstance(loaded, VIHEPolicy) and loaded.config == tiny_config and _weights_equal(loaded, saved)
    # a run folder: the checkpoint its ``latest`` names, not another one beside it
    run = tmp_path / "run"
    older, newer = VIHEPolicy(tiny_config), VIHEPolicy(tiny_config)
    older.save_pretrained(run / "checkpoints" / "step_0000001")
    newer.save_pretrained(run / "checkpoints" / "step_0000002")
    (run / "latest").write_text("step_0000002\n")
    assert _weights_equal(make_policy(run), newer) and not _weights_equal(make_policy(run), older)
    # shipped policies: pretrained -> <root>/vihe, pretrained:<name> -> <root>/<name>
    root = tmp_path / "shipped"
    VIHEPolicy(tiny_config).save_pretrained(root / "vihe")
    (root / "rvt").mkdir()  # no weights: not a shipped policy
    assert available_pretrained(root) == ["vihe"]
    assert resolve_policy_path("pretrained", root) == root / "vihe"
    assert resolve_policy_path("pretrained:vihe", root) == root / "vihe"
    with pytest.raises(VIHEError, match=r"pretrained:rvt: no shipped policy named 'rvt' \(shipped: pretrained:vihe\)"):
        resolve_policy_path("pretrained:rvt", root)
    with pytest.raises(VIHEError, match="none in this installation"):
        resolve_policy_path("pretrained", tmp_path / "none")
    assert resolve_policy_path(tmp_path / "ckpt") == tmp_path / "ckpt"


def test_a_policy_digest_names_the_weights_and_config_whatever_the_path(tiny_config, tmp_path):
    torch.manual_seed(0)
    policy = VIHEPolicy(tiny_config)
    policy.save_pretrained(tmp_path / "run" / "checkpoints" / "step_0000001")
    (tmp_path / "run" / "latest").write_text("step_0000001\n")
    policy.save_pretrained(tmp_path / "copy")
    assert policy_digest(tmp_path / "run") == policy_digest(tmp_path / "copy")  # a run, its checkpoint's copy
    config = json.loads((tmp_path / "copy" / "config.json").read_text())
    (tmp_path / "copy" / "config.json").write_text(json.dumps({**config, "inference_stages": 1}))
    assert policy_digest(tmp_path / "run") != policy_digest(tmp_path / "copy")
    VIHEPolicy(tiny_config).save_pretrained(tmp_path / "other")  # new weights
    assert policy_digest(tmp_path / "run") != policy_digest(tmp_path / "other")
    assert len(policy_digest("pretrained")) == 64
    # safetensors writes its metadata keys in no fixed order: the same tensors, header reordered
    raw = (tmp_path / "other" / "model.safetensors").read_bytes()
    size = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + size])
    header["__metadata__"] = dict(reversed(list(header["__metadata__"].items())))
    reordered = json.dumps(dict(reversed(list(header.items())))).encode()
    assert reordered != raw[8 : 8 + size]
    shutil.copytree(tmp_path / "other", tmp_path / "reordered")
    (tmp_path / "reordered" / "model.safetensors").write_bytes(
        len(reordered).to_bytes(8, "little") + reordered + raw[8 + size :]
    )
    assert policy_digest(tmp_path / "reordered") == policy_digest(tmp_path / "other")
    with pytest.raises(VIHEError, match="no such run"):
        policy_digest(tmp_path / "none")


def test_a_saved_config_names_its_type_and_the_factory_loads_it_with_that_class(tiny_config, tmp_path, monkeypatch):
    """A fresh save carries ``type``; make_policy hands the folder to the class registered for it."""
    VIHEPolicy(tiny_config).save_pretrained(tmp_path / "ckpt")
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["type"] == "vihe"
    assert get_policy_class("vihe") is VIHEPolicy and VIHEPolicy.policy_type == "vihe"

    monkeypatch.setattr(registry, "_registered", dict(registry._registered))  # forget the test type after

    @register_policy("echo")
    class EchoPolicy:
        def __init__(self, path, device, overrides):
            self.path, self.device, self.overrides = path, device, overrides

        @classmethod
        def from_pretrained(cls, path, device=None, overrides=None):
            return cls(path, device, overrides)

    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    (tmp_path / "echo").mkdir()
    (tmp_path / "echo" / "config.json").write_text(json.dumps({**config, "type": "echo"}))
    (tmp_path / "echo" / "model.safetensors").write_bytes(b"")
    policy = make_policy(tmp_path / "echo", device="cpu", overrides=["inference_stages=1"])
    assert isinstance(policy, EchoPolicy) and policy.path == tmp_path / "echo"
    assert (policy.device, policy.overrides) == ("cpu", ["inference_stages=1"])
    assert "echo" in registry.known_policy_types()
    with pytest.raises(ValueError, match="already registered"):
        register_policy("vihe")(EchoPolicy)


def test_an_unknown_type_names_the_file_the_type_and_the_known_types(tiny_config, tmp_path):
    VIHEPolicy(tiny_config).save_pretrained(tmp_path / "ckpt")
    path = tmp_path / "ckpt" / "config.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "type": "diffusion"}))
    with pytest.raises(VIHEError, match=r"ckpt/config.json: unknown policy type 'diffusion' \(known types: vihe\)"):
        make_policy(tmp_path / "ckpt")
    with pytest.raises(ConfigError, match="type: expected one of 'vihe'"):  # VIHE's own loader refuses it too
        VIHEPolicy.from_pretrained(tmp_path / "ckpt")
    path.write_text(json.dumps({**json.loads(path.read_text()), "type": 3}))
    with pytest.raises(VIHEError, match="type: expected a string, got 3"):
        make_policy(tmp_path / "ckpt")


def test_a_config_saved_before_types_existed_loads_as_vihe(tiny_config, tmp_path):
    """Older run folders' configs have no ``type``: they hold VIHE policies (RVT included)."""
    torch.manual_seed(1)
    saved = VIHEPolicy(tiny_config)
    saved.save_pretrained(tmp_path / "old")
    path = tmp_path / "old" / "config.json"
    data = json.loads(path.read_text())
    del data["type"]
    path.write_text(json.dumps(data))
    assert saved_policy_type(tmp_path / "old") == "vihe"
    loaded = make_policy(tmp_path / "old")
    assert isinstance(loaded, VIHEPolicy) and loaded.config == tiny_config and _weights_equal(loaded, saved)
    rvt = make_policy("pretrained:rvt")
    assert isinstance(rvt, VIHEPolicy) and rvt.config.num_stages == 1  # the RVT baseline is a VIHE config


def _imported_after(statement: str) -> set[str]:
    code = f"import sys; {statement}; print(' '.join(m for m in sys.modules if m.startswith('vihe')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_no_import_cycle_between_the_factory_and_the_policies_it_makes():
    """Loading a policy needs nothing of the factory; the factory imports a kind only when asked."""
    for module in ("vihe.policies.vihe.policy", "vihe.sim.oracle", "vihe.serving.client"):
        assert "vihe.policies.factory" not in _imported_after(f"import {module}"), module
    factory = _imported_after("import vihe.policies.factory")
    assert not factory & {"vihe.policies.vihe.policy", "vihe.sim.oracle", "vihe.serving.client"}
    assert "vihe.policies.vihe.policy" in _imported_after(
        "from vihe.policies.registry import get_policy_class; get_policy_class('vihe')"
    )


def test_select_action_counts_the_episode_decisions(tiny_config, episode_dir):
    """The decision count feeds the proprioception's time input: ``select_action`` counts,
    ``reset`` starts again, ``predict(step=k)`` answers as the k-th decision would."""
    from vihe.data.rlbench import RLBenchEpisode

    policy = VIHEPolicy(tiny_config).eval()
    obs = RLBenchEpisode(episode_dir).observation(0, cameras=tuple(tiny_config.data.cameras))
    first = policy.select_action(obs, "open the top drawer")
    second = policy.select_action(obs, "open the top drawer")
    assert isinstance(first, Action) and policy.decisions == 2
    np.testing.assert_allclose(first.pose, policy.predict(obs, "open the top drawer", step=0).action.pose)
    np.testing.assert_allclose(second.pose, policy.predict(obs, "open the top drawer", step=1).action.pose)
    assert policy.decisions == 2  # predict does not count
    # the count reaches the network (else the checks above could not fail)
    early, late = (policy.predict(obs, "open the top drawer", step=k).heatmaps[0] for k in (0, 5))
    assert np.abs(early - late).max() > 1e-6
    policy.reset()
    np.testing.assert_allclose(policy.select_action(obs, "open the top drawer").pose, first.pose)


def test_the_oracle_is_a_privileged_policy_the_factory_resolves():
    from vihe.sim.oracle import OraclePolicy

    oracle = make_policy("oracle", oracle_frame="tcp")
    assert isinstance(oracle, OraclePolicy) and oracle.frame == "tcp"
    assert oracle.observes is False  # the runner renders nothing for it
    assert oracle.episode_info() == {"object_keyframes": 0}
    with pytest.raises(VIHEError, match="no config to change"):
        make_policy("oracle", overrides=["inference_stages=1"])
    with pytest.raises(ConfigError, match="oracle frame: expected one of object, tcp"):
        make_policy("oracle", oracle_frame="hand")
    with pytest.raises(RuntimeError, match="begin_episode"):
        oracle.select_action(None, "push the cube")
    with pytest.raises(VIHEError, match="a served policy's config is the server's"):
        make_policy("ws://localhost:1", overrides=["inference_stages=1"])
