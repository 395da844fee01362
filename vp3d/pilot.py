"""The VascularPilot3D control loop (DESIGN §3): one frame in, one command out.

Per loop: 2D vessel segmentation (Otsu) -> 2D centerline; guidewire segmentation (SA-UNet,
in a region of interest around the last tip) -> skeleton -> tracked endpoint; RKHS 3D-2D
registration of the pre-operative tree to the 2D centerline, warm-started from the last loop;
topology-constrained lifting of the 2D tip onto the tree; the strategy (Algorithm 1 or
vp3d-plus) plans on the tree and answers one command.

Safe reactions: tip not found -> after ``lost_hold`` loops of holding, undo the last
translation a little (a tip retracted out of the view is advanced back, one pushed out of sight
is pulled back) and re-acquire; registration diverged -> hold (at most ``diverged_hold`` loops
in a row), keep the last good registration (the C-arm calibration until there is one), and
re-register from it next loop. The pilot gets only a :class:`~vp3d.methods.Briefing` and
frames: no ground truth.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vp3d.interfaces import Frame
from vp3d.lifting import lift_tip
from vp3d.methods import Action, Briefing
from vp3d.perception.guidewire import roi_box
from vp3d.perception.tracking import TipTracker, TrackerParams
from vp3d.perception.vessels2d import VesselParams, segment_vessels
from vp3d.registration import register
from vp3d.registration.params import RegistrationParams
from vp3d.strategy import Observation, Strategy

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
    tip has left the field of view: treated as lost); ``wide_roi_px``: the region searched
    around the last tip when the tip is not where the map predicted (0: go to the whole frame);
    ``registration``: the registration's parameters (the paper's, with a divergence threshold
    measured on rendered frames)."""

    nonrigid: bool = False
    max_travel_mm: float = 25.0
    lost_hold: int = 1
    lost_retreat_mm: float = 4.0
    lost_search_mm: float = 16.0
    history: int = 8
    register_every: int = 1
    diverged_hold: int = 1
    border_px: float = 4.0
    wide_roi_px: int = 192
    # With the 2D centerline from real frames, vessels that overlap in the image merge and thin
    # ones vanish: at the true pose only 47-72 % of the projected nodes of the five task views
    # lie within 3 px of it (measured on rendered frames), so the divergence test asks for 40 %.
    registration: RegistrationParams = RegistrationParams(min_inlier_ratio=0.4)

    def __post_init__(self) -> None:
        if self.wide_roi_px % 8 or self.wide_roi_px < 0:
            raise ValueError("PilotParams.wide_roi_px must be a multiple of 8 (0: off)")
        if not (self.max_travel_mm > 0 and self.lost_retreat_mm >= 0 and self.lost_hold >= 0
                and self.history >= 0 and self.register_every >= 1):
            raise ValueError("PilotParams: need max_travel_mm > 0, lost_retreat_mm >= 0, "
                             "lost_hold >= 0, history >= 0, register_every >= 1")


class _Timer:
    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        t = time.perf_counter()
        self.ms[name] = round((t - self._t) * 1e3, 3)
        self._t = t


