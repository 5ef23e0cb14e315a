"""Data generators: a fleet sample now; the built-in city later."""
