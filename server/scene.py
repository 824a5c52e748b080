"""The live 3-D view in viser: robot tube, disks, markers, tip frame, paths, workspace, camera.

Drawn in metres under a root frame ``/rcm`` that maps the RCM frame (+z toward the surface,
i.e. down) into viser's z-up world. The control loop only ``push_tick``es into a one-slot
mailbox; a scene thread draws the newest tick at most ``max_hz`` times a second, so viser
never slows the loop. Nothing here can move the robot: the scene has no GUI controls.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import numpy as np

from vertip.core.config import RobotGeometry
from vertip.core.ik import plane_reach_mm
from vertip.core.kinematics import segment_position, segment_rotation
from vertip.core.rigid import RigidTool, rigid_ik

MM = 1e-3
RING = 12  # vertices around the tube
SAMPLES = 16  # backbone samples per segment
TRACE_LEN = 600
GHOST_RGB = (160, 160, 175)
GHOST_OUT_RGB = (220, 60, 60)
GHOST_OUTSIDE_MM = 40.0  # shaft drawn this far outside the RCM

# The view a browser opens on (viser URL options): the robot and the work plane fill the frame.
# Metres in viser's z-up world: the RCM at the origin, the tube hanging down to the work plane
# (0.17 m below by default); the camera looks at the middle of that span from the front-right.
SCENE_VIEW = {
    "initialCameraPosition": "0.134,-0.18,-0.016",
    "initialCameraLookAt": "0,0,-0.1",
    "initialCameraUp": "0,0,1",
    "hideViserLogo": "1",
}


def framed_url(base_url: str, view: dict[str, str] | None = None) -> str:
    """``base_url`` with the camera/notice options of ``view`` (default SCENE_VIEW) as its query."""
    from urllib.parse import urlencode

    return f"{base_url.rstrip('/')}/?{urlencode(view or SCENE_VIEW, safe=',')}"


def _quat_from_matrix(r: np.ndarray) -> tuple[float, float, float, float]:
    r = np.asarray(r, float)
    w = np.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2.0
    x = np.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2.0
    y = np.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2.0
    z = np.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2.0
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    return (float(w), float(x), float(y), float(z))


def backbone(geometry: RobotGeometry, psi: np.ndarray, h_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Backbone points (K, 3) mm and frames (K, 3, 3) along shaft + both arcs (RCM frame)."""
    psi = np.asarray(psi, float)
    base = np.array([0.0, 0.0, geometry.rcm_to_base_mm + h_mm])
    shaft_z = np.linspace(0.0, base[2], 4)
    pts = [np.column_stack([np.zeros(4), np.zeros(4), shaft_z])]
    rots = [np.repeat(np.eye(3)[None], 4, axis=0)]
    p0, r0 = base, np.eye(3)
    f = np.linspace(0.0, 1.0, SAMPLES + 1)[1:]
    for k, length in enumerate(geometry.segment_lengths_mm):
        th, ph = psi[2 * k], psi[2 * k + 1]
        loc = segment_position(length * f, th * f, np.full_like(f, ph))  # arc of length f*L bends f*theta
        p = p0 + loc @ r0.T
        r = r0 @ segment_rotation(th * f, np.full_like(f, ph))
        pts.append(p)
        rots.append(r)
        p0, r0 = p[-1], r[-1]
    return np.concatenate(pts), np.concatenate(rots)


def tube_mesh(points: np.ndarray, frames: np.ndarray, radius_mm: float) -> np.ndarray:
    """Ring vertices (K*RING, 3) around the backbone using each frame's x/y axes."""
    a = np.linspace(0.0, 2 * np.pi, RING, endpoint=False)
    ring = np.cos(a)[None, :, None] * frames[:, None, :, 0] + np.sin(a)[None, :, None] * frames[:, None, :, 1]
    return (points[:, None, :] + radius_mm * ring).reshape(-1, 3)


