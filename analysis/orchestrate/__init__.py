"""Orchestrators: the research loop and the demo, the one place that imports all four packages."""
