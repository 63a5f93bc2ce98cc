"""Poses, rotations, rotation classes and camera models."""
