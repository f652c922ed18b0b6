"""README picture sequence: a policy getting up in the viewer, one row of frames per fallen posture.

python -m tools.getup_sequence [--checkpoint PATH] [--postures supine,prone,left,right]
    [--times 0,1,2,3,4,6] [--seed N] [--find-success N] [--slope-deg D --slope-heading H] [--out static/getup]

Per posture, in the running viewer (paused): `SimCore.set_start_pose(posture, seed)` (the Pose tab's start
pose, with a fixed seed), the "MoE policy" controller, then the Step button's `SimLoop.step_once` up to each
requested sim time. A frame is taken once the page has received the pose of that step (FrameCounter), so frames
sit at exact sim times however slow the machine is. Before the browser, the same trial runs through the trial
loop (training/sim/trials.py) on a plain SimCore's env (the viewer's env and controller, no browser, no server):
it picks the seed for --find-success and is the reference the viewer run must reproduce. Both runs are judged by
the one success rule (trials.success).

With --slope-deg the ground is tilted first, as the World tab's Slope and Slope heading sliders do
(`SimCore.set_terrain`), and the start pose is placed on it.

Writes <out>/getup_<posture>.png (frames side by side, cropped to the robot) and <out>/getup_<posture>.json;
on a slope <out>/getup_<posture>_slope<D>.png and .json.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import queue
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fallrec.training.sim.trials import TrialRecord, run_trials, success

from .screenshots import CHROMIUM, CHROMIUM_ARGS

REPO = Path(__file__).resolve().parent.parent
OUT = REPO / "static" / "getup"
POSTURES = ("supine", "prone", "left", "right")
TIMES = (0.0, 1.0, 2.0, 3.0, 4.0, 6.0)
FRAME_PX = 240  # each frame is FRAME_PX x FRAME_PX: small enough for a README row of six
CAPTION_PX = 22
GAP_PX = 4
# Square crop, side = CROP_FRACTION x canvas height, centred CROP_CENTRE_Y down the canvas: the camera tracks
# the base, and a standing robot reaches further below its base (legs) than above it (head).
CROP_FRACTION = 0.5
CROP_CENTRE_Y = 0.55
VIEWPORT = {"width": 1100, "height": 700}  # fewer software-rendered pixels than the screenshots' 1440 x 900
CONTROLLER = "MoE policy"

# The floating control panel and the notifications cover part of the 3D canvas. Make them transparent rather
# than removing them: the page keeps working as it is (the FrameCounter element lives in that panel).
HIDE_OVERLAYS_JS = """() => {
  for (const n of document.querySelectorAll('.mantine-Notifications-root')) n.style.display = 'none';
  let el = document.querySelector('.fr-status');
  while (el && getComputedStyle(el).position !== 'absolute') el = el.parentElement;
  if (el) { el.style.opacity = '0'; el.style.pointerEvents = 'none'; }
  return el !== null;
}"""
TWO_FRAMES_JS = "() => new Promise(done => requestAnimationFrame(() => requestAnimationFrame(done)))"
FRAME_COUNT_JS = "() => Number(document.querySelector('[data-frame-count]')?.dataset.frameCount ?? -1)"


# -- pure helpers ----------------------------------------------------------------------------------------------
def parse_list(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def parse_times(text: str) -> list[float]:
    times = [float(s) for s in parse_list(text)]
    if not times or any(t < 0 for t in times) or bool((np.diff(times) <= 0).any()):
        raise argparse.ArgumentTypeError(f"times must be increasing and >= 0, got {text!r}")
    return times


def step_counts(times: list[float], step_dt: float) -> list[int]:
    """Control steps between consecutive frames (the first from the start pose): frames land on the step grid."""
    totals = [int(round(t / step_dt)) for t in times]
    return [int(n) for n in np.diff([0] + totals)]


def crop_box(canvas: dict, fraction: float = CROP_FRACTION, centre_y: float = CROP_CENTRE_Y) -> dict:
    """Square clip (page coordinates) around the robot, kept inside the canvas."""
    side = fraction * min(canvas["width"], canvas["height"])
    y = min(max(centre_y * canvas["height"] - side / 2, 0.0), canvas["height"] - side)
    return {"x": canvas["x"] + (canvas["width"] - side) / 2, "y": canvas["y"] + y, "width": side, "height": side}


def stitch(frames: list[np.ndarray], gap: int = GAP_PX, background: int = 255) -> np.ndarray:
    """Frames (H, W_i, 3 uint8, same H) side by side with `gap` background columns between them."""
    if not frames:
        raise ValueError("nothing to stitch")
    h = frames[0].shape[0]
    if any(f.shape[0] != h or f.ndim != 3 for f in frames):
        raise ValueError("frames must be (H, W, C) with one height")
    spacer = np.full((h, gap, frames[0].shape[2]), background, dtype=np.uint8)
    parts: list[np.ndarray] = []
    for k, f in enumerate(frames):
        parts += [spacer, f] if k else [f]
    return np.concatenate(parts, axis=1)


def expected_size(n_frames: int, px: int = FRAME_PX) -> tuple[int, int]:
    """(width, height) of a stitched row of `n_frames` captioned frames."""
    return n_frames * px + (n_frames - 1) * GAP_PX, px + CAPTION_PX


def with_caption(frame: np.ndarray, text: str, good: bool) -> np.ndarray:
    """A caption strip under the frame: the sim time, and 'standing' in green when the env says so."""
    from PIL import Image, ImageDraw, ImageFont

    strip = Image.new("RGB", (frame.shape[1], CAPTION_PX), "white")
    draw = ImageDraw.Draw(strip)
    draw.text((6, 3), text, fill=(30, 132, 73) if good else (60, 60, 60), font=ImageFont.load_default(size=14))
    return np.concatenate([frame, np.asarray(strip)], axis=0)


def to_frame(png: bytes, px: int = FRAME_PX) -> np.ndarray:
    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB")
    return np.asarray(img.resize((px, round(px * img.height / img.width)), Image.Resampling.LANCZOS))


def stem(posture: str, slope_deg: float = 0.0) -> str:
    """File name of one posture's row: getup_<posture>, on a slope getup_<posture>_slope<D>."""
    return f"getup_{posture}" + (f"_slope{slope_deg:g}" if slope_deg else "")


