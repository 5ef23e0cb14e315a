"""MaxEnt inverse reinforcement learning (Ziebart et al. 2008, the PROCAB taxi-route model): a
learned-cost route baseline on the same grid and information as a VIN router.

``values`` soft (MaxEnt) and hard value iteration towards a destination; ``model`` the learned
move costs, settings and safe weight files; ``train`` the training stage (``cabbie maxent``),
its fingerprint and the trained models of a run. The router (Dijkstra on the learned costs)
lives in ``routing.routers``.
"""
