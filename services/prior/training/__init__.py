"""Training the prior: the loop, its data, training jobs and their worker."""
