"""The browser HMI on viser: select an entry, see the reachable exits, pick one, watch the drive.

The viser world frame is the left endoscope camera's optical frame (x right, y down, z forward,
metres), so the browser's first view is the endoscope's view. The GUI layer holds no math: the
callbacks read the event, call ``app.selection`` and ``app.planner``, and write handles. State
shared by the browser tabs lives on ``SupervisorApp`` behind one lock; scene nodes and GUI
controls are server-wide, so every tab shows the same state, including tabs opened later.
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import viser
import viser.transforms as vtf
from viser.extras import ViserUrdf

from app import ik, selection
from app.assets import asset
from app.meshes import needle_mesh
from app.planner import (
    DrivePlan,
    ExitMap,
    NeedleSpec,
    PlannerWorker,
    confirm_exits,
    plan_drive,
    plan_exit_map,
    plan_retreat,
)
from app.scene import SurgicalScene

HELP = (
    "**Click** the tissue or **shift + drag** a box to set the needle entry. "
    "Then **click a marker** to choose the exit: the drive runs."
)
MARKER_RADIUS = 0.0005  # m
EXIT_SNAP = 0.004  # m: a click this close to a viable exit marker selects it
ON_MARKER = 0.0012  # m: a click this close to a non-viable marker is a click on it
DISPLAY_STEP = 3  # every third pixel row and column of the stereo cloud goes to the browser
# Points just cover their spacing at 80 mm (z / f = 0.09 mm a pixel, 0.27 mm every third): larger
# ones overlap, and a software-rendered browser pays for every overlapping fragment.
POINT_SIZE = 0.0003  # m
BLUE = (40, 110, 255)
ENTRY_COLOR = (255, 220, 40)
NONVIABLE_COLOR = (150, 150, 150)
NONVIABLE = "none"  # the marker group of exits no arm can reach
MAX_YAW = 720  # candidate exits: beyond this the markers overlap and planning slows


LEGEND = (
    "Exit markers: **spheres** are psm1's, **diamonds** psm2's; **magenta** = some joint comes "
    "close to its limit during the drive, **green** = every joint keeps a wide margin (score "
    "0.33 or more). The labels mark each arm's best exit."
)
SCORE_GREEN = 0.33  # a drive whose worst joint keeps a third of its half-range is comfortable


def score_colors(score: np.ndarray) -> np.ndarray:
    """Marker colours (K, 3) uint8 from scores in [0, 1]: magenta (0) to green (>= 0.33)."""
    s = np.clip(np.asarray(score, dtype=float) / SCORE_GREEN, 0, 1)[:, None]
    tight, roomy = np.array([230, 40, 200]), np.array([40, 230, 90])
    return ((1 - s) * tight + s * roomy).astype(np.uint8)


class SessionLog:
    """Appends one JSON object per line (``event``, unix time ``t``, fields), flushed and fsynced.

    Opening fails at once (OSError) on a bad path; a later write error is reported through
    ``on_error`` once and the log goes on trying, so the station keeps working.
    """

    def __init__(self, path: Path | None, on_error=None) -> None:
        self.path = path
        self.on_error = on_error
        self._lock = threading.Lock()
        self._file = None
        self._failed = False
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(path, "a", encoding="utf-8")

    def write(self, event: str, **fields: Any) -> None:
        line = json.dumps({"event": event, "t": time.time(), **fields}, default=_jsonable)
        with self._lock:
            if self._file is None:
                return
            try:
                self._file.write(line + "\n")
                self._file.flush()
                os.fsync(self._file.fileno())
            except OSError as exc:
                if not self._failed and self.on_error is not None:
                    self.on_error(exc)
                self._failed = True

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value)}")


@dataclass(frozen=True)
class PlanRequest:
    generation: int
    entry: np.ndarray
    normal: np.ndarray
    needle: NeedleSpec
    n_yaw: int
    arms: tuple[str, ...]


class SupervisorApp:
    """The supervisor's station: owns the UI handles, the shared state and the drive runner.

    Public handlers (``handle_click``, ``handle_rect_select``, ``handle_marker_click``,
    ``select_exit``, ``execute``, ``pause``, ``reset``) are what viser's callbacks call, and what
    the headless tests call with synthetic events.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        scene: SurgicalScene | None = None,
        *,
        session_log: Path | None = None,
    ) -> None:
        self.server = server
        self.scene = scene if scene is not None else SurgicalScene()
        self.log = SessionLog(
            session_log,
            on_error=lambda exc: self._notify(
                None, "Session log failing", f"cannot write {session_log}: {exc}", "error"
            ),
        )
        self.camera = self.scene.camera
        self.arms = dict(self.scene.arms)
        self._lock = threading.RLock()
        self.messages: list[tuple[str, str]] = []  # (level, text), newest last, for auditing
        self.generation = 0
        self.entry: np.ndarray | None = None
        self.normal: np.ndarray | None = None
        self.exit_map: ExitMap | None = None
        self._plans: dict[int, DrivePlan] = {}  # confirmed drives of the map, by exit index
        self.chosen: int | None = None
        self.plan: DrivePlan | None = None
        self.plan_done = False
        self.drive_done = threading.Event()
        self.q = {name: self.scene.home_q(name) for name in self.arms}
        self.needle_arm = "psm1"
        self._runner: threading.Thread | None = None
        self._stop_drive = threading.Event()
        self._paused = threading.Event()
        self._needle_key: tuple[float, ...] | None = None

        self.worker = PlannerWorker(self._plan, self._on_exit_map, self._on_plan_error)
        self._build_gui()
        self._build_scene()
        server.scene.on_click()(self.handle_click)
        server.scene.on_rect_select(modifier="shift")(self.handle_rect_select)
        server.on_client_connect(self._on_connect)
        self._set_status("Ready. " + HELP)

    # -- construction ----------------------------------------------------------------------------

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="medium", show_share_button=False)
        self.help_md = gui.add_markdown(HELP)
        with gui.add_folder("Legend", expand_by_default=False):
            self.legend_md = gui.add_markdown(LEGEND)
        self.status_md = gui.add_markdown("")
        with gui.add_folder("Needle"):
            needle = NeedleSpec()
            self.radius_mm = gui.add_slider("Radius (mm)", 4.0, 25.0, 0.5, needle.radius * 1e3)
            self.height_pct = gui.add_slider(
                "Height (% of r)", 20.0, 90.0, 5.0, needle.height_fraction * 100
            )
            self.n_yaw = gui.add_slider("Yaw samples", 12, 360, 12, 72)
            self.arm_choice = gui.add_dropdown("Arm", ["auto", *self.arms], initial_value="auto")
            self.show_nonviable = gui.add_checkbox("Show non-viable", False)
        with gui.add_folder("Drive"):
            self.auto_execute = gui.add_checkbox("Execute on exit pick", True)
            self.speed = gui.add_slider("Playback speed (x)", 0.25, 10.0, 0.25, 1.0)
            self.execute_btn = gui.add_button("Execute", disabled=True, icon=viser.Icon.PLAYER_PLAY)
            self.pause_btn = gui.add_button("Pause", disabled=True, icon=viser.Icon.PLAYER_PAUSE)
            self.reset_btn = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.progress = gui.add_progress_bar(0.0)
            self.plot = gui.add_uplot(
                data=(np.zeros(2), *np.zeros((6, 2))),
                series=(
                    viser.uplot.Series(label="t (s)"),
                    *[
                        viser.uplot.Series(label=name.replace("outer_", ""), stroke=c, width=1.5)
                        for name, c in zip(
                            ik.JOINT_NAMES,
                            ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4"),
                            strict=True,
                        )
                    ],
                ),
                title="Joints over their range (0 and 1 are the limits)",
                scales={"y": viser.uplot.Scale(range=(-0.05, 1.05))},
                aspect=1.6,
                visible=False,
            )
        with gui.add_folder("View"):
            self.reset_view_btn = gui.add_button("Reset view", icon=viser.Icon.CAMERA)
            self.rerender_btn = gui.add_button("Re-render", icon=viser.Icon.PHOTO)

        for handle in (self.radius_mm, self.height_pct, self.n_yaw, self.arm_choice):
            handle.on_update(lambda _: self._on_settings())
        self.show_nonviable.on_update(lambda _: self._draw_exit_map())
        self.execute_btn.on_click(lambda _: self.execute())
        self.pause_btn.on_click(lambda _: self.pause())
        self.reset_btn.on_click(lambda _: self.reset())
        self.reset_view_btn.on_click(lambda ev: self.reset_view(ev.client))
        self.rerender_btn.on_click(lambda _: self.rerender(background=True))

    def _build_scene(self) -> None:
        s = self.server.scene
        s.set_up_direction("-y")
        # An endoscope's light is coaxial with its lens: it casts no shadows the surgeon sees, and
        # shadow maps cost a software-rendered browser ~60 ms a frame.
        s.configure_default_lights(enabled=True, cast_shadow=False)
        cam = self.camera
        ic = self.server.initial_camera
        # The endoscope's pose and vertical FOV: x right, y down, z forward at the origin.
        ic.position = (0.0, 0.0, 0.0)
        ic.look_at = (0.0, 0.0, 0.08)
        ic.up = (0.0, -1.0, 0.0)
        ic.fov = cam.vfov
        ic.near = 0.002
        ic.far = 5.0
        s.add_camera_frustum(
            "/endoscope", fov=cam.vfov, aspect=cam.width / cam.height, scale=0.006,
            color=(90, 90, 110), thickness=0.0003,
        )  # fmt: skip
        self.cloud_handle = None
        self.rerender(background=False)
        self.urdfs: dict[str, ViserUrdf] = {}
        for name, T in self.arms.items():
            base = s.add_frame(f"/{name}", show_axes=False)
            base.wxyz = vtf.SO3.from_matrix(T[:3, :3]).wxyz
            base.position = T[:3, 3]
            self.urdfs[name] = ViserUrdf(
                self.server, asset("urdf", "psm.urdf"), root_node_name=f"/{name}"
            )
            self._show_arm(name, self.q[name])
        self.needle_node = None
        self._draw_needle(self._held_needle_pose())
        self._build_markers()

    # -- viser callbacks ----------------------------------------------------------------------------

    def _on_connect(self, client: viser.ClientHandle) -> None:
        self.reset_view(client)

    def handle_click(self, event: viser.SceneClickEvent) -> None:
        """A plain click: select the exit near it if an exit map is up, else pick an entry."""
        try:
            origin = np.asarray(event.ray_origin, dtype=float)
            direction = np.asarray(event.ray_direction, dtype=float)
            if origin.shape != (3,) or direction.shape != (3,):
                raise ValueError("malformed click")
            if not (np.all(np.isfinite(origin)) and np.all(np.isfinite(direction))):
                raise ValueError("non-finite click")
            if np.linalg.norm(direction) < 1e-12:
                raise ValueError("zero ray direction")
        except (TypeError, ValueError):
            self._notify(event.client, "Ignored a click", "The browser sent an invalid pointer "
                         "ray (NaN or empty). Click the tissue again.", "error")  # fmt: skip
            return
        direction = direction / np.linalg.norm(direction)
        with self._lock:
            exit_map, chosen = self.exit_map, self.chosen
        if exit_map is not None and chosen is not None:
            # viser reports a marker click to the scene's click handler too: the chosen exit's
            # own click (or a repeat of it) is not a new entry.
            k, dist = selection.nearest_to_ray(exit_map.exit_points[[chosen]], origin, direction)
            if k is not None and dist <= EXIT_SNAP:
                return
        if exit_map is not None and chosen is None:
            # On a grey marker: say it is not viable; near coloured ones: snap to the nearest.
            k, dist = selection.nearest_to_ray(exit_map.exit_points, origin, direction)
            shown = bool(self.show_nonviable.value)
            if k is not None and shown and not exit_map.viable[k] and dist <= ON_MARKER:
                self.select_exit(k, client=event.client)
                return
            viable = np.flatnonzero(exit_map.viable)
            k, dist = selection.nearest_to_ray(exit_map.exit_points[viable], origin, direction)
            if k is not None and dist <= EXIT_SNAP:
                self.select_exit(int(viable[k]), client=event.client)
                return
        with self._lock:
            cloud = self._cloud_points
        k, dist = selection.nearest_to_ray(cloud, origin, direction)
        if k is None or dist > selection.PICK_RADIUS:
            self._notify(event.client, "Nothing under the pointer",
                         "That click hit no tissue. Click on the point cloud, or shift + drag a "
                         "box over it.", "warning")  # fmt: skip
            return
        try:
            patch = selection.patch_around(cloud, cloud[k])
            entry, normal = selection.fit_entry(patch)
        except selection.SelectionError as exc:
            self._notify(event.client, "Cannot use that spot", str(exc), "warning")
            return
        self.set_entry(entry, normal, client=event.client)

    def handle_rect_select(self, event: viser.SceneRectSelectEvent) -> None:
        """A shift + drag box: the cloud points inside it give the entry and the normal."""
        try:
            camera = selection.ViewCamera.from_client(event.client, fallback=self.camera)
            lo = np.asarray(event.screen_min, dtype=float)
            hi = np.asarray(event.screen_max, dtype=float)
            with self._lock:
                cloud = self._cloud_points
            inside = selection.points_in_box(cloud, camera, lo, hi)
            entry, normal = selection.fit_entry(cloud[inside])
        except (TypeError, ValueError, ZeroDivisionError) as exc:
            self._notify(event.client, "Box selection not used", f"{exc}", "warning")
            return
        self.set_entry(entry, normal, client=event.client)

    def handle_marker_click(self, event: Any) -> None:
        """A click on an exit marker: its instance index is the exit's index in the map."""
        i = event.instance_index
        if i is not None:
            self.select_exit(int(i), client=event.client)

    # -- the flow ----------------------------------------------------------------------------------

    def needle(self) -> NeedleSpec:
        return replace(
            NeedleSpec(),
            radius=float(self.radius_mm.value) * 1e-3,
            height_fraction=float(self.height_pct.value) / 100.0,
        )

    def set_entry(self, entry: np.ndarray, normal: np.ndarray, *, client: Any = None) -> None:
        """A new entry: cancels any planned or running drive and plans its exit map."""
        self._cancel_drive()
        with self._lock:
            self.entry, self.normal = np.asarray(entry, float), np.asarray(normal, float)
            self.exit_map, self.chosen, self.plan, self.plan_done = None, None, None, False
            self.log.write("entry", point=self.entry, normal=self.normal)
            self._draw_entry()
            self._clear_exits()
            self.plot.visible = False
        self._replan()

    def _on_settings(self) -> None:
        """A needle or planning setting changed: swap the held needle and replan."""
        with self._lock:
            driving = self.chosen is not None
        if not driving:
            try:
                needle = self.needle()
            except ValueError as exc:
                self._notify(None, "Settings rejected", str(exc), "error")
                return
            self.scene.set_needle(needle)
            self._draw_needle(self._held_needle_pose())
        self._replan()

    def _replan(self) -> None:
        """Plans the current entry's exit map again (new entry or new settings); the old map
        stops being clickable at once."""
        with self._lock:
            if self.entry is None or self.chosen is not None:
                return
            arms = tuple(self.arms) if self.arm_choice.value == "auto" else (self.arm_choice.value,)
            try:
                needle = self.needle()
                n_yaw = _bounded_int(self.n_yaw.value, 1, MAX_YAW, "yaw samples")
            except ValueError as exc:
                self._notify(None, "Settings rejected", str(exc), "error")
                return
            self.generation += 1
            self.exit_map = None
            request = PlanRequest(self.generation, self.entry, self.normal, needle, n_yaw, arms)
            self._clear_exits()
            self._set_status(
                f"Planning exits for the entry at {_mm(request.entry)} mm... ({len(arms)} arm(s))"
            )
        self.worker.submit(request)

    def _plan(self, request: PlanRequest) -> ExitMap:
        arms = {name: self.arms[name] for name in request.arms}
        return plan_exit_map(
            request.entry, request.normal, arms, request.needle, n_yaw=request.n_yaw
        )

    def _on_plan_error(self, request: PlanRequest, exc: BaseException) -> None:
        with self._lock:
            if request.generation != self.generation:
                return
            self._notify(None, "Planning failed", str(exc), "error")
            self._set_status(f"Planning failed: {exc}")

    def _on_exit_map(self, request: PlanRequest, exit_map: ExitMap) -> None:
        # Under the lock: a new entry or a Reset cannot slip in between the check and the
        # drawing, so a superseded map is never drawn, logged or made clickable.
        with self._lock:
            if request.generation != self.generation or self.chosen is not None:
                return
            self.exit_map, self._plans = exit_map, {}
            self._draw_exit_map()
            self._set_status(self._map_status(exit_map) + " Checking the approaches...")
            q_start = {arm: self.q[arm].copy() for arm in request.arms}
        # Then, off the lock, the whole motion of every viable exit, approach included, from
        # where each arm is now: markers whose approach is blocked go away.
        t0 = time.perf_counter()
        arms = {name: self.arms[name] for name in request.arms}
        confirmed, plans = confirm_exits(exit_map, arms, q_start)
        confirm_ms = (time.perf_counter() - t0) * 1e3
        with self._lock:
            if request.generation != self.generation or self.chosen is not None:
                return
            if not all(np.array_equal(q_start[a], self.q[a]) for a in q_start):
                plans = {}  # an arm moved meanwhile: plan again at pick time
            self.exit_map, self._plans = confirmed, plans
            self.log.write(
                "exit_map", exits=confirmed.to_json()["exits"], ms=confirmed.ms,
                counts=confirmed.counts(), confirm_ms=confirm_ms,
            )  # fmt: skip
            if (
                not np.array_equal(confirmed.viable, exit_map.viable)
                or confirmed.arm != exit_map.arm
            ):
                self._draw_exit_map()
            n = int(confirmed.viable.sum())
            self._set_status(
                self._map_status(confirmed)
                + f" Approaches checked in {confirm_ms:.0f} ms."
                + (" Click a marker to drive." if n else "")
            )
            if n == 0:
                others = [a for a in self.arms if a not in request.arms]
                hint = f", or set Arm to {' / '.join(others)}" if others else ""
                self._notify(None, "No viable exit from this entry",
                             "No arm can drive the needle from here within its joint limits. Try "
                             f"a lower or higher needle height, another radius{hint}, or another "
                             "entry.", "warning")  # fmt: skip

    @staticmethod
    def _map_status(exit_map: ExitMap) -> str:
        n = int(exit_map.viable.sum())
        counts = ", ".join(f"{arm}: {c}" for arm, c in exit_map.counts().items())
        return (
            f"Entry {_mm(exit_map.entry)} mm: {n} of {len(exit_map.yaw)} exits viable "
            f"({counts}); planned in {exit_map.ms:.1f} ms."
        )

    def select_exit(self, k: int, *, client: Any = None) -> DrivePlan | None:
        """Chooses exit ``k`` of the current map: plans its drive and, if set, executes it.

        Refused while another exit is chosen (another tab, a double click): one drive per entry.
        """
        with self._lock:
            exit_map = self.exit_map
            if self.chosen is not None:
                self._notify(client, "An exit is already chosen",
                             "Its drive is planned or running. Set a new entry or press Reset "
                             "to choose again.", "warning")  # fmt: skip
                return None
            if exit_map is None or not 0 <= k < len(exit_map.yaw):
                self._notify(client, "No exit map", "Set an entry point first.", "warning")
                return None
            if not exit_map.viable[k]:
                self._notify(client, "That exit is not reachable",
                             "No arm can drive the needle to it within its joint limits. Choose "
                             "one of the coloured markers.", "warning")  # fmt: skip
                return None
            arm = exit_map.arm[k]
            plan = self._plans.get(k)
            if plan is None or not np.array_equal(plan.q[0], self.q[arm]):
                plan = plan_drive(
                    exit_map.entry, exit_map.exit_points[k], exit_map.normal, self.arms[arm],
                    exit_map.needle, arm=arm, q_start=self.q[arm],
                )  # fmt: skip
            if not plan.ok:
                self._notify(client, "Drive not feasible", plan.reason, "error")
                return None
            self.chosen, self.plan, self.plan_done = k, plan, False
            # A fresh needle is loaded into the driving arm (hand-offs are not modelled).
            self.needle_arm = arm
            self.scene.set_needle(plan.needle)
            self.log.write("exit", point=plan.exit_point, arm=arm)
            self._draw_chosen(plan)
            self._set_status(
                f"Exit chosen ({arm}, score {plan.score:.2f}); drive of {plan.duration:.1f} s "
                "planned."
            )
            if self.auto_execute.value:
                self.execute()
            else:
                self.execute_btn.disabled = False
        return plan

    # -- drive execution ---------------------------------------------------------------------------

    def execute(self) -> None:
        """Runs the chosen drive in real time (times the playback speed) on a thread; while one
        is paused, resumes it."""
        with self._lock:
            plan = self.plan
            if plan is None or self.plan_done:
                self._notify(None, "Nothing to execute",
                             "Choose an exit first." if plan is None else
                             "That drive is done. Set a new entry.", "warning")  # fmt: skip
                return
            if self._runner is not None and self._runner.is_alive():
                self._resume()
                return
            self._stop_drive.clear()
            self._paused.clear()
            self.drive_done.clear()
            self._runner = threading.Thread(
                target=self._run_drive, args=(plan, self.generation), daemon=True, name="drive"
            )
            self.execute_btn.disabled = True
            self.pause_btn.disabled = False
            self.pause_btn.label = "Pause"
            self._runner.start()  # inside the lock: a second call sees it alive

    def pause(self) -> None:
        """Pauses a running drive, or resumes a paused one."""
        with self._lock:
            runner = self._runner
            if runner is None or not runner.is_alive():
                return
            if self._paused.is_set():
                self._resume()
            else:
                self._paused.set()
                self.pause_btn.label = "Resume"
                self._set_status("Drive paused. Press Resume to go on, or Reset.")

    def _resume(self) -> None:
        self._paused.clear()
        self.pause_btn.label = "Pause"
        self._set_status("Driving...")

    def _play(self, t: np.ndarray, show, generation: int) -> bool:
        """Steps ``show(i)`` through samples timed ``t`` in real time times the playback speed;
        False if stopped or superseded before the end."""
        sim_t, last, n = 0.0, time.perf_counter(), len(t)
        i = 0
        while i < n - 1:
            if self._stop_drive.is_set() or generation != self.generation:
                return False
            now = time.perf_counter()
            dt, last = now - last, now
            if not self._paused.is_set():
                sim_t += dt * _bounded_float(self.speed.value, 0.25, 10.0, 1.0)
            i = max(min(int(np.searchsorted(t, sim_t, side="right")) - 1, n - 1), 0)
            show(i)
            time.sleep(1 / 30)
        show(n - 1)
        return True

    def _run_drive(self, plan: DrivePlan, generation: int) -> None:
        try:
            self._set_status("Driving...")
            if not self._play(plan.t, lambda i: self._show_drive_sample(plan, i), generation):
                return
            with self._lock:
                if generation != self.generation:
                    return
                self.plan_done = True
                self.log.write("drive_done", arm=plan.arm, needle_tip_path=plan.needle_tip)
            # The needle stays in the tissue; the gripper lets go and goes home.
            home = self.scene.home_q(plan.arm)
            retreat = plan_retreat(plan.q[-1], home, plan.normal, self.arms[plan.arm])
            self._set_status("Drive done; the gripper releases the needle and backs away...")
            self._play(
                retreat.t, lambda i: self._show_arm_sample(plan.arm, retreat.q[i]), generation
            )
            self._set_status(
                f"Drive done: the needle entered at {_mm(plan.entry)} mm and left at "
                f"{_mm(plan.exit_point)} mm. Press Re-render to see it in the cloud."
            )
            self.drive_done.set()
        except Exception as exc:  # a drive must never die silently
            self._notify(None, "Drive stopped", f"{type(exc).__name__}: {exc}", "error")
            self._set_status(f"Drive stopped by an error: {exc}. Press Reset.")
        finally:
            self.pause_btn.disabled = True
            self.pause_btn.label = "Pause"

    def _show_drive_sample(self, plan: DrivePlan, i: int) -> None:
        with self.server.atomic():
            self._show_arm(plan.arm, plan.q[i])
            self._draw_needle(plan.Ts_cam_needle[i])
            self.progress.value = float(100.0 * plan.t[i] / plan.t[-1]) if plan.t[-1] > 0 else 100.0
        self.scene.set_joint_positions(plan.arm, plan.q[i])
        self.scene.set_needle_pose(plan.Ts_cam_needle[i])
        with self._lock:
            self.q[plan.arm] = plan.q[i].copy()  # where the arm is, should the drive stop here
        self.shown_sample = i

    def _show_arm_sample(self, arm: str, q: np.ndarray) -> None:
        self._show_arm(arm, q)
        self.scene.set_joint_positions(arm, q)
        with self._lock:
            self.q[arm] = q.copy()

    def _cancel_drive(self) -> None:
        self._stop_drive.set()
        self._paused.clear()
        with self._lock:
            runner = self._runner
        if runner is not None and runner is not threading.current_thread():
            runner.join(timeout=2.0)
        with self._lock:
            self._runner = None
            self.drive_done.clear()
        self.worker.cancel()
        self.execute_btn.disabled = True
        self.pause_btn.disabled = True
        self.pause_btn.label = "Pause"
        self.progress.value = 0.0

    def reset(self) -> None:
        """Stops any drive, sends the arms home with the needle in psm1, and clears the task."""
        self._cancel_drive()
        with self._lock:
            self.generation += 1
            self.entry = self.normal = self.exit_map = self.plan = None
            self.chosen = None
            self.q = {name: self.scene.home_q(name) for name in self.arms}
            self.needle_arm = "psm1"
            for name, q in self.q.items():
                self._show_arm(name, q)
                self.scene.set_joint_positions(name, q)
            self.scene.set_needle(self.needle())
            self.scene.attach_needle("psm1")
            self._draw_needle(self._held_needle_pose())
            self.entry_marker.visible = False
            self.entry_normal.visible = False
            self._clear_exits()
            self.plot.visible = False
            self._set_status("Reset. " + HELP)

    # -- view --------------------------------------------------------------------------------------

    def reset_view(self, client: viser.ClientHandle | None) -> None:
        """Puts a browser's camera back at the endoscope's pose and vertical FOV."""
        if client is None:
            return
        with client.atomic():
            client.camera.fov = self.camera.vfov
            client.camera.position = (0.0, 0.0, 0.0)
            client.camera.look_at = (0.0, 0.0, 0.08)  # the orbit centre: the task site
            client.camera.up_direction = (0.0, -1.0, 0.0)

    def rerender(self, *, background: bool = True) -> None:
        """Renders the stereo pair again and replaces the cloud (on a thread by default)."""

        def work() -> None:
            t0 = time.perf_counter()
            frame = self.scene.render_stereo()
            full = self.scene.point_cloud_with_pixels(render=frame)
            with self._lock:
                self._cloud_points, self._cloud_colors = full.points, full.colors
            cloud = full.decimate(DISPLAY_STEP)
            pts, cols = cloud.points.astype(np.float32), cloud.colors
            if self.cloud_handle is None:
                self.cloud_handle = self.server.scene.add_point_cloud(
                    "/cloud", pts, cols, point_size=POINT_SIZE,
                    precision="float32", point_shape="square", point_shading="flat",
                )  # fmt: skip
            else:
                self.cloud_handle.points = pts
                self.cloud_handle.colors = cols
            self.cloud_ms = (time.perf_counter() - t0) * 1e3

        if background:
            self.rerender_btn.disabled = True

            def run() -> None:
                try:
                    work()
                    self._set_status(f"Stereo cloud re-rendered in {self.cloud_ms:.0f} ms.")
                except Exception as exc:
                    self._notify(None, "Re-render failed", str(exc), "error")
                finally:
                    self.rerender_btn.disabled = False

            threading.Thread(target=run, daemon=True, name="rerender").start()
        else:
            work()

    # -- drawing -----------------------------------------------------------------------------------

    def _show_arm(self, name: str, q: np.ndarray) -> None:
        jaws = np.zeros(len(self.urdfs[name].get_actuated_joint_names()) - 6)
        self.urdfs[name].update_cfg(np.concatenate([q, jaws]))

    def _held_needle_pose(self) -> np.ndarray:
        arm = self.needle_arm
        return self.arms[arm] @ ik.forward(self.q[arm]) @ self.needle().T_tip_needle

    def _draw_needle(self, T_cam_needle: np.ndarray) -> None:
        needle = self.needle() if self.plan is None else self.plan.needle
        key = (needle.radius,)
        if self.needle_node is None or key != self._needle_key:
            if self.needle_node is not None:
                self.needle_node.remove()
            self.needle_node = self.server.scene.add_mesh_simple(
                "/needle", *_mesh_arrays(needle_mesh(needle.radius)),
                color=(215, 220, 230), material="standard",
            )  # fmt: skip
            self._needle_key = key
        self.needle_node.wxyz = vtf.SO3.from_matrix(T_cam_needle[:3, :3]).wxyz
        self.needle_node.position = T_cam_needle[:3, 3]

    def _build_markers(self) -> None:
        """Creates the entry, exit and drive markers once; drawing then only updates them.

        Re-creating nodes makes the browser build new meshes and materials each time, which
        costs a software-rendered client most of a second per entry.
        """
        s = self.server.scene
        self.entry_marker = s.add_icosphere(
            "/entry/marker", radius=MARKER_RADIUS * 1.3, color=ENTRY_COLOR, visible=False
        )
        self.entry_normal = s.add_line_segments(
            "/entry/normal", np.zeros((1, 2, 3)), ENTRY_COLOR, thickness=0.00025, visible=False
        )
        self.chosen_marker = s.add_icosphere(
            "/exits/chosen", radius=MARKER_RADIUS * 1.3, color=BLUE, visible=False
        )
        self.arc_node = s.add_line_segments(
            "/exits/arc", np.zeros((1, 2, 3)), BLUE, thickness=0.0003, visible=False
        )
        self.arm_labels = {
            arm: s.add_label(f"/exits/label_{arm}", arm, visible=False) for arm in self.arms
        }
        # One batched node per group: each arm's exits (its own shape) and the non-viable ones;
        # every node holds all K candidates, those of other groups shrunk to nothing, so the
        # instance index is the exit index.
        self.marker_groups = (*self.arms, NONVIABLE)
        self.marker_nodes: dict[str, Any] = {}

    def _draw_entry(self) -> None:
        entry, normal = self.entry, self.normal
        with self.server.atomic():
            self.entry_marker.position = entry
            self.entry_marker.visible = True
            self.entry_normal.points = np.array([[entry, entry + 0.006 * normal]], np.float32)
            self.entry_normal.visible = True

    def _clear_exits(self) -> None:
        with self.server.atomic():
            for node in self.marker_nodes.values():
                node.visible = False
            for node in (self.chosen_marker, self.arc_node, *self.arm_labels.values()):
                node.visible = False

    def _marker_node(self, group: str, k: int):
        """The batched marker node of a group for k exits, made anew only when k changes."""
        node = self.marker_nodes.get(group)
        if node is not None and len(node.batched_positions) == k:
            return node
        if node is not None:
            node.remove()
        i = self.marker_groups.index(group)
        shape = _marker_shape(0 if group == NONVIABLE else i)
        node = self.server.scene.add_batched_meshes_simple(
            f"/exits/markers_{group}", shape.vertices, shape.faces,
            batched_wxyzs=np.tile([1.0, 0, 0, 0], (k, 1)),
            batched_positions=np.zeros((k, 3), np.float32),
            batched_scales=np.zeros(k, np.float32),
            batched_colors=np.zeros((k, 3), np.uint8),
            batched_opacities=np.full(k, 0.35 if group == NONVIABLE else 1.0, np.float32),
            visible=False,
        )  # fmt: skip
        node.on_click(self.handle_marker_click)
        self.marker_nodes[group] = node
        return node

    def _draw_exit_map(self) -> None:
        with self._lock:
            exit_map, chosen = self.exit_map, self.chosen
        if exit_map is None or chosen is not None:
            return
        k = len(exit_map.yaw)
        viable = exit_map.viable
        arm_of = np.array([a or NONVIABLE for a in exit_map.arm], dtype=object)
        colors = score_colors(exit_map.score)
        colors[~viable] = NONVIABLE_COLOR
        points = exit_map.exit_points.astype(np.float32)
        with self.server.atomic():
            for group in self.marker_groups:
                mine = arm_of == group
                shown = mine & (group != NONVIABLE or bool(self.show_nonviable.value))
                node = self._marker_node(group, k)
                node.batched_positions = points
                node.batched_colors = colors
                size = MARKER_RADIUS * (0.7 if group == NONVIABLE else 1.0)
                node.batched_scales = np.where(shown, size, 1e-7).astype(np.float32)
                node.visible = bool(shown.any())
            for arm, label in self.arm_labels.items():
                mine = np.flatnonzero(arm_of == arm)
                label.visible = len(mine) > 0
                if len(mine):
                    best = mine[np.argmax(exit_map.score[mine])]
                    label.text = f"{arm} best {exit_map.score[best]:.2f}"
                    out = exit_map.exit_points[best] - exit_map.entry
                    label.position = exit_map.exit_points[best] + 0.002 * out / np.linalg.norm(out)

    def _draw_chosen(self, plan: DrivePlan) -> None:
        drive = plan.needle_tip[plan.phase == 1].astype(np.float32)
        self._clear_exits()
        with self.server.atomic():
            self.chosen_marker.position = plan.exit_point
            self.chosen_marker.visible = True
            self.arc_node.points = np.stack([drive[:-1], drive[1:]], axis=1)
            self.arc_node.visible = True
        lo, hi = ik.JOINT_LIMITS[:, 0], ik.JOINT_LIMITS[:, 1]
        normalised = (plan.q - lo) / (hi - lo)
        self.plot.data = (plan.t, *normalised.T)
        self.plot.visible = True

    # -- messages ----------------------------------------------------------------------------------

    def _set_status(self, text: str) -> None:
        self.status = text
        self.status_md.content = f"**Status:** {text}"

    def _notify(self, client: Any, title: str, body: str, level: str = "info") -> None:
        with self._lock:
            self.messages.append((level, f"{title}: {body}"))
        if level == "error":
            self.log.write("error", message=f"{title}: {body}")
        color = {"error": "red", "warning": "yellow"}.get(level, "blue")
        targets = (
            [client]
            if isinstance(client, viser.ClientHandle)
            else self.server.get_clients().values()
        )
        for c in list(targets):
            c.add_notification(title, body, auto_close_seconds=6.0, color=color)

    def close(self) -> None:
        self._cancel_drive()
        self.worker.close()
        self.log.close()


