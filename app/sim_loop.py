"""The one simulation thread: owns SimCore (MuJoCo state + policy), drains GUI commands, paces physics to
wall time x speed, and hands a Frame to the listeners (scene, insight panel) at ~30 Hz. A controller slower
than real time (the planner) slows the simulation down; frames keep coming after every frame interval.

GUI callbacks run on viser's thread pool; they only `submit` commands here. Anything a command or a step
raises becomes a notification (and a reset when the state is broken); the thread itself never dies.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import traceback
from collections.abc import Callable

import numpy as np

from .sim_core import SimCore, SimUnstable

log = logging.getLogger(__name__)
SPEEDS = (0.25, 0.5, 1.0, 1.5, 2.0)
RENDER_HZ = 30.0
PAUSED_FRAME_S = 0.25
MAX_LAG_S = 0.1  # beyond this the sim drops wall time instead of spiralling (shown as RTF < speed)


class SimLoop:
    def __init__(self, core: SimCore, render_hz: float = RENDER_HZ):
        self.core = core
        self.render_dt = 1.0 / render_hz
        self.paused = False
        self.speed = 1.0
        self.listeners: list[Callable] = []
        self.notify: Callable[[str, str, str], None] = lambda title, body, color: log.warning("%s: %s", title, body)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._dirty = True
        self._budget = 0.0
        self._last_render = 0.0
        # Cost accounting (exponential averages, ms) and the real-time factor over ~1 s windows.
        self.stats = {"step_ms": 0.0, "render_ms": 0.0, "rtf": 0.0, "sps": 0.0}
        self._win_t0 = time.perf_counter()
        self._win_sim = 0.0
        self._win_steps = 0

    # -- API for GUI threads -----------------------------------------------------------------------------
    def submit(self, fn: Callable, *args, **kwargs) -> None:
        self._queue.put((fn, args, kwargs))

    def set_paused(self, paused: bool) -> None:
        self.paused = bool(paused)
        self._budget = 0.0
        self._dirty = True

    def set_speed(self, speed: float) -> None:
        self.speed = float(np.clip(speed, SPEEDS[0], SPEEDS[-1]))

    def step_once(self) -> None:
        """The "step" button: one control step while paused."""
        self.paused = True
        self._guarded(self._timed_step)
        self._dirty = True

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="fallrec-sim", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    # -- sim thread --------------------------------------------------------------------------------------
    def _guarded(self, fn: Callable, *args, **kwargs) -> bool:
        try:
            fn(*args, **kwargs)
            return True
        except SimUnstable as e:
            self._recover(f"{e}. The robot was reset.")
        except Exception as e:  # a bad click must not end the thread
            log.debug("command failed: %s", traceback.format_exc())
            self.notify("Could not do that", f"{type(e).__name__}: {e}", "red")
            if not np.all(np.isfinite(self.core.kin.qpos)):
                self._recover("The simulation state became invalid. The robot was reset.")
        return False

    def _recover(self, message: str) -> None:
        self.notify("Simulation unstable", message, "yellow")
        try:
            self.core.reset()
        except Exception as e:  # last resort: report and keep serving
            self.notify("Reset failed", str(e), "red")
        self._dirty = True

    def drain(self) -> int:
        n = 0
        while True:
            try:
                fn, args, kwargs = self._queue.get_nowait()
            except queue.Empty:
                return n
            self._guarded(fn, *args, **kwargs)
            self._dirty = True
            n += 1

    def _timed_step(self) -> None:
        t0 = time.perf_counter()
        self.core.step()
        self.stats["step_ms"] = 0.9 * self.stats["step_ms"] + 0.1 * 1e3 * (time.perf_counter() - t0)
        self._win_sim += self.core.env.step_dt
        self._win_steps += 1

    def advance(self, wall_dt: float) -> int:
        """Run the control steps owed for `wall_dt` of wall time at the current speed."""
        if self.paused:
            return 0
        dt = self.core.env.step_dt
        self._budget = min(self._budget + wall_dt * self.speed, MAX_LAG_S * self.speed + dt)
        n, t0 = 0, time.perf_counter()
        while self._budget >= dt and not self.paused:
            self._budget -= dt
            if not self._guarded(self._timed_step):
                self._budget = 0.0
                break
            n += 1
            if time.perf_counter() - t0 >= self.render_dt:
                # Steps cost more wall time than they simulate (e.g. the planner): drop the owed time rather
                # than run a backlog between two frames, so the robot moves in slow motion, not in jumps.
                self._budget = min(self._budget, dt)
                break
        return n

    def render(self) -> None:
        t0 = time.perf_counter()
        frame = self.core.frame(self.stats)
        for fn in self.listeners:
            try:
                fn(frame)
            except Exception:  # a broken panel must not stop physics
                log.exception("listener failed")
        self.stats["render_ms"] = 0.9 * self.stats["render_ms"] + 0.1 * 1e3 * (time.perf_counter() - t0)
        self._dirty = False

    def _update_window(self, now: float) -> None:
        if now - self._win_t0 >= 1.0:
            self.stats["rtf"] = 0.0 if self.paused else self._win_sim / (now - self._win_t0)
            self.stats["sps"] = self._win_steps / (now - self._win_t0)
            self._win_t0, self._win_sim, self._win_steps = now, 0.0, 0

    def _run(self) -> None:
        last = time.perf_counter()
        next_render = last
        while not self._stop.is_set():
            try:
                self.drain()
                now = time.perf_counter()
                stepped = self.advance(now - last)
                last = now
                self._update_window(now)
                # Paused: still a few frames a second, so throttled panels catch up with the last change.
                idle_due = now - self._last_render > PAUSED_FRAME_S
                if now >= next_render and (stepped or self._dirty or not self.paused or idle_due):
                    self.render()
                    self._last_render = now
                    next_render = max(next_render + self.render_dt, now)
                # Sleep until the next control step or frame is due; commands wait at most that long.
                dt = self.core.env.step_dt / max(self.speed, 1e-3)
                wait = min(next_render - time.perf_counter(), dt - self._budget / max(self.speed, 1e-3))
                time.sleep(min(max(wait, 0.001), 0.02))
            except Exception:  # pragma: no cover - belt and braces around the whole iteration
                log.exception("sim loop iteration failed")
                time.sleep(0.05)
