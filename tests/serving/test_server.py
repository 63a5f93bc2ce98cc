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
