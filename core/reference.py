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
~105 mm from the tip, 0.04 deg leaves 0.04-0.10 mm over the workspace (`paper`, `cosserat`, `random:*`; the markers are
75-157 mm from the bead) and 0.12 deg (`harsh`) 0.11-0.31 mm, against 0.32-0.36 mm and 0.86-0.99 mm
uncorrected (seed 0). Rotation would need three beads (or one with an orientation).

The correction never jumps: a running mean over the first frames, then a first-order low-pass
(``tau_s``), and the applied offset follows that estimate at no more than ``max_rate_mm_s``. A frame
without the reference holds the last correction; an offset beyond ``max_offset_mm`` (a moved bead or
a wrong calibration, not a bias to correct) is refused and reported, as are single-frame outliers.

The bead does not move, so :class:`ReferencedTracker` looks at it with a tracker of its own every
``look_every_s`` (5 Hz) in a tight region of its own, rather than every frame in the robot's: the
robot's tracker is what it was, and the stage costs ~0.1 ms a frame on average (a look ~0.2 ms, the
correction ~0.03 ms) where tracking the bead with the robot's markers cost ~0.25 ms on every frame.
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
    """Folds the bead's measured position into the offset (:meth:`apply`) and moves every point by minus the
    offset in use (:meth:`apply`, :meth:`correct`), RCM frame, mm.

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
        self._n = 0  # offsets in the running mean / filter since the last (re)lock
        self._t: float | None = None  # last frame folded into the estimate (s)
        self._follow_t: float | None = None  # last frame the applied offset moved at (s)
        self._run = 0  # consecutive outliers
        self._state = "waiting"
        self._seen_t: float | None = None  # last frame that measured the bead (s)
        self._frames = self._outliers = self._relocks = 0
        self.status = ReferenceStatus("waiting", (0.0, 0.0, 0.0), None, 0, 0, 0)

    @property
    def offset_mm(self) -> np.ndarray:
        """The correction in use (mm, subtracted from every marker)."""
        return self._applied.copy()

    def _observe(self, z: np.ndarray | None, t: float) -> str:
        """Fold one look's offset (None: the bead unseen) into the estimate; returns the state it leaves."""
        c, est = self.config, self._estimate
        if z is None:
            return "waiting" if est is None else "held"
        zz = float(z @ z)
        if not (zz <= c.max_offset_mm * c.max_offset_mm):  # NaN too
            self._outliers += 1
            return "refused"
        dt = 0.0 if self._t is None else min(max(t - self._t, 0.0), 0.25)  # after a gap: one look's weight
        if est is not None and self._n >= c.warmup_frames:
            d = z - est
            if float(d @ d) > c.gate_mm * c.gate_mm:
                self._run += 1
                if self._run < c.relock_frames:
                    self._outliers += 1
                    return "held"
                self._n = 0  # the offset really changed: a new running mean (the applied one still ramps)
                self._relocks += 1
        self._run = 0
        self._n += 1
        if est is None or self._n == 1:
            self._estimate = z.copy()
        else:
            a = max(1.0 / self._n, 1.0 - math.exp(-dt / c.tau_s))
            self._estimate = est + a * (z - est)
        self._t = self._seen_t = t
        self._frames += 1
        return "tracking"

    def _follow(self, t: float) -> bool:
        """Move the applied offset toward the estimate by at most max_rate_mm_s since the last frame (moved?)."""
        last, self._follow_t = self._follow_t, t
        if self._estimate is None:
            return False
        step = self._estimate - self._applied
        n2 = float(step @ step)
        if n2 == 0.0:  # the usual frame between looks: there already
            return False
        dt = 0.05 if last is None else min(max(t - last, 0.0), 0.2)
        lim = self.config.max_rate_mm_s * dt
        self._applied = self._applied + (step if n2 <= lim * lim else step * (lim / math.sqrt(n2)))
        return True

    def _out(self, meas: Measurement, changed: bool = True) -> Measurement:
        a = self._applied
        if changed:  # a new snapshot only when something changed (the frames between looks are cheap)
            st = (self._state, (float(a[0]), float(a[1]), float(a[2])), self._seen_t)
            self.status = ReferenceStatus(*st, self._frames, self._outliers, self._relocks)
        if not meas.points_mm or self._estimate is None:
            return meas
        return Measurement(
            t_s=meas.t_s, points_mm={k: v - a for k, v in meas.points_mm.items()}, pixel_uv=meas.pixel_uv
        )

    def apply(self, meas: Measurement) -> Measurement:
        """A frame in which the bead was looked for: its ``REFERENCE`` point (absent: unseen) updates the offset,
        then every point is corrected (the bead itself included, to ~its known place)."""
        if not self.enabled:
            return meas
        t = float(meas.t_s)
        if math.isfinite(t):  # a frame without a usable time corrects, but does not filter
            p = meas.points_mm.get(REFERENCE)
            self._state = self._observe(None if p is None else np.asarray(p, float) - self.reference_mm, t)
            self._follow(t)
        return self._out(meas)

    def correct(self, meas: Measurement) -> Measurement:
        """A frame in which the bead was not looked for: every point corrected with the offset in use."""
        if not self.enabled:
            return meas
        t = float(meas.t_s)
        return self._out(meas, math.isfinite(t) and self._follow(t))


