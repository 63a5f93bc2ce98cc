"""Language encoders: the offline MiniLM against sentence-transformers, the CLIP loader's errors,
and the per-instruction cache."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from vihe.errors import ConfigError, VIHEError
from vihe.language.encoders import CLIPTextEncoder, EmbeddingCache, MiniLMEncoder, build_encoder, minilm_model_dir

TEXTS = ["open the top drawer", "grip the bottom handle and pull the bottom drawer open"]


def test_minilm_token_features_match_sentence_transformers():
    from sentence_transformers import SentenceTransformer

    ours = MiniLMEncoder(max_tokens=16).encode(TEXTS)
    assert ours.shape == (2, 16, 384) and ours.dtype == torch.float32
    reference = SentenceTransformer(str(minilm_model_dir()), device="cpu", local_files_only=True)
    tokens = reference.encode(TEXTS, output_value="token_embeddings", convert_to_numpy=False)
    for i, ref in enumerate(tokens):
        n = min(len(ref), 16)
        torch.testing.assert_close(ours[i, :n], ref[:n].float(), atol=1e-4, rtol=1e-4)


def test_embedding_cache_runs_the_encoder_once_per_instruction():
    built = []

    def factory():
        built.append(1)
        return build_encoder("minilm", 8)

    cache = EmbeddingCache(factory, 384, 8)
    a = cache.get([TEXTS[0], TEXTS[1], TEXTS[0]])
    b = cache.get([TEXTS[1]])
    assert a.shape == (3, 8, 384) and len(built) == 1 and cache.encoder_calls == 1 and len(cache) == 2
    torch.testing.assert_close(a[1], b[0])
    torch.testing.assert_close(a[0], a[2])
    assert not torch.allclose(a[0], a[1])


def test_clip_encoder_needs_a_real_file(tmp_path):
    with pytest.raises(ConfigError, match="needs an RN50 checkpoint"):
        CLIPTextEncoder(None)
    with pytest.raises(ConfigError, match="file not found"):
        CLIPTextEncoder(tmp_path / "RN50.pt")
    bogus = tmp_path / "bogus.pt"
    bogus.write_bytes(b"not a checkpoint")
    expected = "not a loadable RN50" if importlib.util.find_spec("open_clip") else r"pip install 'vihe\[clip\]'"
    with pytest.raises(VIHEError, match=expected):
        CLIPTextEncoder(bogus)
    with pytest.raises(ConfigError, match="encoder"):
        build_encoder("bert", 8)


def test_loading_minilm_prints_nothing_and_leaves_the_progress_bar_setting_as_it_was(capfd):
    from transformers.utils import logging as hf_logging

    for enabled in (True, False):
        (hf_logging.enable_progress_bar if enabled else hf_logging.disable_progress_bar)()
        MiniLMEncoder(max_tokens=8)
        out, err = capfd.readouterr()
        assert out == "" and err == ""  # no "Loading weights" bar
        assert hf_logging.is_progress_bar_enabled() is enabled
    hf_logging.enable_progress_bar()


def test_embedding_cache_is_bounded_by_count_and_bytes_least_recently_used_first():
    """It kept every instruction forever: a server shown ever new ones grew without bound."""
    encoder = build_encoder("minilm", 8)
    size = 8 * 384 * 4  # one embedding's bytes
    by_count = EmbeddingCache(lambda: encoder, 384, 8, max_entries=4)
    texts = [f"move the block {i} times" for i in range(12)]
    for i in range(0, 12, 3):
        assert by_count.get(texts[i : i + 3]).shape == (3, 8, 384)  # a batch is answered in full
        by_count.get([texts[0]])  # kept in use: never the one dropped
        assert len(by_count) <= 4
    calls = by_count.encoder_calls
    by_count.get([texts[0], texts[11]])
    assert by_count.encoder_calls == calls  # the most recently used were kept
    by_count.get([texts[1]])
    assert by_count.encoder_calls == calls + 1  # an old one was dropped, and is encoded again
    by_bytes = EmbeddingCache(lambda: encoder, 384, 8, max_bytes=2 * size + 200)
    by_bytes.get(texts)
    assert len(by_bytes) == 2 and by_bytes.nbytes <= 2 * size + 200
    with pytest.raises(ConfigError, match="max_entries"):
        EmbeddingCache(lambda: encoder, 384, 8, max_entries=0)