def tube_faces(k: int) -> np.ndarray:
    """Triangle indices (uint32, (2*(k-1)*RING, 3)) joining ``k`` rings of ``RING`` vertices into a tube."""
    i = np.arange(k - 1)[:, None] * RING + np.arange(RING)[None, :]
    j = np.arange(k - 1)[:, None] * RING + (np.arange(RING)[None, :] + 1) % RING
    a, b, c, d = i, j, i + RING, j + RING
    return np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]).astype(
        np.uint32
    )


def workspace_points(geometry: RobotGeometry, n_planes: int = 24, n_ring: int = 72) -> np.ndarray:
    """Reachable verticalised tip positions as rings on planes (mm, float32)."""
    z_lo = geometry.rcm_to_base_mm + geometry.slide_min_mm + 0.3 * geometry.total_length_mm
    z_hi = geometry.rcm_to_base_mm + geometry.slide_max_mm + geometry.total_length_mm
    out = []
    a = np.linspace(0, 2 * np.pi, n_ring, endpoint=False)
    for z in np.linspace(z_lo, z_hi, n_planes):
        r = plane_reach_mm(geometry, float(z))
        if not np.isfinite(r.rho_max_mm):
            continue
        for rho in np.linspace(r.rho_min_mm, r.rho_max_mm, 4):
            out.append(np.column_stack([rho * np.cos(a), rho * np.sin(a), np.full(n_ring, z)]))
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, 3), np.float32)


