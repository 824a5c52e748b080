"""Continuous suction (issue 14): re-plan on the measured blood and go on until the field is clear.

A session is one asyncio task in the API process (never the control thread), started by
POST /api/suction/start with ``continuous: true`` on a plan made on a captured endoscope frame.
When its watched run completes (``done``: stop_when_cleared reached or the path travelled) and
a fresh live measurement (the EndoscopeHub's BloodMonitor, through ``replan_cue``) still shows
blood worth a plan (blood left, or blood outside the plan), it captures a frame, plans from the
cue's seed on the planner executor with the first start's flow, depth, speed and
stop_when_cleared, and starts the next run for the same lease holder and origin. Each re-plan is
a ``replan`` event in the recording of the run it starts (the spec's ``start_events``, emitted by
the loop as that run opens its recording); one that fails is a ``replan`` warning in the
console's event log (no run is recording then) and ends the session.

It ends for good, never to restart, on: the field measured clear; any operator state or motion
request (abort, pause, home, jog, another run: ``end_continuous`` from the API); a run that did
not complete (aborted, paused by the operator or the dead-man, fault); the lease holder changing
or falling silent; a failed capture, plan or start; ``max_replans`` re-plans. ``_why_stop`` is
checked after every await and right before the start is submitted (no await in between). The task
runs in the start request's context, so its runs carry that request's arrival number: the loop
itself refuses one that an applied abort arrived after (server/control/arrival.py).
"""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Any

from vertip.server.loop import lease_holder_id
from vertip.server.states import Request as Req

FRESH_MEASUREMENTS = 2  # measurements after the run's end before judging the field (the first may be older)
MEASURE_TIMEOUT_S = 15.0


