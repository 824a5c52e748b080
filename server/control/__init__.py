"""The control path: one step (step.py), its supervisor, device I/O, motions and typed records."""
