"""Streams (layer 2): the value types that flow between devices, algorithms and the pipeline."""
