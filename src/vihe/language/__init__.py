"""Instruction encoders (MiniLM offline default, CLIP RN50 from a file) and their embedding cache."""

from vihe.language.encoders import CLIPTextEncoder, EmbeddingCache, MiniLMEncoder, TextEncoder, build_encoder

__all__ = ["CLIPTextEncoder", "EmbeddingCache", "MiniLMEncoder", "TextEncoder", "build_encoder"]
