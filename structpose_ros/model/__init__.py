"""The structpose network and the differentiable weighted Kabsch alignment."""