def terrain_range(slope_deg: float) -> float:
    """The World tab's slope range (SimCore.set_terrain clips to it; a picture must show what was asked)."""
    if not 0.0 <= slope_deg <= 20.0:
        raise argparse.ArgumentTypeError(f"--slope-deg must lie in [0, 20] (the viewer's Slope slider), "
                                         f"got {slope_deg}")
    return slope_deg


def shown_path(path: Path) -> str:
    """Repository-relative when inside it: the sidecar is committed next to the README."""
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# -- one trial on a SimCore (sim thread, or no thread at all) -----------------------------------------------------
def sample(env, t: float) -> dict:
    """The env's state at trial time t: what a frame shows (`FallRecoveryEnv.standing`, the pose) and what the
    success rule reads."""
    s = env.snapshot
    return {
        "t": round(t, 4),
        "base_height": float(s.base_height[0]),
        "uprightness": float(s.uprightness[0]),
        "standing": bool(env.standing()[0]),
        "qpos": np.concatenate([s.base_pos[0], s.base_quat[0], s.q[0]]),  # = SimCore.qpos (render pose)
        "unstable_count": env.unstable_count,
    }


def start_trial(core, posture: str, seed: int, terrain: tuple[float, float] = (0.0, 0.0)) -> dict:
    """The controller, the ground (slope, heading in degrees, as the World tab sets it) and the seeded start pose
    on that ground."""
    core.set_controller(CONTROLLER)
    core.set_terrain(*terrain)
    core.set_start_pose(posture, seed=seed)
    return sample(core.env, 0.0)


def record_of(states: list[dict], start: dict, dt: float) -> TrialRecord:
    """Per-step states of one trial as the trial loop's record: valid until the env reset the robot (unstable)."""
    valid = [st["unstable_count"] == start["unstable_count"] for st in states]
    return TrialRecord(np.float32([[st["base_height"] for st in states]]),
                       np.float32([[st["uprightness"] for st in states]]), np.array([valid]), dt)


