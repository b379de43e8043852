"""Sampling: the pipeline, guidance presets, F_post, the server's batched sampling."""
