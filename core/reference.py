"""Reference-marker correction: the camera calibration's bias, measured on a fixed bead, taken off every marker.

The tracker maps markers into the RCM frame with the calibrated camera pose H' = [dR R, t + dt], not
the true H = [R, t]; a marker at p is reported at p + e(p), e(p) = (dR - I)(p - t) + dt. That bias
is constant while the camera stands still, so the closed loop drives the *camera's* tip onto the
reference and the true tip sits e(p) off (sim `paper`: 0.3 mm / 0.04 deg gives ~0.34 mm), where no
loop on the camera's view can see it. The layout's reference bead (core/markers.py) sits rigidly
on the mount at a known p_ref; its measured-minus-known offset is e(p_ref), which, low-passed, is
subtracted from every marker of every frame before the estimator.

Translation only: one bead gives no rotation. What stays on a marker at p is
e(p) - e(p_ref) = (dR - I)(p - p_ref), at most |dθ| |p - p_ref|: with the default reference
~105 mm from the tip, 0.04 deg leaves <= 0.07 mm (`paper`, `cosserat`, `random:*`) and 0.12 deg
(`harsh`) <= 0.22 mm, against 0.34 mm and ~1 mm uncorrected.

The correction never jumps: a running mean over the first frames, then a first-order low-pass
(``tau_s``), and the applied offset follows that estimate at no more than ``max_rate_mm_s``. A frame
without the reference holds the last correction; an offset beyond ``max_offset_mm`` (a moved bead or
a wrong calibration, not a bias to correct) is refused and reported, as are single-frame outliers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import InvalidInputError
from .markers import REFERENCE
from .types import Frame, Measurement
from .validation import check

NO_REFERENCE = "no reference marker"


@dataclass(frozen=True)
class ReferenceConfig:
    """How the reference offset is filtered (s, mm, mm/s) and when a frame's offset is refused (mm)."""

    tau_s: float = 2.0  # low-pass of the offset: the bias is constant, the bead's noise is not
    warmup_frames: int = 10  # a running mean until then (the first frame alone is noisy)
    max_rate_mm_s: float = 0.5  # the applied correction moves no faster: never a jump, first sight included
    max_offset_mm: float = 5.0  # beyond: the bead moved or the calibration is wrong; refused, reported
    gate_mm: float = 1.5  # once warmed up, a frame this far from the estimate is an outlier
    relock_frames: int = 40  # this many outliers in a row: the offset really changed; start again (no jump)

    def __post_init__(self) -> None:
        for name in ("tau_s", "max_rate_mm_s", "max_offset_mm", "gate_mm"):
            check(f"reference.{name}", getattr(self, name), gt=0.0)
        check("reference.warmup_frames", self.warmup_frames, ge=1, integer=True)
        check("reference.relock_frames", self.relock_frames, ge=1, integer=True)


