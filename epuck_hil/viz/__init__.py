"""Pictures of a run: the Foxglove scene (recorded and live), the live viewer, and the plots of a
log or a learning run."""
