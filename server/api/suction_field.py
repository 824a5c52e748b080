"""The simulated surgical field: its named scenes and "reset field" (rehearsals need no restart).

The field lives beside the rig: in this process when the loop does (``c.pool``), else in the
control process (``vertip serve``), reached through the pipe's named calls (``RemoteField``).
Both answer ``truth()`` and ``reset(scene)``; both block, so they run in the executor.

    GET  /api/suction/field           scene now, the scenes to choose from, ground truth
    POST /api/suction/field/reset     {scene}: refill the field (operator only)
"""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, Depends, Request
from pydantic import Field

from vertip.core.errors import InvalidInputError
from vertip.server.deps import AppContext, ctx, take_control
from vertip.server.errors import NotFound
from vertip.server.models import Strict

router = APIRouter(prefix="/field")


class FieldResetRequest(Strict):
    """Body of POST /api/suction/field/reset: the named scene to reload."""

    scene: str = Field("pool", max_length=40, description="named scene (GET /api/suction/field lists them)")


class RemoteField:
    """The control process's simulated field, seen from the API process."""

    def __init__(self, loop: Any, timeout_s: float = 10.0):
        self.loop, self.timeout_s = loop, timeout_s

    def truth(self) -> dict[str, Any]:
        """The simulated field's ground truth (scene and its state), from the control process."""
        return self.loop.call("field_info", timeout_s=self.timeout_s)

    def reset(self, scene: str) -> dict[str, Any]:
        """Reload the simulated field with ``scene``; returns its new ground truth."""
        return self.loop.call("field_reset", scene, timeout_s=self.timeout_s)

    def tissue_map(self) -> dict[str, Any]:
        """The simulated site's tissue elevation grid (floor_mm, origin_mm, cell_mm), from the control process."""
        return self.loop.call("field_tissue", timeout_s=self.timeout_s)


def tissue_map_of(c: AppContext) -> Any:
    """The field's tissue map when this rig has a simulated field, else None (hardware: no scan of the site)."""
    try:
        f = field_of(c)
    except NotFound:
        return None
    return f.tissue_map()


def field_of(c: AppContext) -> Any:
    """The field (local or remote), or 404 on a rig without one."""
    if c.pool is not None:
        return c.pool
    rig = getattr(c.loop, "rig", None)
    if getattr(rig, "has_field", False) and hasattr(c.loop, "call"):
        return RemoteField(c.loop)
    raise NotFound("no simulated surgical field on this rig (hardware: refill the container by hand)")


async def _blocking(c: AppContext, fn, *args):
    return await asyncio.get_running_loop().run_in_executor(c.executor, fn, *args)


@router.get("")
async def field_info(c: AppContext = Depends(ctx)):
    """The simulated field's scenes and its ground truth (for rehearsal and grading, not control)."""
    from vertip.core.suction.field_scenes import SCENES

    truth = await _blocking(c, field_of(c).truth)
    return {
        "scene": truth["scene"],
        "scenes": [{"name": k, "description": v.description} for k, v in SCENES.items()],
        "truth": truth,
    }


@router.post("/reset")
async def field_reset(body: FieldResetRequest, request: Request, c: AppContext = Depends(ctx)):
    """Refill the simulated field with a named scene (no console restart). Operator only."""
    from vertip.core.suction.field_scenes import SCENES

    take_control(c, request)
    f = field_of(c)
    if body.scene not in SCENES:
        raise InvalidInputError(f"unknown scene {body.scene!r}; choose one of {sorted(SCENES)}")
    truth = await _blocking(c, f.reset, body.scene)
    hub = getattr(c, "endoscope_hub", None)
    if hub is not None:
        hub.field_changed()  # the next measurement is the new field's, not a drop from the old one
    return {"scene": body.scene, "truth": truth}
