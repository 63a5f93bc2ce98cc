"""``vihe import rlbench SRC DST``: PerAct/RLBench episodes rewritten in vihe's native format, so
RLBench data and a lab's own recordings train through one path.

Images are decoded once (depth from RLBench's RGB-coded PNGs into float32 metres), keyframes are
found with the given thresholds and stored, so the native copy gives the same clouds and actions.
"""

from __future__ import annotations

from pathlib import Path

from vihe.data.episodes import find_episodes
from vihe.data.recording import EpisodeWriter
from vihe.data.rlbench import RLBenchEpisode
from vihe.data.samples import episode_samples
from vihe.errors import EpisodeFormatError


def import_rlbench(
    src: str | Path,
    dst: str | Path,
    *,
    frame_stride: int = 1,
    cameras: tuple[str, ...] | None = None,
    stopping_delta: float = 0.1,
    stopped_buffer: int = 4,
    progress: bool = True,
) -> list[Path]:
    """Convert every RLBench episode under ``src`` into ``dst`` (the same relative folders).

    ``frame_stride``: images at every frame (1) or only at the training sample starts of that
    stride (keyframes and every n-th frame between them: what ``vihe train`` reads, far smaller);
    ``cameras``: a subset (default: all the episode has). Returns the written episode folders.
    """
    from tqdm import tqdm

    if frame_stride < 1:
        raise EpisodeFormatError(f"frame_stride: expected >= 1, got {frame_stride}", param="frame_stride")
    src, dst = Path(src), Path(dst)
    episodes = [e for e in find_episodes(src) if isinstance(e, RLBenchEpisode)]
    if not episodes:
        raise EpisodeFormatError(f"{src}: no RLBench episodes (low_dim_obs.pkl) found")
    written = []
    for episode in tqdm(episodes, desc="import", unit="episode", disable=not progress):
        names = tuple(cameras or episode.cameras)
        missing = [c for c in names if c not in episode.cameras]
        if missing:
            raise EpisodeFormatError(
                f"{episode.path}: no camera {', '.join(missing)} (it has {', '.join(episode.cameras)})"
            )
        keyframes = episode.find_keyframes(stopping_delta, stopped_buffer)
        if frame_stride == 1:
            imaged = set(range(episode.num_frames))
        else:
            imaged = {s.frame for s in episode_samples(keyframes, episode.num_frames, frame_stride)} | set(keyframes)
        relative = episode.path.relative_to(src) if episode.path != src else Path(episode.path.name)
        target = dst / relative
        settings = {"data.cameras": list(cameras)} if cameras else {}
        with EpisodeWriter(
            target,
            task=_task_name(episode),
            instructions=episode.instructions,
            variation=episode.variation or 0,
            settings=settings,
            extra={"source": {"format": "rlbench", "path": str(episode.path)}},
        ) as writer:
            marked = set(keyframes)
            for t, state in enumerate(episode.states):
                views = episode.observation(t, cameras=names).cameras if t in imaged else None
                writer.add_frame(
                    state.gripper_pose,
                    state.gripper_open,
                    views,
                    gripper_joint_positions=state.gripper_joint_positions,
                    joint_positions=state.joint_positions,
                    joint_velocities=state.joint_velocities,
                    ignore_collisions=state.ignore_collisions,
                    keyframe=t in marked,
                )
        written.append(target)
    return written


def _task_name(episode: RLBenchEpisode) -> str:
    # <task>/all_variations/episodes/episodeN or <task>/variationN/episodes/episodeN
    parts = episode.path.parts
    return parts[-4] if len(parts) >= 4 else episode.path.parent.name
