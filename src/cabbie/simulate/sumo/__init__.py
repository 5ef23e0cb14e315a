"""SUMO as a second source of data and truth (``cabbie simulate sumo``).

``tools`` finds SUMO's programs (and says clearly when the ``sumo`` extra is missing); the other
modules import libsumo at the top and are imported only once :func:`tools.require_sumo` passed:
``config`` (the scenario's settings), ``network`` (the road network and its geometry on the
grid), ``demand`` (background traffic: time-varying OD, its equilibrium, the daily replay,
incidents), ``fleet`` (the taxis: fares, what they know, their GPS), ``day`` (one simulated day
through libsumo), ``truth`` (edge travel times -> the grid's true maps) and ``scenario`` (all
of it into a run directory, then the normal ingest).
"""
