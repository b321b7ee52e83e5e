"""Where to listen and how to get there: registration, coronal projection, prior map, SPAR-GP BO, motion."""
