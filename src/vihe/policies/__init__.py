"""Policies: one folder per policy (configuration, modeling, heads, policy)."""
