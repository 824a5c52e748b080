"""Last guard before actuators: clamp to geometry limits, refuse NaN (pure)."""

from __future__ import annotations

import numpy as np

from vertip.core.config import RobotGeometry
from vertip.core.errors import LimitError
from vertip.core.types import Command


def guard(geometry: RobotGeometry, cmd: Command) -> Command:
    """Return ``cmd`` clamped to theta_max, cable travel and slide travel; LimitError on NaN/inf."""
    psi = np.asarray(cmd.psi_rad, float)
    q = np.asarray(cmd.cables_mm, float)
    h = float(cmd.slide_mm)
    if not (np.all(np.isfinite(psi)) and np.all(np.isfinite(q)) and np.isfinite(h)):
        raise LimitError("non-finite command (NaN/inf) refused before the actuators")
    if q.shape != (geometry.n_cables,):
        raise LimitError(f"command has {q.shape} cable values, robot has {geometry.n_cables}")
    hits = list(cmd.clamped)
    qmax = geometry.cable_travel_mm
    if np.any(np.abs(q) > qmax):
        q = np.clip(q, -qmax, qmax)
        hits.append("cable_travel")
    if np.any(psi[0::2] > geometry.theta_max_rad):
        psi = psi.copy()
        psi[0::2] = np.minimum(psi[0::2], geometry.theta_max_rad)
        hits.append("theta_max")
    if not geometry.slide_min_mm <= h <= geometry.slide_max_mm:
        h = float(np.clip(h, geometry.slide_min_mm, geometry.slide_max_mm))
        hits.append("slide_travel")
    return Command(psi_rad=psi, cables_mm=q, slide_mm=h, pump_on=bool(cmd.pump_on), clamped=tuple(dict.fromkeys(hits)))
