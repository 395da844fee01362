"""The 2D operator model: a *model* of a human operator who navigates on 2D images only.

What it sees: the X-ray frame and a 2D roadmap (the pre-operative tree projected with the
calibrated C-arm, the route to the target drawn on it). What it does not have: registration,
3D lifting, depth. It reproduces what the VascularPilot3D paper observed of 2D navigation:

* **2D localization.** The tip (SA-UNet mask -> skeleton -> tracked endpoint, as the pilot) is
  placed on the roadmap at the nearest projected centerline point of the *whole* tree
  (:func:`vp3d.lifting.lift_tip_naive` without registration). Where another vessel crosses the
  route in the image (a false intersection) that point can belong to the wrong vessel.
* **Steering.** On the 2D route it advances ``c ~ U[advance_min_mm, advance_max_mm]`` (drawn
  per command from its seeded generator; the paper's c in [8, 12] mm). Within ``fork_zone_px``
  before a route fork it compares the tip's 2D direction (the wire skeleton's distal
  ``direction_px``) with the route's next branch on the roadmap and rolls ``roll_step_deg`` per
  loop, at most ``max_roll_steps`` times, until they agree within ``aim_deg``; then it pushes
  (also when the direction cannot be read). A push that does not move the tip in the image
  ``stuck_loops`` times in a row: pull back a little and roll one step (the wire is caught).
* **Late noticing.** When the localized tip leaves the 2D route the operator notices only
  ``notice_min_loops``..``notice_max_loops`` loops later (drawn per event), and only if the tip
  is still off the route then; until then it goes on advancing. Having noticed, it pulls back
  ``retract_mm`` per loop until the tip is on the 2D route again, ``back_off_px`` before
  the fork it left at, turns the wire
  (``retry_rolls_deg``, cycled per failed try at that fork) and pushes again without searching.
* **Tip not seen.** Hold one loop, then pull back (as the pilot), or push where it vanished
  while being pulled back (it was pulled out of the view).
* **Arrival.** It never says ``done``: the harness's judge ends the episode at the target (the
  person at the C-arm confirms arrival). Within one step of the target on the roadmap it
  advances the remaining 2D distance at the target's image scale (at least ``min_step_mm``); a
  tip past the target on the roadmap is pulled back that far at once (the target is marked).

``loop_log`` holds, per loop, what the model believed (localized node, on-route, rule), so an
experiment can compare it with ground truth (e.g. count loops misled by false intersections).
The model never sees ground truth; ``click_tip`` from the briefing picks the tip once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vp3d.interfaces import Frame
from vp3d.lifting import lift_tip_naive
from vp3d.methods import Action, Briefing
from vp3d.perception.endpoint import analyze_wire
from vp3d.perception.tracking import TipTracker, TrackerParams

__all__ = ["OperatorParams", "OperatorModel", "make_operator", "tip_direction_px",
           "bench_operator"]

_STEPS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


@dataclass(frozen=True)
class OperatorParams:
    """The model's choices (mm, px, deg, loops).

    ``advance_min_mm``/``advance_max_mm``: the push, drawn per command (the paper's c in
    [8, 12]); ``retract_mm``: pull-back per loop out of a wrong branch; ``roll_step_deg``: one
    rotation step at a fork; ``max_roll_steps``: steps per try before pushing anyway (the 2D
    image may not show which way the tip points); ``aim_deg``: 2D angle between the tip and the
    route's next branch taken as "pointing along it"; ``fork_zone_px``: steer when the next
    route fork is this close ahead along the 2D route (>= one push, ~12 mm x 3.5 px/mm);
    ``look_ahead_px``: 2D length of the route branch that gives its direction;
    ``direction_px``: distal wire skeleton length that gives the tip's 2D direction;
    ``notice_min_loops``/``notice_max_loops``: the delay (inclusive, drawn per event) before a
    wrong branch is noticed (the paper: 3-5 loops); ``retry_rolls_deg``: the turn after each
    failed try at a fork, cycled (first turn the tip around, then ~3/8 turn: the tries do
    not come back to an orientation that failed, which at two close forks 180 deg alone does);
    ``back_off_px``: out of a wrong branch, pull back until the tip shows this far before the
    fork it left the route at (a branch that leaves toward the viewer projects onto its
    parent, so "on the route" alone is not yet out of it); ``min_step_mm``: smallest
    final-approach push; ``stuck_px``/``stuck_loops``/``stuck_back_mm``: a tip that moved less than
    ``stuck_px`` after each of ``stuck_loops`` pushes in a row is caught: pull back this far and
    roll one step; ``lost_hold``/``lost_step_mm``: loops to
    hold with the tip lost, then pull back this far per loop (as the pilot), or push, when the
    tip vanished during a pull-back (the wire was pulled out of the view);
    ``border_px``: a wire end this close to the border is where the wire leaves the view."""

    advance_min_mm: float = 8.0
    advance_max_mm: float = 12.0
    retract_mm: float = 10.0
    roll_step_deg: float = 45.0
    max_roll_steps: int = 4
    aim_deg: float = 30.0
    fork_zone_px: float = 45.0
    look_ahead_px: float = 25.0
    direction_px: int = 12
    notice_min_loops: int = 3
    notice_max_loops: int = 5
    retry_rolls_deg: tuple[float, ...] = (180.0, 137.5)
    back_off_px: float = 15.0
    min_step_mm: float = 2.0
    stuck_px: float = 5.0
    stuck_loops: int = 2
    stuck_back_mm: float = 5.0
    lost_hold: int = 1
    lost_step_mm: float = 4.0
    border_px: float = 4.0

    def __post_init__(self) -> None:
        if not 0 < self.advance_min_mm <= self.advance_max_mm:
            raise ValueError("OperatorParams: need 0 < advance_min_mm <= advance_max_mm")
        if not 1 <= self.notice_min_loops <= self.notice_max_loops:
            raise ValueError("OperatorParams: need 1 <= notice_min_loops <= notice_max_loops")
        if not (self.retract_mm > 0 and self.roll_step_deg > 0 and self.max_roll_steps >= 0
                and 0 < self.aim_deg < 180 and self.fork_zone_px > 0 and self.look_ahead_px > 0
                and self.direction_px >= 2 and self.min_step_mm > 0 and self.lost_hold >= 0
                and self.lost_step_mm >= 0 and self.stuck_loops >= 1 and self.back_off_px >= 0
                and len(self.retry_rolls_deg) >= 1):
            raise ValueError("OperatorParams: a step, angle, zone or count is out of range")


def tip_direction_px(skeleton: NDArray[np.bool_], tip_px: NDArray[np.float64],
                     length_px: int) -> NDArray[np.float64] | None:
    """Unit 2D direction (u, v) the wire points at its tip: from the skeleton pixel(s)
    ``length_px`` steps back along the skeleton (breadth-first from the skeleton pixel nearest
    ``tip_px``) to the tip. None when the skeleton near the tip is shorter than 2 px."""
    rr, cc = np.nonzero(skeleton)
    if len(rr) == 0:
        return None
    k = int(np.argmin((cc - tip_px[0]) ** 2 + (rr - tip_px[1]) ** 2))
    start = (int(rr[k]), int(cc[k]))
    h, w = skeleton.shape
    seen, frontier, depth = {start}, [start], 0
    while frontier and depth < length_px:
        nxt = []
        for r, c in frontier:
            for dr, dc in _STEPS:
                q = (r + dr, c + dc)
                if 0 <= q[0] < h and 0 <= q[1] < w and skeleton[q] and q not in seen:
                    seen.add(q)
                    nxt.append(q)
        if not nxt:
            break
        frontier, depth = nxt, depth + 1
    if depth < 2:
        return None
    back = np.mean([(c, r) for r, c in frontier], axis=0)
    d = np.array([start[1], start[0]], float) - back
    n = float(np.linalg.norm(d))
    return d / n if n > 1e-9 else None


def _angle_deg(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    cos = float(np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


class OperatorModel:
    """The 2D operator model as a :class:`~vp3d.methods.Method` (see the module docstring).

    ``seed``: its generator (pushes and notice delays, one child each); ``segmenter``: anything
    with ``segment(image, roi_center_px) -> bool mask`` (default: the shipped SA-UNet
    :class:`~vp3d.perception.guidewire.GuidewireSegmenter`, built at the first frame)."""

    def __init__(self, seed: int, *, segmenter=None, params: OperatorParams = OperatorParams(),
                 tracker_params: TrackerParams | None = None, name: str = "operator"):
        self.seed, self.params, self.name = int(seed), params, name
        self.segmenter = segmenter
        # One push moves the tip up to ~12 mm, about 40 px: the pilot's wide gate.
        self.tracker_params = tracker_params or TrackerParams(gate_px=60.0, max_gate_px=150.0)
        self.loop_log: list[dict] = []

    # ------------------------------------------------------------------ Method
    def reset(self, briefing: Briefing) -> None:
        """Draw the 2D roadmap of this briefing and start a fresh episode."""
        self.briefing, tree = briefing, briefing.tree
        push, notice = np.random.SeedSequence(self.seed).spawn(2)
        self._rng_push = np.random.default_rng(push)
        self._rng_notice = np.random.default_rng(notice)
        self.tracker = TipTracker(self.tracker_params, choose=briefing.click_tip)
        target = int(tree.nearest_node(briefing.target_mm))
        self._target = target
        self.route = tree.path(tree.root, target)
        self._index = {int(n): i for i, n in enumerate(self.route.tolist())}
        uv = briefing.camera.project(tree.points_mm[self.route])
        self._route_uv = uv
        self._arc_px = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0),
                                                                       axis=1))])
        forks = np.flatnonzero(np.isin(self.route[:-1], tree.bifurcations))
        self._forks = forks
        self._fork_dirs = {int(i): self._branch_dir(int(i)) for i in forks}
        depth = float(briefing.camera.depth_mm(briefing.target_mm[None])[0])
        self._px_per_mm = float(briefing.camera.K[0, 0]) / max(depth, 1e-6)
        self._off_since: int | None = None
        self._notice_delay = 0
        self._retreating = False
        self._retreat_fork: int | None = None
        self._last_on_route = 0
        self._fork: int | None = None
        self._rolls_left = 0
        self._failures: dict[int, int] = {}
        self._lost = 0
        self._lost_pulling = False
        self._stuck = 0
        self._pushed_from: NDArray[np.float64] | None = None
        self._last_translate = 0.0
        self._loop = 0
        self.loop_log = []

    def act(self, frame: Frame) -> Action:
        """One loop: segment, track, localize on the 2D roadmap, decide."""
        t = [time.perf_counter()]
        if self.segmenter is None:
            from vp3d.perception.guidewire import GuidewireSegmenter

            self.segmenter = GuidewireSegmenter()
        roi = self.tracker.tip_px
        mask = self.segmenter.segment(frame.image, roi_center_px=roi)
        estimate = self.tracker.update(mask)
        if estimate.tip_px is None and roi is not None:
            mask = self.segmenter.segment(frame.image, roi_center_px=None)
            estimate = self.tracker.update(mask)
        t.append(time.perf_counter())
        tip = estimate.tip_px
        if tip is not None:
            h, w = frame.image.shape
            m = self.params.border_px
            if not (m <= tip[0] <= w - 1 - m and m <= tip[1] <= h - 1 - m):
                tip = None
        entry: dict = {"loop": self._loop, "status": estimate.status, "tip_px": None,
                       "node": None, "on_route": None, "distance_px": None}
        estimated = None
        if tip is None:
            translate, rotate, rule = self._lost_tip()
            t += [time.perf_counter()] * 2
        else:
            self._lost = 0
            loc = lift_tip_naive(tip, self.briefing.tree, frame.camera, None)
            t.append(time.perf_counter())
            skeleton = analyze_wire(mask, self.tracker_params.endpoint).skeleton
            direction = tip_direction_px(skeleton, tip, self.params.direction_px)
            on_route = loc.node in self._index
            if self._pushed_from is not None:
                moved = float(np.linalg.norm(tip - self._pushed_from))
                self._stuck = self._stuck + 1 if moved < self.params.stuck_px else 0
            entry.update(tip_px=[round(float(x), 2) for x in tip], node=int(loc.node),
                         on_route=bool(on_route), distance_px=round(loc.distance_px, 2))
            translate, rotate, rule = self._decide(int(loc.node), on_route, direction)
            estimated = tuple(float(x) for x in loc.point_mm)
            t.append(time.perf_counter())
        if translate != 0.0:
            self._last_translate = translate
        pushing = tip is not None and translate > 0 and rule in ("advance", "final approach")
        self._pushed_from = tip.copy() if pushing else None
        if not pushing:
            self._stuck = 0
        entry.update(rule=rule, translate_mm=round(translate, 4), rotate_deg=round(rotate, 4))
        self.loop_log.append(entry)
        self._loop += 1
        names = ("guidewire_tracking", "localization", "decision")
        timings = {n: round((b - a) * 1e3, 3) for n, a, b in zip(names, t[:-1], t[1:])}
        return Action(float(translate), float(rotate), done=False, estimated_tip_mm=estimated,
                      timings_ms=timings)

    # ------------------------------------------------------------------ decisions
    def _lost_tip(self) -> tuple[float, float, str]:
        if self._lost == 0:
            self._lost_pulling = self._last_translate < 0
        self._lost += 1
        if self._lost <= self.params.lost_hold:
            return 0.0, 0.0, "tip lost: hold"
        if self._lost_pulling:   # pulled out of the view: push it back in
            return self.params.lost_step_mm, 0.0, "tip lost: push back into view"
        return -self.params.lost_step_mm, 0.0, "tip lost: pull back"

    def _push(self) -> float:
        return float(self._rng_push.uniform(self.params.advance_min_mm,
                                            self.params.advance_max_mm))

    def _decide(self, node: int, on_route: bool, direction) -> tuple[float, float, str]:
        p = self.params
        if self._retreating:
            fork = self._retreat_fork
            behind = on_route and (fork is None or self._arc_px[self._index[node]]
                                   <= self._arc_px[fork] - p.back_off_px)
            if not behind:
                return -p.retract_mm, 0.0, "wrong branch: pull back"
            self._retreating = False
            if fork is not None:
                k = self._failures.get(fork, 0)
                self._failures[fork] = k + 1
                self._fork, self._rolls_left = fork, 0       # the retry pushes without searching
                roll = p.retry_rolls_deg[k % len(p.retry_rolls_deg)]
                return 0.0, roll, "back on route: turn the tip"
        if not on_route:
            tree = self.briefing.tree
            if tree.lowest_common_ancestor(node, self._target) == self._target:
                past_mm = (tree.path_length_mm(tree.path(self._target, node)))
                return -max(min(past_mm, p.retract_mm), p.min_step_mm), 0.0, "past the target"
            if self._off_since is None:
                self._off_since = self._loop
                self._notice_delay = int(self._rng_notice.integers(p.notice_min_loops,
                                                                   p.notice_max_loops + 1))
            if self._loop - self._off_since >= self._notice_delay:
                self._off_since, self._retreating = None, True
                self._retreat_fork = self._next_fork(self._last_on_route)
                return -p.retract_mm, 0.0, "wrong branch noticed: pull back"
            return self._push(), 0.0, "advance (off route, not yet noticed)"
        self._off_since = None
        i = self._last_on_route = self._index[node]
        fork = self._next_fork(i)
        if fork is not None and self._arc_px[fork] - self._arc_px[i] <= p.fork_zone_px:
            if fork != self._fork:
                self._fork, self._rolls_left = fork, p.max_roll_steps
            aimed = direction is None or _angle_deg(direction, self._fork_dirs[fork]) <= p.aim_deg
            if not aimed and self._rolls_left > 0:
                self._rolls_left -= 1
                return 0.0, p.roll_step_deg, "fork: roll toward the route"
        if self._stuck >= p.stuck_loops:
            self._stuck = 0
            return -p.stuck_back_mm, p.roll_step_deg, "stuck: pull back and turn"
        remaining_mm = (self._arc_px[-1] - self._arc_px[i]) / self._px_per_mm
        c = self._push()
        if remaining_mm < c:
            return max(remaining_mm, p.min_step_mm), 0.0, "final approach"
        return c, 0.0, "advance"

    def _next_fork(self, i: int) -> int | None:
        """Route index of the first route fork at or ahead of route index ``i`` (a tip just at
        the fork, within 3 px, still has it ahead)."""
        ahead = self._forks[self._arc_px[self._forks] >= self._arc_px[i] - 3.0]
        return int(ahead[0]) if len(ahead) else None

    def _branch_dir(self, i: int) -> NDArray[np.float64]:
        """2D direction of the route from its fork at route index ``i``, ``look_ahead_px``
        along it."""
        far = np.flatnonzero(self._arc_px >= self._arc_px[i] + self.params.look_ahead_px)
        j = int(far[0]) if len(far) else len(self.route) - 1
        return self._route_uv[j] - self._route_uv[i]


def make_operator(seed: int) -> OperatorModel:
    """The built-in ``operator`` method: the 2D operator model with default parameters and the
    shipped guidewire segmenter (loaded at the first frame)."""
    return OperatorModel(seed)


class _TruthMask:
    def __init__(self, world) -> None:
        self.world = world

    def segment(self, image, roi_center_px=None):
        return self.world.last_rendered.wire_mask


def bench_operator(task: int = 2, loops: int = 40) -> dict[str, dict[str, float | str]]:
    """``operator_loop_ms``: median compute of one :meth:`OperatorModel.act` in the kinematic
    world (the renderer's ground-truth wire mask instead of SA-UNet, so it times the model's own
    tracking, 2D localization and decision), after the ground-truth oracle has brought the tip
    onto the route in view."""
    from vp3d.phantoms import default_phantom
    from vp3d.sim import KinematicWorld
    from vp3d.sim.oracle import Oracle

    phantom = default_phantom()
    target = phantom.task(task).target
    world = KinematicWorld(phantom, task=task, seed=0)
    oracle = Oracle(phantom.tree, phantom.target_mm(target))
    w, h = world.camera.size_px
    for _ in range(150):
        u, v = world.camera.project(world.tip_mm[None])[0]
        if 40 <= u <= w - 41 and 40 <= v <= h - 41:
            break
        world.command(*oracle.act(world.tip_mm, world.tip_direction))
    method = OperatorModel(0, segmenter=_TruthMask(world))
    method.reset(Briefing(phantom.tree, world.camera, phantom.target_mm(target), target, 5.0,
                          loops, click_tip=None))
    times = []
    for _ in range(loops):
        frame = world.frame()
        t0 = time.perf_counter()
        action = method.act(frame)
        times.append((time.perf_counter() - t0) * 1e3)
        world.command(action.translate_mm, action.rotate_deg)
    return {"operator_loop_ms": {"value": round(float(np.median(times)), 3), "unit": "ms"}}
