"""The prior's network, diffusion schedule, checkpoints and text encoders."""
