"""Devices: one Source protocol; simulators and real adapters side by side."""