@dataclass(frozen=True)
class ReferenceStatus:
    """What the correction is doing (an immutable snapshot; any thread may read the newest)."""

    state: str  # NO_REFERENCE | "waiting" (not seen yet) | "tracking" | "held" (unseen this frame) | "refused"
    offset_mm: tuple[float, float, float]  # subtracted from every marker (RCM frame)
    last_seen_t_s: float | None  # capture time of the last frame that measured the bead (s)
    frames: int  # frames whose offset was used
    outliers: int  # frames refused: beyond max_offset_mm or the gate
    relocks: int

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form for the status."""
        return {
            "state": self.state,
            "offset_mm": [round(v, 4) for v in self.offset_mm],
            "last_seen_t_s": self.last_seen_t_s,
            "frames": self.frames,
            "outliers": self.outliers,
            "relocks": self.relocks,
        }


ABSENT = ReferenceStatus(NO_REFERENCE, (0.0, 0.0, 0.0), None, 0, 0, 0)


class ReferenceCorrection:
    """``apply(meas) -> meas`` with every point moved by minus the reference's filtered offset (RCM frame, mm).

    ``reference_mm``: where the bead truly is (the layout's ``reference.position_mm``)."""

    def __init__(self, reference_mm: Any, config: ReferenceConfig | None = None):
        ref = np.asarray(reference_mm, float)
        if ref.shape != (3,) or not np.all(np.isfinite(ref)):
            raise InvalidInputError(f"reference_mm must be three finite coordinates (mm), got {reference_mm!r}")
        self.reference_mm = ref
        self.config = config or ReferenceConfig()
        self.enabled = True  # off: measurements pass unchanged (what a rig without the bead gets)
        self._estimate: np.ndarray | None = None  # filtered measured-minus-known offset (mm)
        self._applied = np.zeros(3)  # what is subtracted; follows the estimate, rate-limited
        self._n = 0
        self._t: float | None = None  # last frame folded into the estimate (s)
        self._follow_t: float | None = None  # last frame the applied offset moved at (s)
        self._run = 0  # consecutive outliers
        self.status = ReferenceStatus("waiting", (0.0, 0.0, 0.0), None, 0, 0, 0)

    @property
    def offset_mm(self) -> np.ndarray:
        """The correction in use (mm, subtracted from every marker)."""
        return self._applied.copy()

    def _observe(self, z: np.ndarray | None, t: float) -> str:
        """Fold one frame's offset (None: the bead unseen) into the estimate; returns the frame's state."""
        c, st = self.config, self.status
        if z is None:
            return "waiting" if self._estimate is None else "held"
        if not (np.all(np.isfinite(z)) and float(np.linalg.norm(z)) <= c.max_offset_mm):
            self.status = _with(st, outliers=st.outliers + 1)
            return "refused"
        est = self._estimate
        dt = 0.0 if self._t is None else min(max(t - self._t, 0.0), 0.1)  # after a gap: one frame's weight
        if est is not None and self._n >= c.warmup_frames and float(np.linalg.norm(z - est)) > c.gate_mm:
            self._run += 1
            if self._run < c.relock_frames:
                self.status = _with(st, outliers=st.outliers + 1)
                return "held"
            self._n, self._run = 0, 0  # the offset really changed: a new running mean (applied still ramps)
            self.status = st = _with(st, relocks=st.relocks + 1)
        self._run = 0
        self._n += 1
        if est is None or self._n == 1:
            self._estimate = z.copy()
        else:
            a = max(1.0 / self._n, 1.0 - math.exp(-dt / c.tau_s))
            self._estimate = est + a * (z - est)
        self._t = t
        self.status = _with(st, frames=st.frames + 1, last_seen_t_s=t)
        return "tracking"

    def _follow(self, t: float) -> None:
        """Move the applied offset toward the estimate by at most max_rate_mm_s since the last frame."""
        if self._estimate is None:
            return
        last, self._follow_t = self._follow_t, t
        dt = 0.05 if last is None else min(max(t - last, 0.0), 0.2)
        step = self._estimate - self._applied
        n = float(np.linalg.norm(step))
        lim = self.config.max_rate_mm_s * dt
        self._applied = self._applied + (step if n <= lim else step * (lim / n))

    def apply(self, meas: Measurement) -> Measurement:
        """The measurement with every point corrected (the reference itself included, at ~its known place)."""
        if not self.enabled:
            return meas
        t = float(meas.t_s)
        if math.isfinite(t):  # a frame without a usable time corrects, but does not filter
            p = meas.points_mm.get(REFERENCE)
            state = self._observe(None if p is None else np.asarray(p, float) - self.reference_mm, t)
            self._follow(t)
        else:
            state = "held" if self._estimate is not None else "waiting"
        a = self._applied
        self.status = _with(self.status, state=state, offset_mm=(float(a[0]), float(a[1]), float(a[2])))
        if not meas.points_mm or not np.any(a):
            return meas
        pts = {k: np.asarray(v, float) - a for k, v in meas.points_mm.items()}
        return Measurement(t_s=meas.t_s, points_mm=pts, pixel_uv=meas.pixel_uv)


def _with(s: ReferenceStatus, **kw: Any) -> ReferenceStatus:
    from dataclasses import replace

    return replace(s, **kw)


def reference_status(tracker: Any) -> dict[str, Any]:
    """The status of ``tracker``'s reference correction (plain JSON); "no reference marker" for any other tracker."""
    st = getattr(tracker, "status", None)
    return (st if isinstance(st, ReferenceStatus) else ABSENT).to_dict()


class ReferencedTracker:
    """tracker -> reference correction: what the estimator is fed (``track(frame) -> Measurement``).

    Without a correction (a rig with no reference marker) it is the tracker, and says so in ``status``."""

    def __init__(self, tracker: Any, correction: ReferenceCorrection | None):
        self.tracker = tracker
        self.correction = correction

    def track(self, frame: Frame) -> Measurement:
        """Track one frame, then take the reference's offset off every marker."""
        meas = self.tracker.track(frame)
        return meas if self.correction is None else self.correction.apply(meas)

    def reset(self) -> None:
        """Forget the tracker's ROIs; the correction stays (the mount did not move)."""
        reset = getattr(self.tracker, "reset", None)
        if reset is not None:
            reset()

    @property
    def status(self) -> ReferenceStatus:
        """The correction's newest snapshot, or ``ABSENT`` (state "no reference marker")."""
        return ABSENT if self.correction is None else self.correction.status