def _bounded_int(value: Any, lo: int, hi: int, name: str) -> int:
    """A GUI number as an int within [lo, hi]; ValueError naming it otherwise."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} should be a number but got {value!r}") from None
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ValueError(f"{name} should be within {lo}..{hi} but got {value!r}")
    return round(v)


def _bounded_float(value: Any, lo: float, hi: float, default: float) -> float:
    """A GUI number clipped into [lo, hi]; ``default`` for a non-number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return default
    return default if not math.isfinite(v) else min(max(v, lo), hi)


def _mm(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v * 1e3:.1f}" for v in p) + ")"


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    return mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32)


def _marker_shape(i: int):
    """Unit marker meshes, one per arm: a sphere, then a diamond (octahedron), then a cube."""
    import trimesh

    if i % 3 == 0:
        return trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    if i % 3 == 1:
        v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]) * 1.3
        f = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
        return trimesh.Trimesh(v, np.array(f))
    return trimesh.creation.box(extents=(1.6, 1.6, 1.6))


def create_app(
    *, host: str = "127.0.0.1", port: int = 8080, session_log: Path | None = None
) -> SupervisorApp:
    """Starts a viser server and the station on the built-in simulated scene.

    OSError for a busy port or an unusable session-log path; the server is stopped again on any
    failure.
    """
    if session_log is not None:  # fail on a bad log path before anything starts
        SessionLog(session_log).close()
    scene = SurgicalScene()
    server = viser.ViserServer(host=host, port=port, label="da Vinci needle-drive supervisor")
    if port and server.get_port() != port:
        server.stop()
        raise OSError(f"port {port} on {host} is already in use")
    try:
        return SupervisorApp(server, scene, session_log=session_log)
    except BaseException:
        server.stop()
        raise


def run(*, host: str, port: int, session_log: Path | None) -> int:
    """``python -m app serve``: serves until Ctrl-C."""
    print("Building the simulated scene (pybullet, stereo matching)...", flush=True)
    try:
        app = create_app(host=host, port=port, session_log=session_log)
    except OSError as exc:
        hint = "; stop whatever holds it or pass --port N" if "in use" in str(exc) else ""
        print(f"python -m app: error: {exc}{hint}", file=sys.stderr)
        return 1
    shown = "localhost" if host in ("127.0.0.1", "0.0.0.0") else host
    print(f"Supervisor ready: open http://{shown}:{app.server.get_port()}", flush=True)
    if session_log is not None:
        print(f"Session log: {session_log}", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        print("Stopping.")
    finally:
        app.close()
        app.server.stop()
    return 0


__all__ = ["SessionLog", "SupervisorApp", "create_app", "run", "score_colors"]
