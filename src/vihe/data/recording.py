"""Recording episodes in vihe's native format, frame by frame: what a lab's recording loop (or the
simulator standing in for the robot) calls. ``docs/EPISODE_FORMAT.md`` is the schema.

    with EpisodeWriter("demos/pick/episodes/episode0", task="pick", instructions=["pick up the cube"],
                       workspace=[-0.3, -0.5, 0.0, 0.7, 0.5, 1.0]) as writer:
        for each control step:
            writer.add_frame(gripper_pose, gripper_open, cameras={"front": CameraObservation(...)},
                             joint_positions=q, joint_velocities=dq, keyframe=False)

Images go to disk as they arrive (memory stays flat over a long demonstration) under a temporary
folder, renamed into place when the episode closes; an exception inside the ``with`` block
discards it, so a reader never sees half an episode. Keyframes are the frames marked
``keyframe=True`` (kinesthetic teaching: the teacher marks them) or, if none is marked, found
afterwards by PerAct's heuristic on the joint velocities (``stopping_delta``, ``stopped_buffer``).
:func:`write_episode` writes a whole episode at once (a simulator's, which has every array).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from vihe.data.episode_schema import check_camera_name, validate_episode_meta
from vihe.data.keyframes import discover_keyframes
from vihe.data.native import EPISODE_FILE, FORMAT, VERSION
from vihe.data.observation import CameraObservation, Observation
from vihe.errors import EpisodeFormatError

PER_FRAME = ("gripper_pose", "gripper_open", "gripper_joint_positions", "joint_positions", "joint_velocities")


class EpisodeWriter:
    """Write one episode at ``path`` (see the module docstring).

    Args:
        task, instructions: what the demonstration does (at least one phrasing).
        workspace: the cube the policy should see, declared to ``vihe train`` (optional).
        stopping_delta, stopped_buffer: the keyframe heuristic's thresholds, when none is marked.
        seed, variation: recorded as given (simulation seeds; task variations).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        task: str,
        instructions: list[str],
        workspace: list[float] | None = None,
        stopping_delta: float = 0.1,
        stopped_buffer: int = 4,
        seed: int = 0,
        variation: int = 0,
        settings: dict | None = None,
        extra: dict | None = None,
    ) -> None:
        if not instructions or not all(isinstance(i, str) and i.strip() for i in instructions):
            raise EpisodeFormatError("EpisodeWriter: instructions must be a non-empty list of non-empty strings")
        self.path = Path(path)
        self.meta = {"task": task, "seed": int(seed), "instructions": list(instructions), "variation": int(variation)}
        self.settings = dict(settings or {})
        if workspace is not None:
            if len(workspace) != 6:
                raise EpisodeFormatError(f"EpisodeWriter: workspace needs 6 numbers, got {list(workspace)}")
            self.settings["workspace"] = [float(x) for x in workspace]
        self.extra = dict(extra or {})
        self.stopping_delta, self.stopped_buffer = stopping_delta, stopped_buffer
        self.frames: dict[str, list] = {k: [] for k in (*PER_FRAME, "ignore_collisions")}
        self.marked: list[int] = []
        self.params: dict[str, dict] = {}
        self.cameras: set[str] = set()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp: Path | None = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=self.path.parent))

    @property
    def num_frames(self) -> int:
        return len(self.frames["gripper_pose"])

    def add_frame(
        self,
        gripper_pose,
        gripper_open: float,
        cameras: dict[str, CameraObservation] | None = None,
        *,
        gripper_joint_positions=(0.0, 0.0),
        joint_positions=None,
        joint_velocities=None,
        ignore_collisions: float = 0.0,
        keyframe: bool = False,
    ) -> int:
        """Append frame ``t`` (returned): the robot's state and, when given, its cameras' images.

        ``gripper_pose``: (7,) xyz + xyzw in the world frame; ``cameras``: name ->
        :class:`CameraObservation` (RGB, metric depth, OpenCV intrinsics, camera-to-world
        extrinsics); ``joint_velocities`` are what the keyframe heuristic reads."""
        if self._tmp is None:
            raise EpisodeFormatError(f"{self.path}: the episode is closed")
        t = self.num_frames
        pose = np.asarray(gripper_pose, dtype=np.float64)
        if pose.shape != (7,) or not np.isfinite(pose).all():
            raise EpisodeFormatError(f"frame {t}: gripper_pose must be 7 finite numbers, got {pose.tolist()}")
        joints = None if joint_positions is None else np.asarray(joint_positions, np.float64).tolist()
        speeds = None if joint_velocities is None else np.asarray(joint_velocities, np.float64).tolist()
        for key, value in (
            ("gripper_pose", pose.tolist()),
            ("gripper_open", float(gripper_open)),
            ("gripper_joint_positions", np.asarray(gripper_joint_positions, np.float64).tolist()),
            ("joint_positions", joints),
            ("joint_velocities", speeds),
            ("ignore_collisions", float(ignore_collisions)),
        ):
            self.frames[key].append(value)
        if keyframe:
            self.marked.append(t)
        if cameras:
            for name in cameras:  # checked before anything is written: a name becomes a folder name
                check_camera_name(name, f"{self.path}: frame {t}")
            self.params[str(t)] = {}
            for name, view in cameras.items():
                for kind in ("rgb", "depth"):
                    (self._tmp / f"{name}_{kind}").mkdir(exist_ok=True)
                Image.fromarray(np.ascontiguousarray(view.rgb)).save(self._tmp / f"{name}_rgb" / f"{t}.png")
                np.save(self._tmp / f"{name}_depth" / f"{t}.npy", np.asarray(view.depth, dtype=np.float32))
                self.params[str(t)][name] = view.camera.to_dict()
                self.cameras.add(name)
        return t

    def keyframes(self) -> list[int]:
        """The marked frames, or the heuristic's (which needs ``joint_velocities`` at every frame)."""
        if self.marked:
            return sorted(set(self.marked))
        speeds = self.frames["joint_velocities"]
        if any(v is None for v in speeds):
            raise EpisodeFormatError(
                f"{self.path}: no keyframe marked and joint_velocities missing at some frames; mark keyframes "
                "(add_frame(..., keyframe=True)) or record joint velocities for the heuristic"
            )
        return discover_keyframes(
            np.asarray(self.frames["gripper_open"]), np.asarray(speeds), self.stopping_delta, self.stopped_buffer
        )

    def close(self) -> Path:
        """Find the keyframes, write ``episode.json`` and move the episode into place."""
        if self._tmp is None:
            return self.path
        try:
            if not self.params:
                raise EpisodeFormatError(f"{self.path}: no frame with camera images was recorded")
            keyframes = self.keyframes()
            frames = dict(self.frames)
            for key in ("joint_positions", "joint_velocities"):  # unknown joints: zeros of the known width
                width = next((len(v) for v in frames[key] if v is not None), 7)
                frames[key] = [v if v is not None else [0.0] * width for v in frames[key]]
            meta = {
                "format": FORMAT,
                "version": VERSION,
                **self.meta,
                "cameras": sorted(self.cameras),
                "keyframes": [int(k) for k in keyframes],
                "rendered": sorted(int(t) for t in self.params),
                "frames": frames,
                "camera_params": self.params,
                "settings": self.settings,
                **self.extra,
            }
            validate_episode_meta(meta, self.path / EPISODE_FILE)  # what readers accept, nothing else
            (self._tmp / EPISODE_FILE).write_text(json.dumps(meta, allow_nan=False))
            if self.path.exists():
                shutil.rmtree(self.path)
            os.rename(self._tmp, self.path)
        except BaseException:
            self.discard()
            raise
        self._tmp = None
        return self.path

    def discard(self) -> None:
        """Drop everything written so far."""
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __enter__(self):
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self.discard()


