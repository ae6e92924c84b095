"""Offline judgement of a model: metrics, estimators, evaluate, replay, calibration and fits.

Builds on training, pipeline and the layers below them (model, bag, datasets, msgs, core);
never baselines, bench, node or tools; no rclpy.
"""
