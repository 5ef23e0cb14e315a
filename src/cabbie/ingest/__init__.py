"""Raw GPS fixes -> a run: readers, cleaning with accounting, trips, grid matching, maps, demos."""