def succeeded(rec: TrialRecord, criteria) -> bool:
    return rec.valid.shape[1] > 0 and bool(success(rec, criteria)[0])


def mark_unstable(states: list[dict], start: dict) -> list[dict]:
    """Flag each state: was the robot reset as unstable since the start pose?"""
    for st in states:
        st["unstable"] = st["unstable_count"] != start["unstable_count"]
    return states


def run_trial(core, posture: str, seed: int, steps: list[int],
              terrain: tuple[float, float] = (0.0, 0.0)) -> tuple[list[dict], TrialRecord]:
    """The pre-check: the trial through the shared trial loop, on the viewer's env with the viewer's controller
    (what SimCore.step calls; with no drag or auto push the rest of it does not touch the physics). Returns the
    state at each frame and the per-step record. After an unstable reset the runs part (the viewer resets to
    standing, the env to a training posture); such a trial failed either way."""
    start = start_trial(core, posture, seed, terrain)
    env, totals = core.env, np.cumsum(steps).tolist()
    at = {0: start}

    def on_step(t: int, s, alive) -> None:
        if t + 1 in totals:
            at[t + 1] = sample(env, (t + 1) * env.step_dt)

    rec = run_trials(env, lambda obs: core.controller.act(obs, env.snapshot.q[0]).actions, 1, totals[-1], on_step)
    return mark_unstable([dict(at[n]) for n in totals], start), rec


def find_seed(core, posture: str, seed: int, tries: int, steps: list[int],
              terrain: tuple[float, float] = (0.0, 0.0)) -> tuple[int, int, list[dict], bool]:
    """First seed in seed..seed+tries-1 whose trial succeeds (the success rule); else `seed` itself. Returns the
    seed, the seeds tried, its frames and whether it succeeded."""
    first: list[dict] = []
    for k in range(max(tries, 1)):
        states, rec = run_trial(core, posture, seed + k, steps, terrain)
        first = first or states
        if succeeded(rec, core.env.criteria):
            return seed + k, k + 1, states, True
    return seed, max(tries, 1), first, False


# -- the viewer side ----------------------------------------------------------------------------------------------
def in_sim(sim, fn: Callable, timeout: float = 300.0):
    """Run fn on the sim thread (the only one that may touch MuJoCo state) and hand back its result."""
    box: queue.Queue = queue.Queue()

    def call() -> None:
        try:
            box.put((True, fn()))
        except BaseException as e:  # re-raised on our side: a failed start pose must stop the tool
            box.put((False, e))

    sim.submit(call)
    ok, value = box.get(timeout=timeout)
    if not ok:
        raise value
    return value


class FrameCounter:
    """A GUI element carrying how many frames the sim thread has sent. Set by a listener that runs after the
    scene's (listeners run in order) over the one websocket, so once the page shows count k it also holds the
    robot pose of frame k. Sim time cannot serve as this token: a new trial's t = 0 can equal the last one's."""

    def __init__(self, app):
        self.count = 0
        self.html = app.server.gui.add_html(self._html())
        app.sim.listeners.append(self._on_frame)

    def _html(self) -> str:
        return f"<div data-frame-count='{self.count}'></div>"

    def _on_frame(self, frame) -> None:  # sim thread
        self.count += 1
        self.html.content = self._html()


def wait_for_frame(page, count: int, timeout: float = 120.0) -> None:
    """Wait until the page holds frame `count`; two more animation frames and the canvas has drawn it."""
    end = time.time() + timeout
    while page.evaluate(FRAME_COUNT_JS) < count:
        if time.time() > end:
            raise TimeoutError(f"the page never received frame {count}")
        time.sleep(0.1)
    page.evaluate(TWO_FRAMES_JS)


def advance(sim, core, counter: FrameCounter, n: int, t0: float, per_step: list[dict]) -> dict:
    """n presses of the Step button (sim thread), each step's state into per_step, then the state there and the
    first frame that shows it."""
    for _ in range(n):
        sim.step_once()
        per_step.append(sample(core.env, core.t - t0))
    return {**sample(core.env, core.t - t0), "frame": counter.count + 1}


