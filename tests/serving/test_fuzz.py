"""Fuzzing the server (Hypothesis): random and mutated requests and raw bytes through the decoder,
the checks and, for valid ones, a small policy. Every reply is an action that is finite, of unit
quaternion and inside the workspace, or a small error naming a field; nothing else is raised.
A long run: ``python -m benchmarks.fuzz_server --examples 100000``."""

from __future__ import annotations

from collections import Counter

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vihe.serving.server import PolicyServer
from vihe.testing.requests import (
    check_reply,
    frames,
    mutated_requests,
    numeric_mutations,
    tiny_policy,
    valid_request,
)

FUZZ = settings(
    max_examples=120,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)
OUTCOMES: Counter = Counter()


@pytest.fixture(scope="module")
def fuzz_server():
    return PolicyServer(tiny_policy(), "tiny")


def test_the_valid_requests_the_fuzzer_mutates_are_answered(fuzz_server):
    """The starting points are valid (else every mutation would only test an error path)."""
    workspace = fuzz_server.config.workspace
    from vihe.serving.codec import packb

    for form in ("points", "cameras"):
        assert check_reply(fuzz_server.reply(packb(valid_request(workspace, form))), workspace) == "action"


@FUZZ
@given(data=st.data())
def test_any_frame_gets_a_safe_action_or_a_small_error_naming_a_field(fuzz_server, data):
    workspace = fuzz_server.config.workspace
    frame = data.draw(frames(workspace), label="frame")
    OUTCOMES[check_reply(fuzz_server.reply(frame), workspace)] += 1


@settings(FUZZ, max_examples=50)
@given(data=st.data())
def test_mutated_requests_through_the_checks(fuzz_server, data):
    """Only mutated maps (no raw bytes): more of them reach the policy and the answer checks."""
    from vihe.serving.codec import packb

    workspace = fuzz_server.config.workspace
    request = data.draw(mutated_requests(workspace), label="request")
    OUTCOMES[check_reply(fuzz_server.reply(packb(request)), workspace)] += 1


@settings(FUZZ, max_examples=60)
@given(data=st.data())
def test_special_numbers_never_give_a_non_finite_action(fuzz_server, data):
    """One or two numbers of a valid request made NaN, inf, 1e39 (infinite in float32), ...:
    refused with a field error, or answered with a finite action (the bug: a NaN action)."""
    from vihe.serving.codec import packb

    workspace = fuzz_server.config.workspace
    request = data.draw(numeric_mutations(workspace), label="request")
    OUTCOMES[check_reply(fuzz_server.reply(packb(request)), workspace)] += 1


def test_the_fuzzer_reached_both_answers_and_errors():
    """The property tests above saw valid answers and field errors (a generator that only makes
    malformed frames tests little). Runs after them (file order)."""
    if not OUTCOMES:
        pytest.skip("the fuzz tests did not run (selected alone)")
    assert OUTCOMES["action"] > 0 and sum(OUTCOMES.values()) - OUTCOMES["action"] > 0, OUTCOMES
