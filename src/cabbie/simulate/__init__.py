"""Data generators: the built-in city (truth, drivers, GPS, scenario report) and a fleet sample."""
