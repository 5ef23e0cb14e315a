"""Routing on the grid: road graphs, (time-dependent) shortest paths and the Router interface."""