class Scene:
    """The viser 3-D view of the robot in the RCM frame (viser units: m; inputs in mm), redrawn from ticks at most
    ``max_hz``."""

    def __init__(
        self,
        geometry: RobotGeometry,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        max_hz: float = 20.0,
        camera_to_rcm: np.ndarray | None = None,
    ):
        import contextlib
        import io

        import viser

        from vertip.server.scene_guard import PREFIX, guarded_serve, new_secret

        self.geometry = geometry
        self.secret = new_secret()  # the scene key: only in the URL the console hands out behind its token
        with contextlib.redirect_stdout(io.StringIO()), guarded_serve(self.secret):  # viser prints its own banner
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = self.server.get_port()
        # opens framed on the robot and the work plane
        self.url = framed_url(f"http://{host}:{self.port}{PREFIX}{self.secret}")
        # The console page embeds this view; viser's own panel holds nothing the operator needs.
        self.server.gui.configure_theme(show_logo=False, show_share_button=False)
        self.server.gui.main_panel.minimize()
        s = self.server.scene
        self.root = s.add_frame("/rcm", wxyz=(0.0, 1.0, 0.0, 0.0), show_axes=False)  # RCM +z points down
        s.add_frame("/rcm/origin", axes_length=0.02, axes_radius=0.001)
        g = geometry
        pts, frames = backbone(g, np.zeros(2 * g.n_segments), 0.0)
        self._k = len(pts)
        self.tube = s.add_mesh_simple(
            "/rcm/robot",
            (tube_mesh(pts, frames, g.outer_diameter_mm / 2) * MM).astype(np.float32),
            tube_faces(self._k),
            color=(230, 200, 170),
            side="double",
        )
        self.disks = [
            s.add_icosphere(
                f"/rcm/disk{k}", radius=g.outer_diameter_mm * 0.7 * MM, color=(120, 120, 120), scale=(1.0, 1.0, 0.25)
            )
            for k in range(g.n_segments)
        ]
        self.markers = [
            s.add_icosphere(f"/rcm/marker{k}", radius=2.5 * MM, color=(40, 90, 255)) for k in range(g.n_segments)
        ]
        self.tip_frame = s.add_frame("/rcm/tip", axes_length=0.015, axes_radius=0.0008)
        self.desired = s.add_icosphere("/rcm/desired", radius=2.0 * MM, color=(0, 200, 0))
        # Ghost of a straight rigid tool through the same RCM on the same slide, reaching for the same
        # reference (paper Fig. 13); hidden until the operator clicks the "rigid tool" toggle in the
        # scene (a scene click, not a GUI input: it only shows or hides the ghost).
        self.rigid_tool = RigidTool.like(g)
        self.ghost = s.add_line_segments(
            "/rcm/rigid_ghost",
            np.zeros((1, 2, 3), np.float32),
            colors=GHOST_RGB,
            thickness=g.outer_diameter_mm * MM,
            visible=False,
        )
        self.ghost_toggle = s.add_box(
            "/rcm/rigid_toggle", color=(150, 150, 150), dimensions=(0.012, 0.012, 0.004), position=(0.06, -0.06, 0.0)
        )
        s.add_label("/rcm/rigid_toggle/label", "rigid tool (click)", position=(0.0, 0.0, -0.01))
        self.ghost_toggle.on_click(lambda _event: self.set_rigid_ghost(not self.ghost.visible))
        self.ghost_tilt_deg: float | None = None
        self.trace: deque[np.ndarray] = deque(maxlen=TRACE_LEN)
        self.trace_h = None
        self.planned_h = None
        self.suction_h = None
        ws = workspace_points(g)
        s.add_point_cloud("/rcm/workspace", ws * MM, colors=(150, 150, 220), point_size=0.0015, precision="float32")
        s.add_grid(
            "/rcm/work_plane",
            width=0.2,
            height=0.2,
            cell_size=0.01,
            position=(0.0, 0.0, g.work_plane_z_mm * MM),
            plane_color=(235, 225, 215),
            plane_opacity=0.4,
        )
        if camera_to_rcm is not None:
            self.set_camera(camera_to_rcm)
        self._mail: dict[str, Any] | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = False
        self.period_s = 1.0 / max_hz
        self.idle_period_s = 0.5  # redraw period while no browser has the 3-D view open
        self.updates = 0
        self._thread = threading.Thread(target=self._run, name="vertip-scene", daemon=True)
        self._thread.start()

    # ---- inputs (any thread, non-blocking) -------------------------------------------------
    def push_tick(self, tick: dict[str, Any]) -> None:
        """Loop-side: keep only the newest tick (flat record or telemetry message)."""
        with self._lock:
            self._mail = tick
        self._wake.set()

    update_from_tick = push_tick

    def set_camera(self, camera_to_rcm: np.ndarray, *, fov_rad: float = 1.0, aspect: float = 4 / 3) -> None:
        """Draw the camera frustum at ``camera_to_rcm`` (4x4, mm); ``fov_rad`` vertical field of view (rad)."""
        h = np.asarray(camera_to_rcm, float)
        self.server.scene.add_camera_frustum(
            "/rcm/camera",
            fov=fov_rad,
            aspect=aspect,
            scale=0.03,
            wxyz=_quat_from_matrix(h[:3, :3]),
            position=tuple(h[:3, 3] * MM),
        )

    def set_planned_path(self, points_mm: np.ndarray) -> None:
        """Draw the planned tip path (RCM frame, mm) and clear the travelled trace."""
        p = np.asarray(points_mm, float) * MM
        seg = np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)
        self.planned_h = self.server.scene.add_line_segments("/rcm/planned", seg, colors=(0, 180, 0), thickness=0.0008)
        self.trace.clear()

    def set_suction(self, path_mm: np.ndarray, region_mm: np.ndarray | None = None) -> None:
        """Draw a suction path and optionally the blood region points (RCM frame, mm)."""
        p = np.asarray(path_mm, float) * MM
        if len(p) > 1:
            seg = np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)
            self.suction_h = self.server.scene.add_line_segments(
                "/rcm/suction_path", seg, colors=(255, 200, 0), thickness=0.0008
            )
        if region_mm is not None and len(region_mm):
            self.server.scene.add_point_cloud(
                "/rcm/blood",
                (np.asarray(region_mm, float) * MM).astype(np.float32),
                colors=(170, 0, 0),
                point_size=0.002,
                precision="float32",
            )

    # ---- drawing (scene thread) ------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop:
            self._wake.wait(0.5)
            self._wake.clear()
            with self._lock:
                tick, self._mail = self._mail, None
            if tick is None:
                continue
            t0 = time.monotonic()
            try:
                self.draw(tick)
            except Exception:  # a bad frame must never kill the view
                pass
            # Nobody watching: keep the scene fresh for the next viewer at a trickle, and leave the
            # CPU (and the GIL) to the control loop.
            period = self.period_s if self.viewer_count() > 0 else max(self.period_s, self.idle_period_s)
            rest = period - (time.monotonic() - t0)
            if rest > 0:
                time.sleep(rest)

    def viewer_count(self) -> int:
        """Browsers currently connected to the viser scene."""
        try:
            return len(self.server.get_clients())
        except Exception:
            return 1  # unknown: behave as if watched

    def draw(self, tick: dict[str, Any]) -> None:
        """Update the backbone tube, segment disks and tip marks from one tick (``psi_rad`` in rad, ``h_mm`` in mm);
        skipped when the tick lacks them."""
        g = self.geometry
        psi = tick.get("psi_rad")
        if psi is None and tick.get("psi0_rad") is not None:
            psi = [tick[f"psi{i}_rad"] for i in range(2 * g.n_segments)]
        h = tick.get("h_mm")
        if psi is None or h is None or any(v is None for v in psi):
            return
        pts, frames = backbone(g, np.asarray(psi, float), float(h))
        self.tube.vertices = (tube_mesh(pts, frames, g.outer_diameter_mm / 2) * MM).astype(np.float32)
        ends = [3 + SAMPLES * (k + 1) for k in range(g.n_segments)]
        for k, i in enumerate(ends):
            self.disks[k].position = tuple(pts[i] * MM)
            self.disks[k].wxyz = _quat_from_matrix(frames[i])
        tips = tick.get("seg_tips_mm")
        if tips is None and tick.get("seg1_x_mm") is not None:
            tips = [[tick[f"seg{k + 1}_{a}_mm"] for a in "xyz"] for k in range(g.n_segments)]
        if tips is not None:
            for k, p in enumerate(tips):
                if p is not None:
                    self.markers[k].position = tuple(np.asarray(p, float) * MM)
        self.tip_frame.position = tuple(pts[-1] * MM)
        self.tip_frame.wxyz = _quat_from_matrix(frames[-1])
        des = tick.get("desired_tip_mm")
        if des is None and tick.get("des_x_mm") is not None:
            des = [tick[f"des_{a}_mm"] for a in "xyz"]
        if des is not None:
            self.desired.position = tuple(np.asarray(des, float) * MM)
            self._draw_ghost(np.asarray(des, float))
        tip = tick.get("tip_mm")
        if tip is None and tick.get("tip_x_mm") is not None:
            tip = [tick[f"tip_{a}_mm"] for a in "xyz"]
        if tip is not None:
            self.trace.append(np.asarray(tip, float) * MM)
            if len(self.trace) > 1:
                t = np.asarray(self.trace)
                seg = np.stack([t[:-1], t[1:]], axis=1).astype(np.float32)
                if self.trace_h is None:
                    self.trace_h = self.server.scene.add_line_segments(
                        "/rcm/trace", seg, colors=(220, 40, 40), thickness=0.0006
                    )
                else:
                    self.trace_h.points = seg
        self.updates += 1

    def set_rigid_ghost(self, visible: bool) -> None:
        """Show or hide the rigid-tool ghost (any thread)."""
        self.ghost.visible = bool(visible)

    def _draw_ghost(self, desired_mm: np.ndarray) -> None:
        """The rigid tool's shaft from outside the RCM to its tip at the reference (red: projected,
        the reference is out of its reach)."""
        sol = rigid_ik(self.rigid_tool, desired_mm)
        u = sol.direction()
        seg = np.array([[-GHOST_OUTSIDE_MM * u, sol.tip_mm]]) * MM
        self.ghost.points = seg.astype(np.float32)
        rgb = GHOST_RGB if bool(sol.reachable) else GHOST_OUT_RGB
        self.ghost.colors = np.tile(np.array(rgb, np.uint8), (1, 2, 1))
        self.ghost_tilt_deg = float(sol.tip_angle_deg)

    def close(self) -> None:
        """Stop the redraw thread and the viser server."""
        self._stop = True
        self._wake.set()
        self._thread.join(1.0)
        import contextlib
        import io

        try:
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()
        except Exception:
            pass
