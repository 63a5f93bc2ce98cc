"""Closed-loop simulation (ManiSkill3): software Vulkan setup, tasks, demonstrations, executor."""
