"""The digital twin: simulated robot, cameras, sample, laser tracker and instrument."""
