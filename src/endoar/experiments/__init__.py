"""Experiments (layer 8): the thesis's protocols wired from the twin, the algorithms and their scores."""
