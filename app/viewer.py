"""ViewerApp: wires the viser server, the 3D scene, the simulation thread and the panels together.

All browser tabs share one simulation (one robot, one set of controls): what one person does, every tab
sees. See docs/viewer.md.
"""

from __future__ import annotations

import logging
from pathlib import Path

import viser

from .panels.insight_panel import InsightPanel
from .panels.pose_panel import PosePanel
from .panels.random_panel import RandomPanel
from .panels.sim_panel import SimPanel
from .panels.stress_panel import StressPanel
from .panels.world_panel import WorldPanel
from .scene import RobotScene
from .sim_core import DEFAULT_CHECKPOINT, SimCore
from .sim_loop import SimLoop

log = logging.getLogger(__name__)
STATIC = Path(__file__).resolve().parent.parent / "static"


class ViewerApp:
    def __init__(
        self,
        host: str = "0.0.0.0",
        port: int = 8080,
        checkpoint: str | None = None,
        env=None,
        start: bool = True,
        verbose: bool = False,
    ):
        self.server = viser.ViserServer(host=host, port=port, label="fallrec viewer", verbose=verbose)
        self.server.gui.configure_theme(
            control_width="medium", brand_color=(232, 115, 26), show_share_button=False, titlebar_content=None
        )
        self._startup_messages: list[tuple[str, str, str]] = []
        self.core = SimCore(env=env)
        if checkpoint is None and DEFAULT_CHECKPOINT.exists():
            checkpoint = str(DEFAULT_CHECKPOINT)
        if checkpoint is not None:
            try:
                self.core.load_checkpoint(checkpoint)
            except Exception as e:  # a bad --checkpoint still gives a working viewer, and says why
                msg = f"{type(e).__name__}: {e}"
                log.warning("could not load --checkpoint %s: %s", checkpoint, msg)
                self._startup_messages.append(("Checkpoint not loaded", msg, "red"))
        self.sim = SimLoop(self.core)
        self.sim.notify = self.notify
        self.scene = RobotScene(self.server, self.core.model)
        self.scene.on_gizmo = self._on_gizmo
        self.scene.on_body_drag = self._on_body_drag
        self._build_gui()
        self.server.on_client_connect(self._on_connect)
        self.sim.listeners.append(self._on_frame)
        if start:
            self.sim.start()

    # -- layout ------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        css = (STATIC / "viewer.css").read_text()
        gui.add_html(f"<style>{css}</style>")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Sim", icon=viser.Icon.PLAYER_PLAY):
            self.sim_panel = SimPanel(self)
        with tabs.add_tab("Pose", icon=viser.Icon.WALK):
            self.pose_panel = PosePanel(self)
        with tabs.add_tab("World", icon=viser.Icon.WORLD):
            self.world_panel = WorldPanel(self)
        with tabs.add_tab("Random", icon=viser.Icon.DICE_5):
            self.random_panel = RandomPanel(self)
        with tabs.add_tab("Stress", icon=viser.Icon.CHART_BAR):
            self.stress_panel = StressPanel(self)
        with tabs.add_tab("View", icon=viser.Icon.EYE):
            self.scene.mjv.create_scene_gui(camera_distance=1.4, camera_azimuth=135.0, camera_elevation=18.0)
        self.insight = InsightPanel(self)
        self.panels = [self.sim_panel, self.pose_panel, self.insight]

    def _on_connect(self, client: viser.ClientHandle) -> None:
        for title, body, color in self._startup_messages:
            client.add_notification(title, body, color=color, auto_close_seconds=15.0)

    # -- sim thread --------------------------------------------------------------------------------------
    def _on_frame(self, frame) -> None:
        self.scene.update(frame.qpos, frame.floor_wxyz, self.core.drag_anchor())
        for p in self.panels:
            p.on_frame(frame)

    # -- scene interaction (viser's event loop: enqueue only) ---------------------------------------------
    def _on_gizmo(self, pos, wxyz, phase: str) -> None:
        if phase in ("update", "end"):
            self.sim.submit(self.core.set_base_pose, pos, wxyz)

    def _on_body_drag(self, body: int, grab, target, phase: str) -> None:
        if phase == "start":
            self.sim.submit(self.core.start_drag, body, grab, target, self.pose_panel.stiffness.value)
        elif phase == "update":
            self.sim.submit(self.core.update_drag, target)
        else:
            self.sim.submit(self.core.end_drag)

    # -- misc --------------------------------------------------------------------------------------------
    def notify(self, title: str, body: str, color: str = "blue") -> None:
        """Shared simulation, so every tab hears about what happened to it."""
        log.info("%s: %s", title, body)
        for client in self.server.get_clients().values():
            try:
                client.add_notification(title, body, color=color, auto_close_seconds=6.0)
            except Exception:  # a tab closing mid-call
                pass

    @property
    def url(self) -> str:
        host = self.server.get_host()
        shown = "localhost" if host in ("0.0.0.0", "::", "") else host
        return f"http://{shown}:{self.server.get_port()}"

    def close(self) -> None:
        self.sim.stop()
        self.stress_panel.close()
        self.server.stop()
        self.core.close()
