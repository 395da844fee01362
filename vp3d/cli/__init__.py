"""The command line: the composition root, the one place that may wire the simulator, the
environments and the baselines to the pipeline (imported lazily inside each command)."""
