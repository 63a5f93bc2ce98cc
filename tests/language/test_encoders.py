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