def write_episode(
    path: str | Path,
    *,
    task: str,
    seed: int,
    instructions: list[str],
    frames: dict,
    keyframes: list[int],
    observations: dict[int, Observation],
    variation: int = 0,
    settings: dict | None = None,
    extra: dict | None = None,
) -> Path:
    """Write a native episode atomically from whole arrays (:class:`EpisodeWriter` records one
    frame at a time; this calls it).

    ``frames``: per-frame lists ``gripper_pose, gripper_open, gripper_joint_positions,
    joint_positions, joint_velocities, ignore_collisions``; ``observations``: frame -> the
    rendered :class:`Observation`; ``settings``: config settings the scene implies (workspace,
    cameras: see :func:`vihe.data.episodes.declared_settings`).
    """
    n = len(frames["gripper_pose"])
    for key in ("gripper_open", "gripper_joint_positions", "joint_positions", "joint_velocities", "ignore_collisions"):
        if len(frames[key]) != n:
            raise EpisodeFormatError(f"write_episode: frames[{key!r}] has {len(frames[key])} entries, expected {n}")
    if not observations:
        raise EpisodeFormatError("write_episode: no rendered observation")
    if not keyframes:
        raise EpisodeFormatError("write_episode: no keyframe")
    marked = set(keyframes)
    with EpisodeWriter(
        path, task=task, instructions=instructions, seed=seed, variation=variation, settings=settings, extra=extra
    ) as writer:
        for t in range(n):
            writer.add_frame(
                frames["gripper_pose"][t],
                frames["gripper_open"][t],
                observations[t].cameras if t in observations else None,
                gripper_joint_positions=frames["gripper_joint_positions"][t],
                joint_positions=frames["joint_positions"][t],
                joint_velocities=frames["joint_velocities"][t],
                ignore_collisions=frames["ignore_collisions"][t],
                keyframe=t in marked,
            )
    return path
