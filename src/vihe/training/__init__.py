"""Training: one loop for a single process or DDP (torchrun), optimisers, checkpoints."""
