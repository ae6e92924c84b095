"""Datasets: the 7-Scenes reader, depth registration, synthetic scenes, image and bag I/O."""
