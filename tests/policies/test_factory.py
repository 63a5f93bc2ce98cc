"""The policy interface and the factory that resolves a policy's name."""

from __future__ import annotations

import numpy as np
import pytest

from vihe.errors import ConfigError, VIHEError
from vihe.policies.base import Action, Policy, SavablePolicy
from vihe.policies.factory import available_pretrained, make_policy, resolve_policy_path
from vihe.policies.vihe.policy import VIHEPolicy


def test_make_policy_resolves_run_checkpoint_and_shipped_names(tiny_config, tmp_path, monkeypatch):
    from vihe.policies import factory

    VIHEPolicy(tiny_config).save_pretrained(tmp_path / "ckpt")
    policy = make_policy(tmp_path / "ckpt")
    assert isinstance(policy, VIHEPolicy) and isinstance(policy, Policy) and isinstance(policy, SavablePolicy)
    # shipped policies: pretrained -> <root>/vihe, pretrained:<name> -> <root>/<name>
    root = tmp_path / "shipped"
    VIHEPolicy(tiny_config).save_pretrained(root / "vihe")
    (root / "rvt").mkdir()  # no weights: not a shipped policy
    assert available_pretrained(root) == ["vihe"]
    assert resolve_policy_path("pretrained", root) == root / "vihe"
    assert resolve_policy_path("pretrained:vihe", root) == root / "vihe"
    with pytest.raises(VIHEError, match=r"pretrained:rvt: no shipped policy named 'rvt' \(shipped: pretrained:vihe\)"):
        resolve_policy_path("pretrained:rvt", root)
    monkeypatch.setattr(factory, "PRETRAINED_DIR", tmp_path / "none")
    with pytest.raises(VIHEError, match="none in this installation"):
        resolve_policy_path("pretrained", tmp_path / "none")
    assert resolve_policy_path(tmp_path / "ckpt") == tmp_path / "ckpt"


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
    from vihe.policies.base import PrivilegedPolicy
    from vihe.sim.oracle import OraclePolicy

    oracle = make_policy("oracle", oracle_frame="tcp")
    assert isinstance(oracle, OraclePolicy) and oracle.frame == "tcp"
    assert isinstance(oracle, Policy) and isinstance(oracle, PrivilegedPolicy) and not oracle.observes
    with pytest.raises(VIHEError, match="no config to change"):
        make_policy("oracle", overrides=["inference_stages=1"])
    with pytest.raises(ConfigError, match="oracle frame: expected one of object, tcp"):
        make_policy("oracle", oracle_frame="hand")
    with pytest.raises(RuntimeError, match="begin_episode"):
        oracle.select_action(None, "push the cube")
