"""Training: the paper's geometry and pose stages, their data, targets, losses and CLI."""
