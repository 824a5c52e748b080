"""Which identified dynamics the default control law uses (``vertip calibrate dynamics`` files).

The default law carries no plant constants: what it compensates (lag, play, slack, coupling, the
model's lengths and radius) comes from identification. On the rig that is the file the operator
made with ``vertip calibrate dynamics --hardware``; on the simulator, without a file, the file that
the same identification code produced for the chosen scenario and that ships with the package
(``drivers/sim/calibrations/dynamics-<scenario>.json``); else the law runs uncalibrated, said so.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

SIM_CALIBRATIONS = Path(__file__).resolve().parent.parent / "drivers" / "sim" / "calibrations"


@dataclass(frozen=True)
class DynamicsChoice:
    """The identified dynamics the default law runs with (None: uncalibrated) and where they came from."""

    calibration: Any  # DynamicsCalibration | None
    source: str  # the file, or why there is none

    def info(self) -> dict[str, Any]:
        """For status: the source, and the identified calibration as a dict (None when uncalibrated)."""
        return {"source": self.source, "identified": None if self.calibration is None else self.calibration.to_dict()}


def shipped_sim_file(scenario: str) -> Path:
    """Path of the shipped simulator dynamics calibration for ``scenario`` (may not exist)."""
    return SIM_CALIBRATIONS / f"dynamics-{scenario.replace(':', '-')}.json"


def resolve_dynamics(path: str | None, *, hardware: bool, scenario: str) -> DynamicsChoice:
    """The dynamics to use: ``path`` if given, else the simulator's shipped file for ``scenario``, else uncalibrated.
    Raises InvalidInputError for an unreadable file."""
    from vertip.server.commands.calibrate_dynamics import load_dynamics_file

    if path:
        return DynamicsChoice(load_dynamics_file(path), str(path))
    if not hardware:
        f = shipped_sim_file(scenario)
        if f.exists():
            return DynamicsChoice(
                load_dynamics_file(str(f)),
                f"simulator: {f.name} (vertip calibrate dynamics --from-sim --scenario {scenario})",
            )
    return DynamicsChoice(None, "uncalibrated: run `vertip calibrate dynamics` and pass --dynamics-calibration")