def record_posture(app, page, counter: FrameCounter, posture: str, seed: int, steps: list[int],
                   terrain: tuple[float, float] = (0.0, 0.0)) -> tuple[list[bytes], list[dict], dict, TrialRecord]:
    """Start pose (paused) -> step to each time -> screenshot the canvas centre once the page has drawn it."""
    sim, core = app.sim, app.core

    def prepare() -> tuple[dict, float]:
        sim.set_paused(True)  # before the start pose, so the loop never steps between the two
        return start_trial(core, posture, seed, terrain), core.t

    start, t0 = in_sim(sim, prepare)
    box = crop_box(page.locator("canvas").first.bounding_box())
    shots, states, per_step = [], [], []
    for n in steps:
        state = in_sim(sim, lambda n=n: advance(sim, core, counter, n, t0, per_step))
        wait_for_frame(page, state["frame"])
        # page.screenshot with a clip: an element screenshot waits for a "stable" canvas, which never comes.
        shots.append(page.screenshot(clip=box))
        states.append(state)
    return shots, mark_unstable(states, start), start, record_of(per_step, start, core.env.step_dt)


def open_page(pw, url: str):
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(url)
    page.wait_for_selector(".fr-status", timeout=90000)
    page.wait_for_selector("canvas", timeout=90000)
    time.sleep(2.0)  # the first meshes and the notification arrive just after the panel
    if not page.evaluate(HIDE_OVERLAYS_JS):
        raise RuntimeError("could not find the floating control panel to hide it")
    return browser, page


# -- outputs ------------------------------------------------------------------------------------------------------
def write_png(path: Path, shots: list[bytes], states: list[dict], px: int) -> None:
    from PIL import Image

    frames = []
    for png, st in zip(shots, states, strict=True):
        text = f"t = {st['t']:g} s" + ("  standing" if st["standing"] else "")
        frames.append(with_caption(to_frame(png, px), text, st["standing"]))
    # A 256-colour palette (octree, no dither) keeps the robot's orange and the captions' green at ~65 kB a row
    # instead of ~380 kB; median cut at fewer colours washed the orange out.
    row = Image.fromarray(stitch(frames)).quantize(colors=256, method=Image.Quantize.FASTOCTREE,
                                                  dither=Image.Dither.NONE)
    row.save(path, optimize=True)


def compare(viewer: list[dict], precheck: list[dict]) -> dict:
    """Did the viewer run reproduce the pre-check? Same code path, so it should be bit-identical."""
    diff = max(float(np.abs(a["qpos"] - b["qpos"]).max()) for a, b in zip(viewer, precheck, strict=True))
    flags = [[(a["standing"], a["unstable"]) for a in run] for run in (viewer, precheck)]
    return {"max_abs_qpos_diff": diff, "identical": diff == 0.0, "same_standing_flags": flags[0] == flags[1]}


def sidecar(args, posture: str, search: tuple[int, int, list[dict], bool], states: list[dict], start: dict,
            rec: TrialRecord, criteria) -> dict:
    seed, tried, precheck, found = search
    return {
        "checkpoint": shown_path(args.checkpoint_path),
        "checkpoint_sha256": file_sha256(args.checkpoint_path),
        "controller": CONTROLLER,
        "posture": posture,
        "seed": seed,
        "seed_search": {"first_seed": args.seed, "seeds_tried": tried, "found": found}
        if args.find_success else None,
        "image": f"{stem(posture, args.slope_deg)}.png",
        "times": [st["t"] for st in states],
        "frames": [{"t": st["t"], "base_height": round(st["base_height"], 4),
                    "uprightness": round(st["uprightness"], 4), "standing": st["standing"], "unstable": st["unstable"]}
                   for st in states],
        "success": succeeded(rec, criteria),
        "unstable_reset": not bool(rec.valid.all()),
        "success_rule": {"standing": {"base_height_min_m": criteria.stand_base_height,
                                      "uprightness_min": criteria.stand_uprightness},
                         "fallen_base_height_below_m": criteria.fallen_base_height,
                         "rule": "stood, never fallen afterwards, no unstable reset (every control step)",
                         "source": "training/sim/trials.py: success"},
        "start_qpos": [round(float(v), 6) for v in start["qpos"]],
        "conditions": "viewer env (make_live_env): nominal physics, no pushes, no timeouts, "
                      + (f"a {args.slope_deg:g} deg slope rising towards heading {args.slope_heading:g} deg"
                         if args.slope_deg else "flat ground"),
        "terrain": {"slope_deg": args.slope_deg, "heading_deg": args.slope_heading},
        "reproduces_precheck": compare(states, precheck),
    }


