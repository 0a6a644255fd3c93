"""Training: configuration, the trainer, run folders and checkpoints, the stylization report."""
