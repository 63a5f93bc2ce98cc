"""The policy server against real clients over loopback: openpi-client unchanged, our own client,
authentication, every refused request, limits, concurrency and faults."""

from __future__ import annotations

import socket
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from vihe.data.native import NativeEpisode
from vihe.errors import ConfigError
from vihe.policies.factory import make_policy
from vihe.serving import PolicyClient, ServerError
from vihe.serving.client import observation_request
from vihe.serving.codec import packb, unpackb
from vihe.serving.server import PolicyServer, SafetyLimits, ServerThread

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "pretrained" / "observation"
TOKEN = "s3cret-token"


@pytest.fixture(scope="module")
def policy():
    return make_policy("pretrained", device="cpu")


@pytest.fixture(scope="module")
def observation():
    episode = NativeEpisode(FIXTURE)
    return episode.observation(0), episode.instructions[0]


@pytest.fixture(scope="module")
def local(policy, observation):
    """What the policy answers in-process: the reference every served answer must equal."""
    return policy.predict(observation[0], observation[1], step=0)


@pytest.fixture(scope="module")
def server(policy):
    with ServerThread(PolicyServer(policy, "pretrained", port=0, token=TOKEN, max_message_mb=8)) as running:
        yield running


def _request(observation, **changes):
    message = observation_request(observation[0], observation[1], 0, request_id=7)
    message.update(changes)
    return message


def test_openpi_client_unchanged_gets_the_local_policys_answer(server, observation, local):
    client = WebsocketClientPolicy("127.0.0.1", server.server.port, api_key=TOKEN)
    meta = client.get_server_metadata()
    assert meta["protocol"] == "vihe/1" and meta["policy"] == "pretrained" and meta["stages"] == 3
    assert meta["cameras"] == ["front", "left_shoulder", "right_shoulder", "overhead", "wrist"]
    assert len(meta["workspace"]) == 6
    sent = time.perf_counter()
    reply = client.infer(_request(observation))
    round_trip_ms = (time.perf_counter() - sent) * 1e3
    assert reply["type"] == "action" and reply["id"] == 7 and reply["clamped"] is False
    assert reply["position"].dtype == np.float64 and reply["stage_poses"].shape == (3, 7)
    np.testing.assert_allclose(reply["stage_poses"], np.stack(local.stage_poses), atol=1e-5)
    np.testing.assert_allclose(reply["position"], local.action.position, atol=1e-5)
    assert abs(float(np.dot(reply["quaternion"], local.action.quaternion))) == pytest.approx(1.0, abs=1e-6)
    assert reply["gripper_open"] == local.action.gripper_open
    assert reply["collision_avoidance"] == local.action.collision_avoidance
    # the server's own timing, in ms, fits in the client's round trip (a wrong unit does not)
    assert 0 < reply["timing"]["infer_ms"] <= reply["timing"]["total_ms"] < round_trip_ms


def test_our_client_through_the_factory_and_a_points_request(server, observation, local):
    client = make_policy(server.url, token=TOKEN)
    assert isinstance(client, PolicyClient) and client.metadata["policy"] == "pretrained"
    client.reset()
    action = client.select_action(*observation)
    np.testing.assert_allclose(action.pose[:3], local.action.position, atol=1e-5)
    assert client.decisions == 1
    # The same scene as a fused cloud: the server answers the same.
    from vihe.data.pointcloud import fuse_point_cloud

    points, colors = fuse_point_cloud(observation[0], local_cameras(), None)
    reply = client.request(
        {
            "instruction": observation[1],
            "step": 0,
            "gripper_pose": observation[0].gripper_pose,
            "gripper_open": True,
            "finger_positions": observation[0].gripper_joint_positions,
            "points": points,
            "colors": (colors * 255).round().astype(np.uint8),
        }
    )
    np.testing.assert_allclose(reply["stage_poses"], np.stack(local.stage_poses), atol=1e-5)
    client.close()


def local_cameras():
    return ("front", "left_shoulder", "right_shoulder", "overhead", "wrist")


