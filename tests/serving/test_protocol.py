"""Requests into observations: the cloud a request describes is the one the policy would fuse."""

from __future__ import annotations

import numpy as np

from vihe.data.pointcloud import DEFAULT_BOUNDS, fuse_point_cloud
from vihe.data.rlbench import RLBenchEpisode
from vihe.serving.client import observation_request, opencv_camera
from vihe.serving.codec import packb, unpackb
from vihe.serving.protocol import parse_request


def test_rlbench_cameras_go_out_in_opencv_convention_and_give_the_same_cloud(episode_dir):
    """RLBench stores negative focal lengths; the client turns them into OpenCV's (positive, with
    the camera's x and y axes flipped), and the server's cloud is the local one, point for point."""
    cameras = ("front", "left_shoulder", "right_shoulder", "wrist")
    observation = RLBenchEpisode(episode_dir).observation(0, cameras=cameras)
    front = observation.cameras["front"].camera
    assert front.intrinsics[0, 0] < 0  # RLBench's convention, which the protocol does not allow
    K, T = opencv_camera(front)
    assert K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
    message = unpackb(packb(observation_request(observation, "open the top drawer", 2)))  # over the wire
    request = parse_request(message, DEFAULT_BOUNDS, trained_cameras=cameras)
    points, colors = fuse_point_cloud(observation, cameras, DEFAULT_BOUNDS)
    np.testing.assert_allclose(request.observation.points, points, atol=1e-6)
    np.testing.assert_array_equal(request.observation.colors, (colors * 255).round().astype(np.uint8))
    assert request.step == 2 and request.instruction == "open the top drawer"
    np.testing.assert_allclose(request.observation.gripper_pose, observation.gripper_pose)
    # a policy that median-filters its depth (data.depth_median) gets the same filtered cloud served
    filtered = parse_request(message, DEFAULT_BOUNDS, trained_cameras=cameras, depth_median=5)
    points5, _ = fuse_point_cloud(observation, cameras, DEFAULT_BOUNDS, depth_median=5)
    np.testing.assert_allclose(filtered.observation.points, points5, atol=1e-6)
    assert not np.allclose(points5[: len(points)], points[: len(points5)], atol=1e-4)  # the filter did change it