class ContinuousSession:
    """One continuous-suction session: the run it watches, the re-plans it made, why it ended."""

    def __init__(self, c: Any, *, client_id: str, body: Any, plan_d: dict[str, Any], run_id: str, poll_s: float = 0.1):
        self.c, self.client_id, self.body, self.poll_s = c, client_id, body, float(poll_s)
        self.base_request = plan_d["_request"]  # the first plan's request: grid, method, flow, depth, speed
        self.max_replans = int(body.max_replans)
        self.run_id = run_id
        self.runs = [run_id]
        self.replans = 0
        self.phase = "watching"  # watching | measuring | capturing | planning | starting | ended
        self.ended: str | None = None
        self.task: asyncio.Task | None = None

    def start(self) -> None:
        """Watch the first run (a task on the running event loop, in the caller's context)."""
        self.task = asyncio.get_running_loop().create_task(self._main())

    def status(self) -> dict[str, Any]:
        """What the console shows: active, re-plans made and the bound, phase, watched run, runs, why it ended."""
        return {
            "active": self.ended is None,
            "replans": self.replans,
            "max_replans": self.max_replans,
            "phase": self.phase,
            "run_id": self.run_id,
            "runs": list(self.runs),
            "ended": self.ended,
        }

    def end(self, why: str, level: str = "info") -> None:
        """End the session (idempotent): nothing it would start afterwards is started."""
        if self.ended is not None:
            return
        self.ended, self.phase = why, "ended"
        self._log(level, "continuous", f"continuous suction ended after {self.replans} re-plan(s): {why}")
        if self.task is not None and self.task is not asyncio.current_task():
            self.task.cancel()

    # ---- guards ----------------------------------------------------------------------------
    def _why_stop(self) -> str | None:
        """Why the next run must not start now (None: it may)."""
        if self.ended is not None:
            return self.ended
        c = self.c
        holder = lease_holder_id(c.lease)
        if holder != self.client_id:
            return "the lease lapsed" if holder is None else f"control passed to {holder}"
        bound = c.config.deadman_s if c.config.deadman_s is not None else c.lease.lease_s
        silent = float(c.lease.silent_s(self.client_id))
        if silent > bound:
            return f"operator silent for {silent:.1f} s (> {bound} s): heartbeat lost"
        state = c.loop.state.value
        if state != "READY":
            return f"the console is {state}"
        return None

    def _log(self, level: str, kind: str, message: str) -> None:
        snap = getattr(self.c.loop, "snapshot", None) or {}
        self.c.loop.events.append({"t_s": snap.get("t_s", 0.0), "level": level, "kind": kind, "message": message})

    # ---- the session -----------------------------------------------------------------------
    async def _main(self) -> None:
        try:
            while self.ended is None:
                if not await self._chain_once():
                    return
        except asyncio.CancelledError:
            self.end("cancelled")
            raise
        except Exception as exc:  # a bug or a device error: end, never retry on our own
            self.end(f"{type(exc).__name__}: {exc}", "warning")

    async def _checked(self, aw: Any) -> Any:
        """Await ``aw``; raise _Stop if the session must not go on afterwards."""
        out = await aw
        why = self._why_stop()
        if why is not None:
            raise _Stop(why)
        return out

    async def _chain_once(self) -> bool:
        """Wait for the watched run's end; re-plan and start the next run. False: the session ended."""
        from vertip.core.suction.cue import replan_cue
        from vertip.server.api import suction as api
        from vertip.server.api.suction_field import tissue_map_of
        from vertip.server.endoscope_stream import hub_of
        from vertip.server.suction_adapter import make_suction_spec

        c, rid = self.c, self.run_id
        self.phase = "watching"
        info = await self._run_end(rid)
        if info is None or info.get("state") != "done":
            self.end(f"run {rid} {'is gone' if info is None else info.get('state')}", "warning")
            return False
        try:
            self.phase = "measuring"
            hub = hub_of(c)
            m = await self._checked(self._fresh_measurement(hub))
            mon = hub.monitor
            cue = None if m is None else replan_cue(m, run_ended=True, frame_size=mon.frame_size, scale=mon.scale)
            if cue is None:
                self.end("the field is measured clear" if m is not None else "no blood measurement after the run")
                return False
            if self.replans >= self.max_replans:
                self.end(f"the bound of {self.max_replans} re-plan(s) is reached (blood left: {cue['reason']})")
                return False
            self.phase = "capturing"
            aloop = asyncio.get_running_loop()
            rgb, calib = await self._checked(aloop.run_in_executor(c.executor, c.loop.capture_endoscope))
            s = api.store(c)
            iid = s.add_image(rgb, "endoscope", calib)
            self.phase = "planning"
            body = self.body
            update: dict[str, Any] = {"image_id": iid, "seed_px": list(cue["seed_px"]), "polygon_px": None}
            for name in ("flow_ml_min", "depth_mm", "speed_mm_s"):
                if getattr(body, name) is not None:
                    update[name] = getattr(body, name)
            req = self.base_request.model_copy(update=update)
            try:
                plan_d = await api.plan_image(c, s.image(iid), req)
            except Exception as exc:
                self._log("warning", "replan", f"re-plan after run {rid} failed: {type(exc).__name__}: {exc}")
                self.end(f"the re-plan failed: {exc}", "warning")
                return False
            if (why := self._why_stop()) is not None:
                raise _Stop(why)
            pid = api.keep_plan(c, plan_d, iid)
            hub.show_plan(plan_d)
            self.phase = "starting"
            tissue = await self._checked(aloop.run_in_executor(c.executor, tissue_map_of, c))
            nxt = body.model_copy(update={"plan_id": pid})
            spec = make_suction_spec(c.config.geometry, plan_d, nxt, self.client_id, tissue_map=tissue)
            message = (
                f"re-plan {self.replans + 1}/{self.max_replans} after run {rid}: {cue['reason']}; "
                f"plan {pid} seeded at ({cue['seed_px'][0]:.0f}, {cue['seed_px'][1]:.0f}) px, "
                f"{float(plan_d.get('area_mm2') or 0.0):.0f} mm²"
            )
            replan = {"after_run": rid, "plan_id": pid, "n": self.replans + 1, "cue": cue["reason_kind"]}
            spec = dataclasses.replace(
                spec,
                meta={
                    **spec.meta,
                    "replan": replan,
                    "start_events": [{"level": "info", "kind": "replan", "message": message}],
                },
            )
            if (why := self._why_stop()) is not None:  # nothing awaits between this check and the submit
                raise _Stop(why)
            self.replans += 1
            snap = await c.loop.request(Req.RUN, spec)
        except _Stop as stop:
            self.end(str(stop))
            return False
        except Exception as exc:
            self.end(f"the next run could not start: {type(exc).__name__}: {exc}", "warning")
            return False
        self.run_id = snap["run"]["run_id"]
        self.runs.append(self.run_id)
        hub.watch_run(self.run_id, plan_d)
        return self.ended is None

    async def _run_end(self, rid: str) -> dict[str, Any] | None:
        """The run's info once it is no longer running (None: unknown run)."""
        while True:
            info = self.c.loop.run_info(rid)
            if info is None or info.get("state") != "running":
                return info
            await asyncio.sleep(self.poll_s)

    async def _fresh_measurement(self, hub: Any) -> Any:
        """A blood measurement made on a frame grabbed after the run ended (None: none came in time)."""
        last, fresh = hub.measurement, 0
        deadline = asyncio.get_running_loop().time() + MEASURE_TIMEOUT_S
        while asyncio.get_running_loop().time() < deadline:
            hub.touch()  # the hub's threads stop when nobody watches: keep it measuring
            m = hub.measurement
            if m is not None and m is not last:
                last, fresh = m, fresh + 1
                if fresh >= FRESH_MEASUREMENTS and hub.monitor is not None:
                    return m
            await asyncio.sleep(self.poll_s)
        return None


class _Stop(Exception):
    """The session must not go on (the reason is the message)."""


def end_continuous(c: Any, why: str) -> None:
    """An operator request that ends continuous suction (abort, pause, home, jog, a new run, shutdown)."""
    s = getattr(c, "continuous", None)
    if s is not None:
        s.end(why)


def start_continuous(c: Any, *, client_id: str, body: Any, plan_d: dict[str, Any], run_id: str) -> ContinuousSession:
    """Start watching ``run_id`` as the first run of a continuous session (ends any previous one)."""
    end_continuous(c, "a new suction run started")
    c.continuous = s = ContinuousSession(c, client_id=client_id, body=body, plan_d=plan_d, run_id=run_id)
    s.start()
    return s


def continuous_status(c: Any) -> dict[str, Any] | None:
    """The current (or last) session's status; None if none was started."""
    s = getattr(c, "continuous", None)
    return None if s is None else s.status()