def test_a_wrong_or_missing_token_is_refused_at_the_handshake_and_health_needs_none(server):
    for token in (None, "wrong"):
        with pytest.raises(InvalidStatus) as refused:
            WebsocketClientPolicy("127.0.0.1", server.server.port, api_key=token)
        assert refused.value.response.status_code == 401
        with pytest.raises(ServerError, match="HTTP 401"):
            PolicyClient(server.url, token=token)
    with urllib.request.urlopen(f"http://127.0.0.1:{server.server.port}/healthz", timeout=10) as answer:
        assert answer.status == 200
    with pytest.raises(ConfigError, match="needs a token"):
        PolicyServer(server.server.policy, "x", host="0.0.0.0")


def _bad_requests(observation):
    camera = observation_request(*observation, 0)["cameras"]["front"]
    good = _request(observation)
    quaternion = good["gripper_pose"].copy()
    quaternion[3:] *= 2

    def cam(**change):
        return {**good, "cameras": {"front": {**camera, **change}}}

    return [
        ({**good, "type": "reset"}, "type: unknown message type 'reset'"),
        ({**good, "speed": 1}, "unknown field(s) speed"),
        ({k: v for k, v in good.items() if k != "instruction"}, "missing field(s) instruction"),
        ({**good, "step": -1}, "step: expected an integer >= 0"),
        ({**good, "gripper_pose": quaternion}, "quaternion (x, y, z, w) must be unit length, its norm is 2"),
        ({**good, "gripper_pose": np.full(7, np.nan)}, "gripper_pose: expected finite values"),
        ({**good, "gripper_pose": np.zeros(6)}, r"gripper_pose: expected shape (7)"),
        (cam(rgb=camera["rgb"].astype(np.float32)), "rgb: expected dtype u1"),
        (cam(depth=camera["depth"][:-1]), "depth: expected shape"),
        (cam(extrinsics=np.full((4, 4), np.inf)), "extrinsics: expected a finite"),
        (cam(intrinsics=-camera["intrinsics"]), "positive focal lengths"),
        ({**good, "cameras": {f"c{i}": camera for i in range(9)}}, "9 cameras; at most 8"),
        (cam(depth=np.zeros_like(camera["depth"])), "no point inside the workspace"),
        ({**good, "points": np.zeros((2, 3), np.float32)}, "either cameras or points"),
        ("just a string", "expected a map"),
    ]


def test_every_bad_request_gets_an_error_naming_it_and_the_connection_stays_open(server, observation, local):
    with connect(server.url, additional_headers={"Authorization": f"Bearer {TOKEN}"}, max_size=None) as ws:
        assert unpackb(ws.recv(timeout=30))["type"] == "metadata"
        for message, expected in _bad_requests(observation):
            ws.send(packb(message))
            reply = unpackb(ws.recv(timeout=30))
            assert reply["type"] == "error" and expected in reply["error"], (expected, reply)
            assert reply["id"] == (7 if isinstance(message, dict) else None)
        ws.send(b"\xc1 garbage")
        assert "not a msgpack message" in unpackb(ws.recv(timeout=30))["error"]
        ws.send("text")
        assert "got a text frame" in unpackb(ws.recv(timeout=30))["error"]
        ws.send(packb(_request(observation)))  # still served, correctly
        reply = unpackb(ws.recv(timeout=30))
        np.testing.assert_allclose(reply["position"], local.action.position, atol=1e-5)


def test_a_frame_over_the_limit_closes_with_1009_and_others_are_still_served(server, observation, local):
    with connect(server.url, additional_headers={"Authorization": f"Bearer {TOKEN}"}, max_size=None) as ws:
        ws.recv(timeout=30)
        ws.send(b"\0" * (9 * 2**20))
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
        assert closed.value.rcvd.code == 1009
    with PolicyClient(server.url, token=TOKEN) as client:
        np.testing.assert_allclose(client.infer(*observation, 0).position, local.action.position, atol=1e-5)


def test_safety_limits_clamp_refuse_and_bound_the_step(policy):
    workspace = np.asarray(policy.config.workspace)
    current = np.array([0.0, 0.0, 0.2])
    clamp = PolicyServer(policy, "x")
    position, clamped = clamp.safe_position(np.array([2.0, 0.0, 0.2]), current)
    assert clamped and position[0] == workspace[3] and position[1:].tolist() == [0.0, 0.2]
    position, clamped = clamp.safe_position(np.array([0.1, 0.0, 0.2]), current)
    assert not clamped and position.tolist() == [0.1, 0.0, 0.2]
    refuse = PolicyServer(policy, "x", safety=SafetyLimits("refuse"))
    with pytest.raises(ValueError, match=r"lies outside the workspace .*on_outside=refuse"):
        refuse.safe_position(np.array([2.0, 0.0, 0.2]), current)
    short = PolicyServer(policy, "x", safety=SafetyLimits(max_translation=0.05))
    position, clamped = short.safe_position(np.array([0.3, 0.0, 0.2]), current)
    assert clamped and np.linalg.norm(position - current) == pytest.approx(0.05)
    with pytest.raises(ConfigError, match="^on_outside: expected clamp or refuse"):
        SafetyLimits("ignore")


