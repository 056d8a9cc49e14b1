"""What the service keeps on disk: map snapshots and the tile store, in checksummed files."""
