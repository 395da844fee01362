"""The VascularPilot3D control loop (DESIGN §3): one frame in, one command out.

Per loop: 2D vessel segmentation (Otsu) -> 2D centerline; guidewire segmentation (SA-UNet,
in a region of interest around the last tip) -> skeleton -> tracked endpoint; RKHS 3D-2D
registration of the pre-operative tree to the 2D centerline, warm-started from the last loop;
lifting of the 2D tip onto the tree, as a Bayes filter over its nodes whose motion model is the
robot's own translation (:class:`~vp3d.tip_filter.TipFilter`; topology-constrained: the tip
moves along the lumen); the strategy (Algorithm 1 or
vp3d-plus) plans on the tree and answers one command.

Safe reactions: tip not found -> after ``lost_hold`` loops of holding, undo the last
translation a little (a tip retracted out of the view is advanced back, one pushed out of sight
is pulled back) and re-acquire; registration diverged -> hold (at most ``diverged_hold`` loops
in a row), keep the last good registration (the C-arm calibration until there is one), and
re-register from it next loop. The pilot gets only a :class:`~vp3d.methods.Briefing` and
frames: no ground truth.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vp3d.interfaces import Frame
from vp3d.lifting import LiftingParams, along_ambiguity_mm, lift_tip
from vp3d.methods import Action, Briefing
from vp3d.perception.tip_bend import BendParams, viewing_ray, visible_tip_direction
from vp3d.perception.tracking import TipTracker, TrackerParams
from vp3d.perception.vessels2d import VesselParams, segment_vessels
from vp3d.registration import register
from vp3d.registration.params import RegistrationParams
from vp3d.strategy import Observation, Strategy
from vp3d.tip_filter import FilterParams, TipFilter
from vp3d.tip_search import SearchParams, TipSearch, entry_direction_px, predict_tip_px

__all__ = ["PilotParams", "Pilot"]


@dataclass(frozen=True)
class PilotParams:
    """``nonrigid``: also solve the per-point deformation; ``max_travel_mm``: how far along the
    tree the tip may have moved in one loop (the lifting's topology constraint);
    ``lost_hold``: loops to hold still while the tip is lost before searching for it in steps
    of ``lost_retreat_mm``, at most ``lost_search_mm`` each way; ``history``: earlier tip
    estimates passed to the strategy;
    ``register_every``: re-register every k-th loop (1: every loop); ``diverged_hold``: loops
    to hold while registration diverges before going on with the last good pose;
    ``border_px``: a tracked end this close to the image border is not taken for the tip (the
    tip has left the field of view: treated as lost); ``search``: where the tip is looked for
    (:class:`~vp3d.tip_search.SearchParams`);
    ``registration``: the registration's parameters (the paper's, with a divergence threshold
    measured on rendered frames); ``tip_filter``: the lifting filter's parameters, None to lift
    frame by frame instead (:func:`~vp3d.lifting.lift_tip` from the last node, with
    ``max_travel_mm`` and the sign of the last command); ``lifting``: the frame-by-frame
    lifting's parameters (the filter uses them for a first frame);
    ``max_reach_ambiguity_mm``: the strategy may claim arrival only where a tip across the
    lumen at the target shows along the vessel by at most this much
    (:func:`~vp3d.lifting.along_ambiguity_mm` of the registered vessel ``reach_axis_mm``
    behind the target; half the paper's 5 mm r_th). Where the view foreshortens the vessel
    more, one frame cannot place the tip at the target (the right subclavian in LAO 60: about
    10 mm), so the pilot does not claim and the operator confirms arrival;
    ``tip_bend``: how the pilot reads where the angled tip points from the image
    (:attr:`Observation.tip_direction`, which vp3d-plus aims with before a fork; None: never)."""

    nonrigid: bool = False
    max_travel_mm: float = 25.0
    lost_hold: int = 1
    lost_retreat_mm: float = 4.0
    lost_search_mm: float = 16.0
    history: int = 8
    register_every: int = 1
    diverged_hold: int = 1
    border_px: float = 4.0
    search: SearchParams = SearchParams()
    # With the 2D centerline from real frames, vessels that overlap in the image merge and thin
    # ones vanish: at the true pose only 47-72 % of the projected nodes of the five task views
    # lie within 3 px of it (measured on rendered frames), so the divergence test asks for 40 %.
    registration: RegistrationParams = RegistrationParams(min_inlier_ratio=0.4)
    lifting: LiftingParams = LiftingParams()
    tip_filter: FilterParams | None = FilterParams()
    max_reach_ambiguity_mm: float = 2.5
    reach_axis_mm: float = 5.0
    tip_bend: BendParams | None = BendParams()

    def __post_init__(self) -> None:
        if not (self.max_travel_mm > 0 and self.lost_retreat_mm >= 0 and self.lost_hold >= 0
                and self.history >= 0 and self.register_every >= 1
                and self.max_reach_ambiguity_mm > 0 and self.reach_axis_mm > 0):
            raise ValueError("PilotParams: need max_travel_mm > 0, lost_retreat_mm >= 0, "
                             "lost_hold >= 0, history >= 0, register_every >= 1, "
                             "max_reach_ambiguity_mm > 0, reach_axis_mm > 0")


def _axis_behind(tree, target: int, axis_mm: float) -> int | None:
    """The node ``axis_mm`` of tree length behind ``target`` toward the entry (the target's
    first child when it is the root; None for a lone node): with the target, the vessel's axis
    there."""
    pts, parents = tree.points_mm, tree.parents
    behind, walked = target, 0.0
    while walked < axis_mm and parents[behind] >= 0:
        walked += float(np.linalg.norm(pts[behind] - pts[parents[behind]]))
        behind = int(parents[behind])
    if behind != target:
        return behind
    children = tree.children(target)
    return int(children[0]) if len(children) else None


class _Timer:
    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        """Add the time since the last lap to ``name`` (a module may run in several goes)."""
        t = time.perf_counter()
        self.ms[name] = round(self.ms.get(name, 0.0) + (t - self._t) * 1e3, 3)
        self._t = t


class Pilot:
    """VascularPilot3D as a :class:`~vp3d.methods.Method`.

    ``strategy``: Algorithm 1 (:class:`~vp3d.strategy.BackwardForward`) or vp3d-plus;
    ``segmenter``: anything with ``segment(image, roi_center_px) -> bool mask`` (the shipped
    SA-UNet :class:`~vp3d.perception.guidewire.GuidewireSegmenter` by default); ``seed``: the
    strategy's random translations. The operator's first-frame click comes with the briefing.
    """

    def __init__(self, strategy: Strategy, *, seed: int, name: str | None = None,
                 segmenter=None, params: PilotParams = PilotParams(),
                 vessel_params: VesselParams | None = None,
                 tracker_params: TrackerParams | None = None):
        if segmenter is None:
            from vp3d.perception.guidewire import GuidewireSegmenter

            segmenter = GuidewireSegmenter()
        self.strategy, self.segmenter, self.params = strategy, segmenter, params
        self.vessel_params = vessel_params or VesselParams()
        # One command moves the tip up to ~12 mm, about 40 px at 0.29 mm/px: a wide gate.
        self.tracker_params = tracker_params or TrackerParams(gate_px=60.0, max_gate_px=150.0)
        self.name = name or strategy.name
        self.seed = int(seed)
        self.loop_log: list[dict] = []

    # ------------------------------------------------------------------ Method
    def reset(self, briefing: Briefing) -> None:
        self.briefing = briefing
        tree = briefing.tree
        self._points = tree.points_mm
        self._target_node = int(tree.nearest_node(briefing.target_mm))
        self.strategy.reset(tree, self._target_node, np.random.default_rng(self.seed),
                            target_mm=briefing.target_mm)
        choose: Callable | None = getattr(briefing, "click_tip", None)
        self.search = TipSearch(self.segmenter, TipTracker(self.tracker_params, choose=choose),
                                self.params.search)
        self._transform = np.eye(4)
        self._displacements = np.zeros_like(self._points)
        self._registration = None
        self._registered: tuple[object, np.ndarray | None] = (None, None)
        self._reach_axis = _axis_behind(tree, self._target_node, self.params.reach_axis_mm)
        self._diverged = 0
        self._node: int | None = None
        self._history: list[np.ndarray] = []
        self._lost = 0
        self._loop = 0
        self._predicted_px: list[np.ndarray] = []   # where the last command should take the tip
        self._centerline_px: list[np.ndarray] = []  # the same on the centerline (gate only)
        self._toward_entry: np.ndarray | None = None   # the wire's shaft from there, in the image
        self._last_translate_mm = 0.0
        self._sent_mm = 0.0      # the last command's translation (0 before the first)
        self._moved_mm = 0.0     # translation sent since the last lifted tip
        self._filter = (None if self.params.tip_filter is None else
                        TipFilter(tree, self.params.tip_filter, self.params.lifting))
        self._search_mm, self._search_turns, self._search_dir = 0.0, 0, -1.0
        self.loop_log = []

    def act(self, frame: Frame) -> Action:
        timer = _Timer()
        image = frame.image
        vessels = segment_vessels(image, self.vessel_params)
        timer.lap("seg2d")
        centres = list(self._predicted_px)
        if self.tracker.tip_px is not None:
            centres.append(self.tracker.tip_px)
        estimate = self.search.find(image, centres, timer, self._toward_entry,
                                    also_gate=self._centerline_px)
        registration_ok = self._register(vessels, frame)
        timer.lap("registration")
        obs, estimated = self._observe(estimate.tip_px, frame, registration_ok)
        timer.lap("lifting")
        command = self._decide(obs)
        self._sent_mm = float(command.translate_mm)
        self._moved_mm += self._sent_mm
        self._predicted_px, self._centerline_px = self._predict(command.translate_mm, frame)
        self._toward_entry = (None if self._node is None else
                              entry_direction_px(self.briefing.tree, self._registered_points(),
                                                 self._node, frame.camera))
        timer.lap("strategy")
        self._loop += 1
        self.loop_log.append({"status": estimate.status, "registration_ok": registration_ok,
                              "node": self._node, "rule": command.rule,
                              "search": self.search.stage})
        return Action(command.translate_mm, command.rotate_deg, done=command.done,
                      estimated_tip_mm=estimated, timings_ms=timer.ms)

    # ------------------------------------------------------------------ steps
    @property
    def tracker(self) -> TipTracker:
        """The tip track of this episode."""
        return self.search.tracker

    @property
    def full_frames(self) -> int:
        """Whole-frame guidewire segmentations this episode (slow; counted for ``vp3d perf``)."""
        return self.search.full_frames

    @property
    def wide_frames(self) -> int:
        return self.search.wide_frames

    def _predict(self, translate_mm: float, frame: Frame
                 ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Where the tip should be after ``translate_mm`` (see :func:`predict_tip_px`): at the
        last tip's offset from the centerline (searched first; the last tip when the command
        did not translate or nothing is known), and on the centerline itself (gating only:
        the offset does not hold where the tip has crossed the lumen or the lifted node is
        wrong)."""
        if self._node is None or self.tracker.tip_px is None:
            return [], []
        points = self._registered_points()
        centerline = predict_tip_px(self.briefing.tree, points, self._node, self._target_node,
                                    translate_mm, frame.camera,
                                    self.params.search.max_predictions)
        offset = self.tracker.tip_px - frame.camera.project(points[self._node][None])[0]
        return [uv + offset for uv in centerline] or [self.tracker.tip_px], centerline

    def _registered_points(self) -> np.ndarray:
        """The tree under the current registration (computed once per registration)."""
        if self._registration is None:
            return self._points
        if self._registered[0] is not self._registration:
            self._registered = (self._registration,
                                self._registration.registered_points_mm(self._points))
        return self._registered[1]

    def _register(self, vessels, frame: Frame) -> bool:
        """Register warm from the last good pose; False (this loop) when it diverged."""
        if self._loop % self.params.register_every:
            return True
        result = None
        if len(vessels.centerline_px) >= 10:
            result = register(self._points, self.briefing.tree.parents, vessels.centerline_px,
                              frame.camera, init=self._transform,
                              nonrigid=self.params.nonrigid, weights_px=vessels.confidence,
                              init_displacements_mm=self._displacements,
                              params=self.params.registration)
        if result is None or not result.converged:
            self._diverged += 1
            return False
        self._diverged = 0
        self._registration = result
        self._transform, self._displacements = result.transform, result.displacements_mm
        return True

    def _observe(self, tip_px, frame: Frame, registration_ok: bool):
        if tip_px is not None:
            h, w = frame.image.shape
            m = self.params.border_px
            if not (m <= tip_px[0] <= w - 1 - m and m <= tip_px[1] <= h - 1 - m):
                tip_px = None   # a wire end on the image border is where the wire leaves it
        if tip_px is None:
            return Observation.lost(tip_found=False, registration_ok=registration_ok), None
        if self._filter is not None:
            lifted = self._filter.update(tip_px, frame.camera, self._registration,
                                         self._moved_mm)
        else:
            lifted = lift_tip(tip_px, self.briefing.tree, frame.camera, self._registration,
                              previous_node=self._node, max_travel_mm=self.params.max_travel_mm
                              if self._node is not None else None,
                              retracting=self._sent_mm < 0, advancing=self._sent_mm > 0,
                              params=self.params.lifting)
        self._moved_mm = 0.0
        self._node = lifted.node
        tip = np.asarray(lifted.tip_mm, float)   # on the viewing ray, within the lumen
        history = np.array(self._history[-self.params.history:]) if self._history else None
        self._history.append(tip)
        # After diverged_hold loops of divergence, go on with the last good pose.
        ok = registration_ok or self._diverged > self.params.diverged_hold
        obs = Observation(tip_node=lifted.node, tip_mm=tip, tip_found=True,
                          registration_ok=ok, tip_history_mm=history,
                          tip_direction=self._tip_direction(tip_px, frame, lifted),
                          view_direction=self._view_direction(frame.camera, lifted),
                          reach_visible=self._reach_visible(frame))
        return obs, tuple(float(x) for x in tip)

    def _tip_direction(self, tip_px, frame: Frame, lifted) -> np.ndarray | None:
        """Where the angled tip points, where the image shows it (tree frame; see
        :func:`vp3d.perception.tip_bend.visible_tip_direction`), else None."""
        mask = self.search.mask
        if self.params.tip_bend is None or mask is None:
            return None
        behind = _axis_behind(self.briefing.tree, lifted.node, self.params.tip_bend.axis_mm)
        if behind is None:
            return None
        pts = self.briefing.tree.points_mm
        return visible_tip_direction(mask, tip_px, frame.camera, lifted.tip_registered_mm,
                                     pts[lifted.node] - pts[behind], self._rotation(),
                                     self.params.tip_bend)

    def _view_direction(self, camera, lifted) -> np.ndarray | None:
        """The viewing ray at the tip (tree frame), with the tip's direction (None without)."""
        if self.params.tip_bend is None:
            return None
        return viewing_ray(camera, lifted.tip_registered_mm, self._rotation())

    def _rotation(self) -> np.ndarray | None:
        """The registration's rotation (registered frame = R @ tree frame), None before one."""
        return (None if self._registration is None
                else np.asarray(self._registration.transform)[:3, :3])

    def _reach_visible(self, frame: Frame) -> bool:
        """Whether this view can show the tip at the target (see ``max_reach_ambiguity_mm``)."""
        if self._reach_axis is None:
            return True
        target = self._target_node
        points = self._registered_points()
        ambiguity = along_ambiguity_mm(frame.camera, points[target],
                                       points[target] - points[self._reach_axis],
                                       float(self.briefing.tree.radii_mm[target]))
        return ambiguity <= self.params.max_reach_ambiguity_mm

    def _search(self):
        """A bounded search for a lost tip: first undo the motion that lost it (a tip pulled
        out of the view comes back with an advance, one pushed out of sight with a pull-back),
        ``lost_retreat_mm`` per loop; after ``lost_search_mm`` turn the other way, at most
        twice; then hold (never drive the wire far blind)."""
        from vp3d.strategy import Command

        p = self.params
        if self._search_turns > 2:
            return Command(0.0, 0.0, rule="tip lost: hold (search over)")
        if self._search_mm == 0.0 and self._search_turns == 0:
            self._search_dir = 1.0 if self._last_translate_mm < 0 else -1.0
        if self._search_mm >= p.lost_search_mm * (2 if self._search_turns else 1):
            self._search_dir, self._search_mm = -self._search_dir, 0.0
            self._search_turns += 1
        self._search_mm += p.lost_retreat_mm
        rule = "tip lost: advance back" if self._search_dir > 0 else "tip lost: pull back"
        return Command(self._search_dir * p.lost_retreat_mm, 0.0, rule=rule)

    def _decide(self, obs: Observation):
        from vp3d.strategy import Command

        if not obs.tip_found:
            self._lost += 1
            if self._lost <= self.params.lost_hold:
                return Command(0.0, 0.0, rule="tip lost: hold")
            return self._search()
        self._lost, self._search_mm, self._search_turns = 0, 0.0, 0
        command = self.strategy.step(obs)
        if command.translate_mm:
            self._last_translate_mm = command.translate_mm
        return command
