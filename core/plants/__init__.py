"""Simulated plants behind the ``Plant`` protocol and the scenario registry (see registry.py)."""
