"""Routing on the grid: graphs and shortest paths; later the Router interface and the VINs."""
