"""The one filter registry of generated trajectories, and the inverse-dynamics check."""
