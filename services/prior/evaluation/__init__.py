"""Evaluation: metrics and reports, the embedding evaluator, the calibration baseline, benchmarks."""
