"""Replay, reports, plots, metrics, bags and the command-line tools without DDS."""
