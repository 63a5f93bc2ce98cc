"""Training samples as RVT/PerAct build them, and the preprocessing cache that holds them.

A sample starts at a frame (frame 0, every keyframe but the last, and every ``frame_stride``-th
frame before the last keyframe) and its target is the action at the next keyframe: the gripper
pose, gripper open, and the collision flag RVT takes (the ``ignore_collisions`` recorded one
frame before the keyframe; we store its complement, "use collision avoidance").

The cache holds, per episode, the fused and cropped point cloud of every start frame, the
actions and the instructions, so epochs never decode a PNG again. One folder per episode::

    <cache>/<key>/points.npy   (P, 3) float32, all start frames concatenated (memory-mapped)
                  colors.npy   (P, 3) uint8
                  offsets.npy  (S + 1,) int64: sample i owns rows offsets[i]:offsets[i+1]
                  samples.json per sample: frame, keyframe, step, pose, open, collision, proprio,
                  the start frame's gripper pose
                  (+ instructions, the episode path, and what the key was made from)

``key`` hashes the episode's path and pickle (size, mtime) with every preprocessing setting. The
folder is written under a temporary name and renamed into place, so a crash mid-write leaves no
half cache; a concurrent writer of the same key simply loses the rename race. A batch's point
subset and proprioception are encoded as acting encodes them (``vihe.policies.vihe.processor_vihe``). Samples, cache
and batching stay in one file (a little over 300 lines): the cache layout is what the batches read.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vihe.data.episodes import episode_keyframes, find_episodes
from vihe.data.pointcloud import drop_outliers, fuse_point_cloud
from vihe.errors import ConfigError, EpisodeFormatError
from vihe.policies.vihe.processor_vihe import PROPRIO_TIME, proprioception, subsample_indices

CACHE_VERSION = 2  # 2: samples keep the start frame's gripper pose
Tensor = torch.Tensor


@dataclass(frozen=True)
class SampleSpec:
    """``frame`` -> action at ``keyframe``; ``step`` = decisions before it (for the time input)."""

    frame: int
    keyframe: int
    step: int


def episode_samples(
    keyframes: list[int], num_frames: int, frame_stride: int, keyframes_only: bool = False
) -> list[SampleSpec]:
    """Start frames and their next keyframe. Keyframe starts: 0 and every keyframe but the last."""
    if not keyframes:
        return []
    starts = {0, *keyframes[:-1]}
    if frame_stride > 0 and not keyframes_only:
        starts.update(range(0, keyframes[-1], frame_stride))
    specs = []
    for frame in sorted(starts):
        step, nxt = decision_step(keyframes, frame)
        specs.append(SampleSpec(frame, nxt, step))
    return specs


def decision_step(keyframes: list[int], frame: int) -> tuple[int, int | None]:
    """A decision at ``frame``: the keyframe decisions made before it (the policy's time input)
    and the keyframe it is to reach (the next one; None after the last)."""
    return sum(1 for k in keyframes if k <= frame), next((k for k in keyframes if k > frame), None)


def default_cache_dir() -> Path:
    return Path(os.environ.get("VIHE_CACHE_DIR") or Path.home() / ".cache" / "vihe" / "samples")


def _cache_key(episode, settings: dict) -> str:
    stat = episode.marker_file.stat()
    ident = {
        "v": CACHE_VERSION,
        "path": str(episode.path.resolve()),
        "size": stat.st_size,
        "mtime": stat.st_mtime_ns,
        **settings,
    }
    return hashlib.sha1(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:20]


WORKSPACE_HINT = (
    "set `workspace` to this data's scene (ManiSkill demonstrations from `vihe sim generate` "
    "declare theirs; older ones need --set 'workspace=[-0.45,-0.5,-0.05,0.55,0.5,0.95]', "
    "see docs/simulation.md)"
)


def check_targets_in_bounds(episodes: list[EpisodeSamples], bounds) -> int:
    """How many sample targets (next-keyframe gripper positions) lie outside ``bounds``; raises
    when most do: the workspace then does not describe this data (another scene's frame)."""
    lo, hi = np.asarray(bounds[:3]), np.asarray(bounds[3:])
    positions = np.array([s["pose"][:3] for ep in episodes for s in ep.samples], dtype=np.float64).reshape(-1, 3)
    outside = int((~((positions >= lo) & (positions <= hi)).all(axis=1)).sum())
    if len(positions) and outside > len(positions) / 2:
        raise ConfigError(
            f"{outside} of {len(positions)} training targets lie outside the workspace {list(bounds)} "
            f"(targets span {positions.min(0).round(3).tolist()} .. "
            f"{positions.max(0).round(3).tolist()}); {WORKSPACE_HINT}"
        )
    return outside


@dataclass
class EpisodeSamples:
    """The cached samples of one episode (arrays memory-mapped)."""

    path: Path
    points: np.ndarray
    colors: np.ndarray
    offsets: np.ndarray
    samples: list[dict]
    instructions: list[str]
    source: str

    def __len__(self) -> int:
        return len(self.samples)

    def cloud(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return self.points[a:b], self.colors[a:b]


def _write_episode(episode, specs: list[SampleSpec], cameras, bounds, target: Path, settings: dict) -> None:
    states = episode.states
    clouds, colors, samples = [], [], []
    for spec in specs:
        obs = episode.observation(spec.frame, cameras=tuple(cameras))
        pts, cols = fuse_point_cloud(obs, cameras, bounds, settings.get("depth_median", 0))
        if "outliers" in settings:
            pts, cols = drop_outliers(pts, cols, *settings["outliers"])
        if len(pts) == 0:
            raise EpisodeFormatError(
                f"{episode.path}: frame {spec.frame} has no point inside the workspace bounds {bounds}; "
                f"{WORKSPACE_HINT}"
            )
        clouds.append(pts)
        colors.append(np.round(cols * 255).astype(np.uint8))
        key = states[spec.keyframe]
        before = states[max(0, spec.keyframe - 1)]
        start = states[spec.frame]
        samples.append(
            {
                "frame": spec.frame,
                "keyframe": spec.keyframe,
                "step": spec.step,
                "pose": key.gripper_pose.tolist(),
                "open": float(key.gripper_open),
                "collision": 1.0 - float(before.ignore_collisions),
                "gripper_open": float(start.gripper_open),
                "finger_joints": start.gripper_joint_positions.tolist(),
                "gripper_pose": start.gripper_pose.tolist(),
            }
        )
    offsets = np.cumsum([0] + [len(c) for c in clouds]).astype(np.int64)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        np.save(tmp / "points.npy", np.concatenate(clouds))
        np.save(tmp / "colors.npy", np.concatenate(colors))
        np.save(tmp / "offsets.npy", offsets)
        meta = {
            "episode": str(episode.path),
            "instructions": episode.instructions,
            "samples": samples,
            "settings": settings,
        }
        (tmp / "samples.json").write_text(json.dumps(meta))
        try:
            os.rename(tmp, target)
        except OSError:
            if not (target / "samples.json").is_file():
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # another process wrote the same key first
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _read_episode(folder: Path) -> EpisodeSamples:
    meta = json.loads((folder / "samples.json").read_text())
    return EpisodeSamples(
        path=folder,
        points=np.load(folder / "points.npy", mmap_mode="r"),
        colors=np.load(folder / "colors.npy", mmap_mode="r"),
        offsets=np.load(folder / "offsets.npy"),
        samples=meta["samples"],
        instructions=meta["instructions"],
        source=meta["episode"],
    )


def cache_episodes(
    data: list[str | Path],
    *,
    cameras: tuple[str, ...],
    bounds: tuple[float, ...],
    frame_stride: int,
    stopping_delta: float = 0.1,
    stopped_buffer: int = 4,
    keyframes_only: bool = False,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    outliers: tuple[float, int] = (0.0, 4),
    depth_median: int = 0,
) -> list[EpisodeSamples]:
    """Cache (once) and open the samples of every episode under the ``data`` folders;
    ``outliers``: ``(voxel, min_points)`` of :func:`vihe.data.pointcloud.drop_outliers` (voxel 0: off);
    ``depth_median``: :func:`vihe.data.pointcloud.median_depth`'s window (0 or 1: off)."""
    from tqdm import tqdm

    episodes = [e for path in data for e in find_episodes(path)]
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    settings = {
        "cameras": list(cameras),
        "bounds": list(bounds),
        "frame_stride": frame_stride,
        "stopping_delta": stopping_delta,
        "stopped_buffer": stopped_buffer,
        "keyframes_only": keyframes_only,
    }
    if outliers[0] > 0:  # only then: caches made before the filter keep their keys
        settings["outliers"] = [float(outliers[0]), int(outliers[1])]
    if depth_median > 1:
        settings["depth_median"] = int(depth_median)
    out = []
    for episode in tqdm(episodes, desc="caching samples", unit="episode", disable=not progress, leave=False):
        folder = root / _cache_key(episode, settings)
        if not (folder / "samples.json").is_file():
            keyframes = episode_keyframes(episode, stopping_delta, stopped_buffer)
            specs = episode_samples(keyframes, episode.num_frames, frame_stride, keyframes_only)
            # Simulated episodes store images only at some frames: keyframe starts always, the
            # stride frames of the stride they were generated with.
            specs = [s for s in specs if episode.has_images(s.frame)]
            if not specs:
                raise EpisodeFormatError(f"{episode.path}: no keyframes found, so no training sample")
            _write_episode(episode, specs, cameras, bounds, folder, settings)
        out.append(_read_episode(folder))
    return out


def shift_time(proprio: Tensor, decisions: Tensor, max_steps: int) -> Tensor:
    """``proprio (B, P)`` with its time moved ``decisions (B,)`` decisions later (earlier where
    negative), clipped to the time's range ``[-1, 1]`` (a time already past its end, beyond
    ``max_steps`` decisions, is not pulled back); a new tensor."""
    out = proprio.clone()
    t0 = out[:, PROPRIO_TIME]
    t = t0 - 2.0 * decisions.to(out.dtype) / float(max_steps - 1)
    out[:, PROPRIO_TIME] = torch.clamp(t, min=t0.clamp(max=-1.0), max=t0.clamp(min=1.0))
    return out


class SampleDataset:
    """All samples of some cached episodes, batched into padded tensors.

    ``batch(indices, generator) -> dict`` with ``points (B, N, 3)``, ``colors (B, N, 3)``,
    ``valid (B, N)``, ``pose (B, 7)``, ``open (B,)``, ``collision (B,)``, ``proprio (B, 4)``,
    ``gripper_pose (B, 7)`` (the start frame's), ``instruction`` (list of B strings),
    ``episode``/``frame`` (lists).
    """

    def __init__(self, episodes: list[EpisodeSamples], max_points: int = 0, max_keyframe_steps: int = 25) -> None:
        self.episodes = episodes
        self.index = [(e, i) for e, ep in enumerate(episodes) for i in range(len(ep))]
        self.max_points = max_points
        self.max_keyframe_steps = max_keyframe_steps
        self._decisions: Tensor | None = None  # (len,) each sample's decision, built when a weighted draw needs it

    def __len__(self) -> int:
        return len(self.index)

    def decision(self, idx: int) -> int:
        """Sample ``idx``'s keyframe decisions before it in its episode (0: the episode's first)."""
        e, i = self.index[int(idx)]
        return int(self.episodes[e].samples[i]["step"])

    def indices_at_decision(self, decision: int) -> list[int]:
        """The indices of every episode's samples asked at its ``decision``-th keyframe decision
        (0: the first), in index order."""
        return [i for i in range(len(self)) if self.decision(i) == decision]

    def instructions(self) -> list[str]:
        return sorted({t for ep in self.episodes for t in ep.instructions})

    def draw(self, count: int, generator: torch.Generator, decision_weights: tuple[float, ...] = ()) -> Tensor:
        """``count`` sample indices ``(count,)``, drawn with replacement: uniformly, or each sample
        of decision ``k`` with weight ``decision_weights[k]`` (decisions past the list: 1). Empty
        weights (or all 1) are the uniform draw, the same indices for the same generator as ever."""
        if all(w == 1.0 for w in decision_weights):
            return torch.randint(len(self), (count,), generator=generator)
        if self._decisions is None:
            self._decisions = torch.tensor([self.decision(i) for i in range(len(self))])
        table = torch.ones(int(self._decisions.max()) + 1, dtype=torch.float64)
        k = min(len(decision_weights), len(table))
        table[:k] = torch.tensor(decision_weights[:k], dtype=torch.float64)
        return torch.multinomial(table[self._decisions], count, replacement=True, generator=generator)

    def batch(
        self,
        indices,
        generator: torch.Generator | None = None,
        random_instruction: bool = True,
        sample_seeds: list[int] | None = None,
    ) -> dict:
        """Padded tensors of samples ``indices``. Randomness (point subset, which instruction)
        comes from ``generator``, or per sample from ``sample_seeds`` (then a sample's draw does not
        depend on which process or batch position it lands in)."""
        clouds, colors, rows = [], [], []
        fixed = generator is None and sample_seeds is None
        for n, idx in enumerate(indices):
            if sample_seeds is not None:
                generator = torch.Generator().manual_seed(int(sample_seeds[n]))
            elif fixed:  # evaluation: the same subset of a sample every time
                generator = torch.Generator().manual_seed(int(idx))
            e, i = self.index[int(idx)]
            ep = self.episodes[e]
            pts, cols = ep.cloud(i)
            keep = subsample_indices(len(pts), self.max_points, generator)
            if keep is not None:
                pts, cols = pts[keep], cols[keep]
            clouds.append(torch.from_numpy(np.array(pts, dtype=np.float32)))
            colors.append(torch.from_numpy(np.array(cols)).float() / 255.0)
            k = int(torch.randint(len(ep.instructions), (1,), generator=generator)) if random_instruction else 0
            rows.append((ep.samples[i], ep.instructions[k], ep.source))
        n = max(len(c) for c in clouds)
        B = len(clouds)
        points = torch.zeros(B, n, 3)
        color = torch.zeros(B, n, 3)
        valid = torch.zeros(B, n, dtype=torch.bool)
        for b, (c, k) in enumerate(zip(clouds, colors)):
            points[b, : len(c)], color[b, : len(c)], valid[b, : len(c)] = c, k, True
        s = [r[0] for r in rows]
        return {
            "points": points,
            "colors": color,
            "valid": valid,
            "pose": torch.tensor([x["pose"] for x in s], dtype=torch.float32),
            "open": torch.tensor([x["open"] for x in s]).round().long(),
            "collision": torch.tensor([x["collision"] for x in s]).round().long(),
            "proprio": proprioception(
                torch.tensor([x["gripper_open"] for x in s]),
                torch.tensor([x["finger_joints"] for x in s]),
                torch.tensor([x["step"] for x in s]),
                self.max_keyframe_steps,
            ),
            "gripper_pose": torch.tensor([x["gripper_pose"] for x in s], dtype=torch.float32),
            "instruction": [r[1] for r in rows],
            "episode": [r[2] for r in rows],
            "frame": [x["frame"] for x in s],
            "step": torch.tensor([x["step"] for x in s]),  # (B,) keyframe decisions before the sample
        }
