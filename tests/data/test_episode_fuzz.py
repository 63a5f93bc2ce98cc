"""Property tests of the native episode reader: a mutated episode.json (values of another type,
dropped or added keys, truncation, random bytes, deep nesting) reads as a valid episode or is
refused with an EpisodeFormatError naming the file, through the reader and through ``vihe inspect``;
never another exception. ``python -m benchmarks.fuzz_episodes --examples 100000`` is the long run."""

from __future__ import annotations

import contextlib
import io
import json

from hypothesis import HealthCheck, given, settings

from vihe.cli import main
from vihe.data.native import EPISODE_FILE
from vihe.testing.episodes import mutated_episode, verdict, write_tiny_episode


def test_mutated_episode_files_are_read_or_refused_by_key(tmp_path_factory):
    episode = write_tiny_episode(tmp_path_factory.mktemp("fuzz") / "episode0")
    base = json.loads((episode / EPISODE_FILE).read_text())
    seen: dict[str, int] = {}

    @settings(max_examples=300, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(data=mutated_episode(base))
    def check(data: bytes) -> None:
        (episode / EPISODE_FILE).write_bytes(data)
        result = verdict(episode)  # raises on anything but a valid episode or an EpisodeFormatError
        seen[result] = seen.get(result, 0) + 1
        err = io.StringIO()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            code = main(["inspect", str(episode), "--json"])
        # inspect reads no images, so it may accept what reading the images refuses; never the reverse
        assert code == 0 if result == "valid" else code in (0, 2)
        assert "Traceback" not in err.getvalue() and len(err.getvalue()) < 600

    check()
    # The mutations reach the reader's every layer: valid files, the decoder, the schema, the semantic checks.
    assert seen.get("valid", 0) > 0 and seen.get("not valid JSON", 0) > 0
    assert any(k.startswith("frames.") for k in seen) and any(k.startswith("camera_params") for k in seen)


def test_the_schema_fast_path_accepts_and_refuses_exactly_what_the_whole_file_does(tmp_path_factory):
    """The schema is checked on a cut-down view of the file (one frame of each per-frame list, each
    distinct camera entry once): on mutated files it must agree with checking the whole file."""
    from vihe.data.episode_schema import _schema_view, _validator

    episode = write_tiny_episode(tmp_path_factory.mktemp("view") / "episode0", frames=5)
    base = json.loads((episode / EPISODE_FILE).read_text())

    @settings(max_examples=300, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(data=mutated_episode(base))
    def check(data: bytes) -> None:
        try:
            meta = json.loads(data)
        except (ValueError, RecursionError):
            return
        if isinstance(meta, dict):
            whole = [list(e.absolute_path) for e in _validator().iter_errors(meta)]
            cut = [list(e.absolute_path) for e in _validator().iter_errors(_schema_view(meta))]
            assert bool(whole) == bool(cut) and all(path in whole for path in cut)

    check()
