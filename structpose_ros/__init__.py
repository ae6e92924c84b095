"""structpose_ros: direct camera relocalisation from one RGB image (Blanton et al.)."""

__version__ = "0.1.0"