def test_concurrent_clients_and_faulty_ones_do_not_disturb_each_other(server, observation, local):
    # A client that disconnects mid-frame: a frame header announcing more bytes than it sends.
    raw = socket.create_connection(("127.0.0.1", server.server.port), timeout=10)
    raw.sendall(
        b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        b"Authorization: Bearer " + TOKEN.encode() + b"\r\n\r\n"
    )
    raw.recv(4096)
    raw.sendall(b"\x82\xfe\x10\x00" + b"\0\0\0\0" + b"partial")
    raw.close()
    answers, errors = [], []

    def run_client():
        try:
            with PolicyClient(server.url, token=TOKEN) as client:
                answers.extend(client.infer(*observation, 0).position for _ in range(2))
        except Exception as exc:  # noqa: BLE001 - collected and asserted below
            errors.append(exc)

    # A client that sends and never reads its replies, while four others are served at once.
    with connect(server.url, additional_headers={"Authorization": f"Bearer {TOKEN}"}, max_size=None) as silent:
        for _ in range(3):
            silent.send(packb(_request(observation)))
        threads = [threading.Thread(target=run_client) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    assert not errors and len(answers) == 8
    for position in answers:
        np.testing.assert_allclose(position, local.action.position, atol=1e-5)


def test_serve_command_errors_are_clear(tmp_path, capsys):
    from vihe.cli import main

    assert main(["serve", "--policy", "pretrained", "--token-file", str(tmp_path / "none")]) == 2
    assert "--token-file" in capsys.readouterr().err
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    try:
        assert main(["serve", "--policy", "pretrained", "--port", str(port)]) == 2
        assert f"--port {port}: cannot listen" in capsys.readouterr().err
    finally:
        taken.close()
    assert main(["serve", "--policy", "pretrained", "--host", "0.0.0.0"]) == 2
    assert "--host 0.0.0.0: serving beyond this machine needs a token" in capsys.readouterr().err
    assert main(["serve", "--policy", "pretrained", "--max-translation", "-1"]) == 2
    assert "--max-translation: expected metres > 0, got -1.0" in capsys.readouterr().err
    # acting overrides reach the served policy's config, checked as any --set
    assert main(["serve", "--policy", "pretrained", "--set", "data.outlier_voxel=-1", "--port", str(port)]) == 2
    assert "data.outlier_voxel: expected 0 (off) or at least 1e-4 metres, got -1.0" in capsys.readouterr().err


def test_healthz_is_refused_nowhere_and_unknown_paths_need_the_token(server):
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(f"http://127.0.0.1:{server.server.port}/other", timeout=10)
    assert refused.value.code == 401


def test_a_restarted_server_loses_nothing_and_the_client_reconnects(policy, observation, local):
    first = ServerThread(PolicyServer(policy, "pretrained", port=0, token=TOKEN))
    port = first.server.port
    client = PolicyClient(first.url, token=TOKEN)
    np.testing.assert_allclose(client.infer(*observation, 0).position, local.action.position, atol=1e-5)
    first.stop()  # killed between two decisions
    with ServerThread(PolicyServer(policy, "pretrained", port=port, token=TOKEN)):
        np.testing.assert_allclose(client.infer(*observation, 0).position, local.action.position, atol=1e-5)
    client.close()


# ---------------------------------------------------------------------------------- hardening (issue 40)
def _ask(server, message) -> dict:
    """One frame (bytes, or a map to encode) over a fresh connection; its decoded reply."""
    with connect(server.url, additional_headers={"Authorization": f"Bearer {TOKEN}"}, max_size=None) as ws:
        ws.recv(timeout=30)
        ws.send(message if isinstance(message, bytes) else packb(message))
        return unpackb(ws.recv(timeout=60))


def _hostile_requests(observation):
    """Requests the server once answered with a NaN action, a traceback, or by accepting them;
    each with the field its error must name and a part of the message."""
    good = _request(observation)
    camera = good["cameras"]["front"]
    singular = np.array([[100.0, 0, 64], [100.0, 100.0, 64], [0, 0, 1]])  # positive focal lengths, det 0
    reflection = camera["extrinsics"].copy()
    reflection[:3, 0] *= -1  # det -1: orthonormal, but a mirror
    return [
        ({**good, "finger_positions": np.array([1e39, 0.04])}, "finger_positions", "finite values (in float32"),
        ({**good, "gripper_pose": np.array([1e39, 0, 0.3, 0, 0, 0, 1.0])}, "gripper_pose", "finite values"),
        ({**good, "step": 2**63}, "step", "< 2**31"),
        ({**good, "step": 2**31}, "step", "< 2**31"),
        ({**good, "step": 1.5}, "step", "expected an integer"),
        ({**good, "instruction": "x" * 1001}, "instruction", "1001 characters; at most 1000"),
        (
            {**good, "cameras": {**good["cameras"], "front": {**camera, "intrinsics": singular}}},
            "cameras.front.intrinsics",
            "[[fx, s, cx], [0, fy, cy], [0, 0, 1]]",
        ),
        (
            {**good, "cameras": {**good["cameras"], "front": {**camera, "extrinsics": reflection}}},
            "cameras.front.extrinsics",
            "reflection",
        ),
    ]


def test_hostile_values_get_a_field_error_and_no_traceback(server, observation, caplog):
    """Each of these once reached the policy (a NaN action marked clamped, or an accepted mirror),
    or raised inside the server (OverflowError, LinAlgError: a traceback in its log)."""
    caplog.set_level("ERROR", logger="vihe.serving.server")
    for message, field, expected in _hostile_requests(observation):
        reply = _ask(server, message)
        assert reply["type"] == "error" and reply["field"] == field and expected in reply["error"], (field, reply)
        assert reply["error"].startswith(field), reply
    frame = packb({**_request(observation), "instruction": "PLACEHOLDER"})  # msgpack packs no 1000-level list
    nested = frame.replace(b"\xabPLACEHOLDER", b"\x91" * 1000 + b"\xc0")  # its repr recursed too deep
    reply = _ask(server, nested)
    assert reply["type"] == "error" and reply["field"] == "instruction" and len(packb(reply)) < 4096, reply
    deeper = frame.replace(b"\xabPLACEHOLDER", b"\x91" * 5000 + b"\xc0")  # beyond msgpack's stack
    assert _ask(server, deeper)["field"] == "frame"
    assert not [r for r in caplog.records if r.levelname == "ERROR"], [r.getMessage() for r in caplog.records]


def test_replies_never_amplify_their_request(server, observation):
    """A 4 MB bad value once came back as a 16.8 MB error; a 100k-key id was echoed in the action."""
    good = _request(observation)
    huge = "x" * (4 * 2**20)
    for message in (
        {**good, "gripper_open": huge},
        {**good, "type": huge},
        {**good, "step": [1] * 2**20},
        {**good, huge: 1},
        {**good, "cameras": {huge: good["cameras"]["front"]}},
        {"x": {"__ndarray__": True, "data": b"", "dtype": huge, "shape": [0]}},
    ):
        frame = packb(message)
        assert len(frame) > 2**20
        reply = _ask(server, frame)
        assert reply["type"] == "error" and len(packb(reply)) < 4096, len(packb(reply))
        assert "..." in reply["error"] or "characters" in reply["error"], reply["error"][:300]
    for bad_id in ({str(i): i for i in range(100_000)}, list(range(10)), np.zeros(3), "i" * 257):
        reply = _ask(server, {**good, "id": bad_id})
        assert reply["type"] == "error" and reply["field"] == "id" and reply["id"] is None, reply
        assert len(packb(reply)) < 4096


def test_non_finite_answers_never_leave_and_the_limits_are_nan_safe(policy):
    """``np.clip`` and the ``max_translation`` step passed a NaN position through (marked clamped)."""
    from vihe.serving.server import check_answer

    current = np.array([0.0, 0.0, 0.2])
    nan = np.array([np.nan, 0.0, 0.2])
    for safety in (SafetyLimits(), SafetyLimits("refuse"), SafetyLimits(max_translation=0.05)):
        with pytest.raises(ValueError, match="^action: the predicted position .* is not finite"):
            PolicyServer(policy, "x", safety=safety).safe_position(nan, current)
    unit, poses = np.array([0.0, 0.0, 0.0, 1.0]), np.zeros((3, 7))
    check_answer(current, unit, poses)  # a finite, unit answer passes
    for position, quaternion, stages in (
        (nan, unit, poses),
        (current, np.full(4, np.nan), poses),
        (current, unit * 2, poses),
        (current, unit, np.full((3, 7), np.inf)),
    ):
        with pytest.raises(ValueError, match="^action: the policy's"):
            check_answer(position, quaternion, stages)
    # A bounded step from a gripper far outside the workspace cannot reach it: refused, not sent outside.
    short = PolicyServer(policy, "x", safety=SafetyLimits(max_translation=0.05))
    with pytest.raises(ValueError, match="^gripper_pose: the gripper at .* more than max_translation"):
        short.safe_position(np.array([0.1, 0.0, 0.2]), np.array([50.0, 0.0, 0.2]))


def test_a_checkpoint_with_nan_weights_is_refused_by_predict_and_serve(tmp_path, capsys):
    """It loaded, and ``predict`` answered NaN with exit 0."""
    from vihe.cli import main
    from vihe.errors import VIHEError
    from vihe.policies.vihe.policy import VIHEPolicy
    from vihe.testing.requests import tiny_policy

    broken = tiny_policy()
    name, tensor = next((n, t) for n, t in broken.state_dict().items() if t.is_floating_point() and t.numel() > 1)
    tensor.view(-1)[1] = float("nan")
    broken.save_pretrained(tmp_path)
    with pytest.raises(VIHEError, match=rf"model\.safetensors: tensor {name} holds 1 non-finite value"):
        VIHEPolicy.from_pretrained(tmp_path)
    episode = str(FIXTURE)
    assert (
        main(["predict", "--checkpoint", str(tmp_path), episode, "--frame", "0", "--out", str(tmp_path / "p.png")]) == 2
    )
    assert f"tensor {name} holds 1 non-finite" in capsys.readouterr().err
    taken = socket.socket()  # were the checkpoint accepted, the taken port would end the command (not hang)
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        assert main(["serve", "--policy", str(tmp_path), "--port", str(taken.getsockname()[1])]) == 2
    finally:
        taken.close()
    assert f"tensor {name} holds 1 non-finite" in capsys.readouterr().err


def test_serve_arguments_are_checked_before_the_model_loads(capsys):
    from vihe.cli import main

    def exit_code(argv):  # an argument's type check exits through argparse (exit 2), the others return 2
        try:
            return main(argv)
        except SystemExit as stop:
            return stop.code

    for flag, value, expected in (
        ("--port", "99999", "--port: expected a port from 0 to 65535"),
        ("--max-message-mb", "nan", "--max-message-mb: expected a finite number > 0"),
        ("--max-translation", "inf", "--max-translation: expected finite metres > 0"),
    ):
        # a policy that does not exist: the argument error comes first, before any loading
        assert exit_code(["serve", "--policy", "/nonexistent/run", flag, value]) == 2
        assert expected in capsys.readouterr().err


def test_many_distinct_instructions_do_not_grow_the_served_cache(observation):
    """The embedding cache kept every instruction forever (120 distinct 1 MB ones: +227 MB)."""
    from vihe.language.encoders import EmbeddingCache, build_encoder
    from vihe.testing.requests import tiny_policy, valid_request

    policy = tiny_policy()
    lang = policy.config.language
    policy.language = EmbeddingCache(
        lambda: build_encoder(lang.encoder, lang.max_tokens), lang.embedding_dim, lang.max_tokens, 3
    )
    server = PolicyServer(policy, "tiny")
    request = valid_request(policy.config.workspace)
    for i in range(8):
        reply = server.reply(packb({**request, "instruction": f"instruction number {i} " + "y" * 900}))
        assert reply["type"] == "action", reply
        assert len(policy.language) <= 3
    assert policy.language.nbytes <= 3 * (8 * lang.embedding_dim * 4 + 1000)
