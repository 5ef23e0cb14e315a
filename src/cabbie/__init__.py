"""cabbie: learn to route like an experienced taxi driver from GPS trajectories."""

__version__ = "0.1.0"
