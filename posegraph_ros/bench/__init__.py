"""Benchmarks: the solver, the node, online, replay, robust kernels, the soak run."""
