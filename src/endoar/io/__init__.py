"""File formats at the edge of the library: pose files, TUM trajectories, point sets. Only cli/ and twin/ call these."""