def reference_status(tracker: Any) -> dict[str, Any]:
    """The status of ``tracker``'s reference correction (plain JSON); "no reference marker" for any other tracker."""
    st = getattr(tracker, "status", None)
    return (st if isinstance(st, ReferenceStatus) else ABSENT).to_dict()


class ReferencedTracker:
    """The robot's tracker, then the reference correction: what the estimator is fed (``track(frame)``).

    ``reference_tracker`` (a tracker of the bead alone) looks at the bead every ``look_every_s`` of frame
    time; without a correction (a rig with no reference marker) this is the robot's tracker, and ``status``
    says "no reference marker"."""

    def __init__(
        self,
        tracker: Any,
        correction: ReferenceCorrection | None = None,
        reference_tracker: Any = None,
        *,
        look_every_s: float = 0.2,
    ):
        if (correction is None) != (reference_tracker is None):
            raise InvalidInputError("a reference correction needs a reference tracker, and only then")
        self.tracker = tracker
        self.correction = correction
        self.reference_tracker = reference_tracker
        self.look_every_s = check("reference.look_every_s", look_every_s, ge=0.0)
        self.looks = 0
        self._look_t: float | None = None

    def track(self, frame: Frame) -> Measurement:
        """Track one frame, then take the reference's offset off every marker."""
        return self.refer(frame, self.tracker.track(frame))

    def refer(self, frame: Frame, meas: Measurement) -> Measurement:
        """The reference stage on one frame's measurement: look at the bead when due, correct every point."""
        corr = self.correction
        if corr is None:
            return meas
        t = float(frame.t_s)
        # due (1 ms slack: 4 frames of 50 ms are 0.2 s); a NaN time or one that ran back looks too
        due = self._look_t is None or not (0.0 <= t - self._look_t < self.look_every_s - 1e-3)
        if not due:
            return corr.correct(meas)
        self._look_t, self.looks = t, self.looks + 1
        bead = self.reference_tracker.track(frame).points_mm.get(REFERENCE)
        pts = dict(meas.points_mm)
        pts.pop(REFERENCE, None)
        if bead is not None:
            pts[REFERENCE] = bead
        return corr.apply(Measurement(t_s=meas.t_s, points_mm=pts, pixel_uv=meas.pixel_uv))

    def reset(self) -> None:
        """Forget the trackers' regions of interest; the correction stays (the mount did not move)."""
        for tr in (self.tracker, self.reference_tracker):
            reset = getattr(tr, "reset", None)
            if reset is not None:
                reset()

    @property
    def status(self) -> ReferenceStatus:
        """The correction's newest snapshot, or ``ABSENT`` (state "no reference marker")."""
        return ABSENT if self.correction is None else self.correction.status