# -- main -----------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", help="policy.pt file or run directory (default: assets/policy/policy.pt)")
    p.add_argument("--postures", type=parse_list, default=list(POSTURES), help="comma-separated fallen postures")
    p.add_argument("--times", type=parse_times, default=list(TIMES), help="sim times (s) of the frames")
    p.add_argument("--seed", type=int, default=0, help="seed of the start pose's draw")
    p.add_argument("--find-success", type=int, default=0, metavar="N",
                   help="try seeds seed..seed+N-1 without a browser first; keep the first that succeeds")
    p.add_argument("--slope-deg", type=lambda v: terrain_range(float(v)), default=0.0,
                   help="tilt the ground first (the World tab's Slope, 0-20 deg); default flat")
    p.add_argument("--slope-heading", type=float, default=90.0,
                   help="direction (deg) in which the slope rises, as the World tab's Slope heading (default 90)")
    p.add_argument("--frame-px", type=int, default=FRAME_PX)
    p.add_argument("--out", type=Path, default=OUT)
    return p


def precheck_all(args) -> tuple[list[int], dict[str, tuple[int, int, list[dict], bool]]]:
    """Frame steps and seeds per posture from a browser-less SimCore: cheap, and the reference the viewer run
    must reproduce."""
    from fallrec.app.sim_core import SimCore

    core = SimCore(checkpoint=args.checkpoint_path)
    try:
        steps = step_counts(args.times, core.env.step_dt)
        terrain = (args.slope_deg, args.slope_heading)
        return steps, {p: find_seed(core, p, args.seed, args.find_success, steps, terrain) for p in args.postures}
    finally:
        core.close()


def open_viewer(checkpoint: Path):
    from fallrec.app.viewer import ViewerApp

    app = ViewerApp(host="127.0.0.1", port=0, checkpoint=str(checkpoint))
    in_sim(app.sim, lambda: app.sim.set_paused(True))  # nothing to watch yet: leave the cores to others
    if app.core.policy is None or app.core.policy.source != str(checkpoint):  # the viewer fell back
        app.close()
        raise SystemExit(f"the viewer could not load {checkpoint}")
    return app


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    from playwright.sync_api import sync_playwright

    from fallrec.app.controllers import resolve_checkpoint
    from fallrec.app.sim_core import DEFAULT_CHECKPOINT, START_POSES

    unknown = [p for p in args.postures if p not in START_POSES]
    if unknown:
        raise SystemExit(f"unknown postures {unknown}; the viewer has {', '.join(START_POSES)}")
    args.checkpoint_path = resolve_checkpoint(args.checkpoint or DEFAULT_CHECKPOINT)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    steps, chosen = precheck_all(args)
    print(f"pre-check done in {time.perf_counter() - t0:.1f} s")
    app = open_viewer(args.checkpoint_path)
    counter = FrameCounter(app)
    try:
        with sync_playwright() as pw:
            browser, page = open_page(pw, app.url)
            for posture in args.postures:
                t1 = time.perf_counter()
                name = stem(posture, args.slope_deg)
                shots, states, start, rec = record_posture(app, page, counter, posture, chosen[posture][0], steps,
                                                           (args.slope_deg, args.slope_heading))
                write_png(args.out / f"{name}.png", shots, states, args.frame_px)
                meta = sidecar(args, posture, chosen[posture], states, start, rec, app.core.env.criteria)
                (args.out / f"{name}.json").write_text(json.dumps(meta, indent=2) + "\n")
                print(f"{posture}: seed {meta['seed']}, success: {meta['success']}, "
                      f"{time.perf_counter() - t1:.1f} s -> {args.out / f'{name}.png'}")
            browser.close()
    finally:
        app.close()
    print(f"total {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