def _on_box_edge(uv, boxes, shape, margin_px: float = 3.0) -> bool:
    """``uv`` lies within ``margin_px`` of an edge of every box that holds it, and that edge is
    not the image border (where the wire really may end)."""
    h, w = shape
    u, v = float(uv[0]), float(uv[1])
    for y0, x0, y1, x1 in boxes:
        if not (x0 <= u < x1 and y0 <= v < y1):
            continue
        near = [(u - x0 < margin_px and x0 > 0), (x1 - 1 - u < margin_px and x1 < w),
                (v - y0 < margin_px and y0 > 0), (y1 - 1 - v < margin_px and y1 < h)]
        if not any(near):
            return False
    return True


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
        self.tracker = TipTracker(self.tracker_params, choose=choose)
        self._transform = np.eye(4)
        self._displacements = np.zeros_like(self._points)
        self._registration = None
        self._diverged = 0
        self._node: int | None = None
        self._history: list[np.ndarray] = []
        self._lost = 0
        self._loop = 0
        self._predicted_px = None
        self._last_translate_mm = 0.0
        self._search_mm, self._search_turns, self._search_dir = 0.0, 0, -1.0
        self.full_frames = self.wide_frames = 0
        self.loop_log = []

    def act(self, frame: Frame) -> Action:
        timer = _Timer()
        image = frame.image
        vessels = segment_vessels(image, self.vessel_params)
        timer.lap("seg2d")
        estimate = self._track(image, timer)
        registration_ok = self._register(vessels, frame)
        timer.lap("registration")
        obs, estimated = self._observe(estimate.tip_px, frame, registration_ok)
        timer.lap("lifting")
        command = self._decide(obs)
        self._predicted_px = self._predict_px(command.translate_mm, frame)
        timer.lap("strategy")
        self._loop += 1
        self.loop_log.append({"status": estimate.status, "registration_ok": registration_ok,
                              "node": self._node, "rule": command.rule})
        return Action(command.translate_mm, command.rotate_deg, done=command.done,
                      estimated_tip_mm=estimated, timings_ms=timer.ms)

    # ------------------------------------------------------------------ steps
    def _track(self, image, timer: _Timer):
        """Segment the wire in regions of interest around the map's prediction of where the
        last command took the tip and around the last tracked tip, and track the endpoint.
        A wire end on the edge of a region (inside the image) is where the wire leaves the
        region, not the tip: then segment the whole frame (slow: about 0.5 s on one core)."""
        centres = [c for c in (self._predicted_px, self.tracker.tip_px) if c is not None]
        roi_px = getattr(self.segmenter, "roi_px", None)
        if not centres or roi_px is None:
            mask = self.segmenter.segment(image, roi_center_px=None)
            timer.lap("guidewire")
            estimate = self.tracker.update(mask)
            timer.lap("tracking")
            return estimate
        mask = np.zeros(image.shape, bool)
        boxes = []
        for c in centres:
            mask |= self.segmenter.segment(image, roi_center_px=c)
            boxes.append(roi_box(c, roi_px, image.shape))
        timer.lap("guidewire")
        before = copy.deepcopy(self.tracker)
        estimate = self.tracker.update(mask)
        wide = self.params.wide_roi_px
        if (estimate.tip_px is None or _on_box_edge(estimate.tip_px, boxes, image.shape)) \
                and wide and hasattr(self.segmenter, "probability"):
            # The tip went elsewhere than predicted (a wrong branch, a jump): a wide region
            # around the last tip first, a small fraction of the whole frame's cost.
            box = roi_box(centres[-1], wide, image.shape)
            y0, x0, y1, x1 = box
            mask = np.zeros(image.shape, bool)
            mask[y0:y1, x0:x1] = (self.segmenter.probability(image[y0:y1, x0:x1])
                                  > self.segmenter.threshold)
            self.tracker = copy.deepcopy(before)
            estimate = self.tracker.update(mask)
            boxes = [box]
            self.wide_frames += 1
        if estimate.tip_px is None or _on_box_edge(estimate.tip_px, boxes, image.shape):
            self.tracker = before
            estimate = self.tracker.update(self.segmenter.segment(image, roi_center_px=None))
            self.full_frames += 1
        timer.lap("tracking")
        return estimate

    def _predict_px(self, translate_mm: float, frame: Frame):
        """The tip's expected pixel after ``translate_mm``: that far along the planned route
        (forward) or back toward the entry (backward) from the lifted node, projected with the
        current registration. One command moves the tip ~40 px, more than half the ROI."""
        tree = self.briefing.tree
        if self._node is None or self.tracker.tip_px is None:
            return None
        end = self._target_node if translate_mm > 0 else tree.root
        path = tree.path(self._node, end)
        if len(path) < 2 or translate_mm == 0:
            return self.tracker.tip_px
        pts = self._registered_points()[path]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        s = min(abs(translate_mm), arc[-1])
        point = np.array([np.interp(s, arc, pts[:, k]) for k in range(3)])
        uv = frame.camera.project(point[None])[0]
        return uv if np.isfinite(uv).all() else self.tracker.tip_px

    def _registered_points(self) -> np.ndarray:
        if self._registration is None:
            return self._points
        return self._registration.registered_points_mm(self._points)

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
        lifted = lift_tip(tip_px, self.briefing.tree, frame.camera, self._registration,
                          previous_node=self._node, max_travel_mm=self.params.max_travel_mm
                          if self._node is not None else None)
        self._node = lifted.node
        tip = np.asarray(lifted.tip_mm, float)   # on the viewing ray, within the lumen
        history = np.array(self._history[-self.params.history:]) if self._history else None
        self._history.append(tip)
        # After diverged_hold loops of divergence, go on with the last good pose.
        ok = registration_ok or self._diverged > self.params.diverged_hold
        obs = Observation(tip_node=lifted.node, tip_mm=tip, tip_found=True,
                          registration_ok=ok, tip_history_mm=history)
        return obs, tuple(float(x) for x in tip)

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
