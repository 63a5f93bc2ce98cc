"""Evaluation: offline (against recorded keyframes) here; closed-loop in ``vihe.sim``."""
