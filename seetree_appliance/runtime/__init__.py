"""The appliance process: assembly, the filter owner loop, outputs, watchdog, recording, checkpoints.

The only package that wires sensors, perception and the filter together (docs/architecture.md).
"""
