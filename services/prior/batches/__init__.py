"""Reference batches: rounds, batch jobs and their worker."""
