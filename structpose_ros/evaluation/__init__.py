"""Evaluation: pose and depth metrics, failure awareness, plots, the evaluate CLI."""
