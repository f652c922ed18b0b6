"""Run/pause/step/reset, speed, controller choice, checkpoint picker, and the status line (RTF, costs)."""

from __future__ import annotations

from pathlib import Path

import viser

from ..controllers import CONTROLLERS
from ..sim_core import DEFAULT_CHECKPOINT
from . import Throttle

REPO = Path(__file__).resolve().parents[2]


def find_checkpoints(root: Path = REPO, limit: int = 30) -> list[str]:
    """Shipped policy first, then exported policies and run directories under runs/ and logs/."""
    found: list[str] = []
    if DEFAULT_CHECKPOINT.exists():
        found.append(str(DEFAULT_CHECKPOINT))
    found += [str(p) for p in sorted((root / "assets" / "policy").glob("*.pt")) if str(p) not in found]
    for sub in ("runs", "logs"):
        base = root / sub
        if base.is_dir():
            found += [str(p) for p in sorted(base.glob("*/")) if p.is_dir()]
            found += [str(p) for p in sorted(base.glob("**/policy*.pt"))]
    return found[:limit]


class SimPanel:
    def __init__(self, app):
        self.app = app
        sim, gui = app.sim, app.server.gui
        self.status = gui.add_html("<div class='fr-status'>starting…</div>")
        self.run_btn = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE, color="orange")
        self.step_btn = gui.add_button("Step", icon=viser.Icon.PLAYER_TRACK_NEXT)
        self.reset_btn = gui.add_button("Reset", icon=viser.Icon.REFRESH)
        self.speed = gui.add_slider("Speed", min=0.25, max=2.0, step=0.25, initial_value=1.0)
        self.controller = gui.add_dropdown("Controller", CONTROLLERS, initial_value=app.core.controller_name)
        with gui.add_folder("Checkpoint"):
            self.ckpt_info = gui.add_markdown(self._ckpt_text())
            self.ckpt_list = gui.add_dropdown("Found", ["(none)"] + find_checkpoints())
            self.ckpt_path = gui.add_text("Path", initial_value="", hint="checkpoint file or run directory")
            self.ckpt_load = gui.add_button("Load checkpoint", icon=viser.Icon.UPLOAD)
            self.ckpt_refresh = gui.add_button("Refresh list")

        # Toggled in the sim thread, so two quick clicks (or two tabs) are two toggles.
        self.run_btn.on_click(lambda _: sim.submit(lambda: sim.set_paused(not sim.paused)))
        self.step_btn.on_click(lambda _: sim.submit(sim.step_once))
        self.reset_btn.on_click(lambda _: sim.submit(app.core.reset))
        self.speed.on_update(lambda _: sim.submit(sim.set_speed, self.speed.value))
        self.controller.on_update(self._on_controller)
        self.ckpt_list.on_update(self._on_pick)
        self.ckpt_load.on_click(lambda _: sim.submit(self._load, self.ckpt_path.value.strip()))
        self.ckpt_refresh.on_click(lambda _: setattr(self.ckpt_list, "options", ["(none)"] + find_checkpoints()))
        self._paused_shown = None
        self._every = Throttle(5.0)

    def _ckpt_text(self) -> str:
        p = self.app.core.policy
        return f"Policy: `{p.source}`" if p is not None else "Policy: none loaded"

    def _on_controller(self, event) -> None:
        if event.client is None:  # our own sync below
            return
        self.app.sim.submit(self._set_controller, self.controller.value)

    def _set_controller(self, name: str) -> None:  # sim thread
        try:
            self.app.core.set_controller(name)
        finally:
            self.controller.value = self.app.core.controller_name

    def _on_pick(self, event) -> None:
        if self.ckpt_list.value != "(none)":
            self.ckpt_path.value = self.ckpt_list.value

    def _load(self, path: str) -> None:  # sim thread; errors become a notification, old policy stays
        if not path:
            raise ValueError("enter a checkpoint path or pick one from the list")
        source = self.app.core.load_checkpoint(path)
        self.ckpt_info.content = self._ckpt_text()
        self.controller.value = self.app.core.controller_name
        self.app.notify("Checkpoint loaded", source, "green")

    def on_frame(self, frame) -> None:
        sim, st = self.app.sim, frame.stats
        if sim.paused != self._paused_shown:
            self._paused_shown = sim.paused
            self.run_btn.label = "Run" if sim.paused else "Pause"
            self.run_btn.icon = viser.Icon.PLAYER_PLAY if sim.paused else viser.Icon.PLAYER_PAUSE
            self.run_btn.color = "green" if sim.paused else "orange"
        if not self._every():
            return
        if self.controller.value != frame.controller:  # changed by a reset, a load or another tab
            self.controller.value = frame.controller
        state = "<span class='fr-warn'>Paused</span>" if sim.paused else "<span class='fr-ok'>Running</span>"
        rtf = st.get("rtf", 0.0)
        lag = " <span class='fr-warn'>[can't keep up]</span>" if not sim.paused and rtf < 0.9 * sim.speed else ""
        self.status.content = (
            f"<div class='fr-status'>{state} · speed {sim.speed:g}× · <b>RTF {rtf:.2f}×</b>{lag}<br/>"
            f"t = {frame.t:6.2f} s · step {st.get('step_ms', 0):.2f} ms · frame {st.get('render_ms', 0):.2f} ms"
            f"{self._planner_line(st)}</div>"
        )

    @staticmethod
    def _planner_line(st: dict) -> str:
        """The planner's compute alone: above 1x it keeps up; below, the simulation slows down to its pace."""
        if "planner_ms" not in st:
            return ""
        rtf = st["planner_rtf"]
        cls = "fr-ok" if rtf >= 1.0 else "fr-warn"
        return (f"<br/>planner {st['planner_ms']:.1f} ms per step · "
                f"<span class='{cls}' data-planner-rtf='{rtf:.3f}'>compute RTF {rtf:.2f}×</span>")
