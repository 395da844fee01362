"""The paper's backward-and-forward strategy (VascularPilot3D, Algorithm 1) as a state machine.

State: ``Flag_back``, ``Flag_on_Path_Last``, the step counter ``w`` and the planned path. Each
loop :meth:`BackwardForward.step` gets the pilot's estimated tip (``L()``) and answers one command
``C = {translate_mm, rotate_deg}``; ``M(.)`` is :meth:`VesselTree.on_path` with
``on_path_tol_mm``; paths come from :meth:`VesselTree.path` (the LCA climb). The listing::

    L1  Flag_back = Flag_on_Path_Last = True; w = 0
    L2  while D(L(), p_e) > r_th:
    L3    if Flag_back:
    L4      if M(L()):  L5  C = {-10, 0}                       backward
            else:       L6  C = {10, 0}                        forward
                        L7  Flag_back = False; replan L() -> p_e
          else:
    L8      if w > w_th:
    L9        replan L() -> p_e; w = 0
    L10       Flag_back = True                                 redo path planning
    L11     if M(L()):
    L12       w = 0
              if Flag_on_Path_Last:  L13  C = {c, 0}           forward
              else:                  L14  C = {c, 1}           forward and rotate
            else:                    L15  C = {-c, 1}; w += 1  backward and rotate

Where the listing is silent or ambiguous we chose (each choice names its line):

* **p_s** (input): the first usable tip estimate; the first path is planned from it (L1).
* **L4/L11 "L() is True"** reads as ``M(L())``: the estimated tip is on the planned path.
* **L5/L6** keep the listing's constant 10 mm (``backward_mm``), not a draw of ``c``.
* **L7** replans "from L()" *after* C is sent (the notation: "C is sent ... each time it is
  assigned"), i.e. from the next loop's estimate, where the wire now is.
* **L5, stall guard (added)**: a tip at the insertion limit cannot back off the path, and the
  listing would repeat L5 forever. A backward command that moved the estimate less than
  ``stall_mm`` counts as "off the path" at L4 (go on to L6).
* **L11, stall guard (added)**: a tip caught on a carina or a wall does not move however far
  the robot pushes, and the listing would repeat L13 forever (the estimate stays on the path).
  After ``forward_stall_loops`` forward commands in a row that each moved the estimate less
  than ``forward_stall_mm`` (a few mm: the lifted estimate jitters by 1-3 mm in a still
  frame), M(L()) counts as False once (L15: back off and roll). With
  ``forward_stall_from_best`` (vp3d-plus) the count is of forward commands that did not bring
  the estimate ``forward_stall_mm`` nearer the target, along the path, than its best since the
  count started: a still tip whose estimate flips between two nodes a few mm apart then
  counts as stalled, where command by command it looks like motion every other loop. An
  estimate in the junction (below) is off the path, with no distance along it to gain: there
  the command-by-command test applies (counted from the best, each push into the other
  branch's first radius was a stall, and three of them a retreat from every fork).
* **L11, junction (added)**: a tip that arrives at a fork on the path (the last command was a
  forward one from on the path) and is lifted onto the first ``on_path_fork_radii`` radii of
  the other branch lies in the junction, where the J tip still presses the ostium's rim; it
  counts as on the path, so the push goes on (backing off there would never let the tip drop
  into a shallow ostium such as the left subclavian's). A tip that goes on into the wrong
  branch leaves the junction a command later; after a backward command the test is M(L()).
* **L8-L10 then L11**: the listing falls through to L11 with the new path, whose first node is
  the tip, so L13/L14 would push the wire deeper into the wrong branch before the backward phase
  starts. By default the loop instead re-enters L3 with ``Flag_back`` set (so the redo begins
  with L5 at once); ``literal_replan=True`` falls through as printed.
* **"1" in L14/L15** is one roll step of ``rotate_step_deg``, always in the same sense (a
  monotone search of the tip's roll).
* **Flag_on_Path_Last** is never assigned in the listing; it is set to ``M(L())`` after every
  L11 test (forward phase only): L14 is the first forward after a backward-and-rotate.
* **c** is drawn uniformly in [``c_min_mm``, ``c_max_mm``] for every L13/L14/L15 command.
* A loop without a usable estimate (tip not found, registration failed) holds: ``(0, 0)``, and
  the state does not change (the pilot decides on further safe reactions).

Subclasses (vp3d-plus) change motion intensities through the ``_..._mm`` / ``_rotate_deg`` hooks
and keep the state machine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vp3d.strategy.base import Command, Observation, route_arc_mm, route_position
from vp3d.tree import VesselTree

__all__ = ["BackwardForwardParams", "BackwardForward", "StrategyState"]


@dataclass(frozen=True)
class BackwardForwardParams:
    """Parameters of Algorithm 1 (the paper gives only c in [8, 12] mm; the rest are ours).

    ``w_th``: consecutive off-path loops tolerated before the path is redone (L8);
    ``r_th_mm``: reach radius (L2); ``c_min_mm``/``c_max_mm``: range of the random step c;
    ``backward_mm``: the constant step of L5/L6; ``rotate_step_deg``: one roll step ("1" in
    L14/L15; 30 degrees as the ground-truth oracle's step); ``on_path_tol_mm``: M(.)'s distance
    to the path's centerline (the lifted tip lies on a centerline, so 2 mm tells a wrong branch
    after a few mm); ``on_path_fork_radii``: a tip arriving on another branch, less than this
    many radii of the fork (along the tree) past where it leaves the path, is still in the
    junction (0: off; see the L11 junction rule); ``stall_mm``: a backward command that moved
    the tip less than this has hit the insertion limit; ``forward_stall_loops`` forward
    commands in a row that each moved the estimate less than ``forward_stall_mm`` make the tip
    count as off the path once (0: off; see the L11 stall guard); ``forward_stall_from_best``:
    count instead the forward commands that brought the estimate less than
    ``forward_stall_mm`` nearer the target (along the path) than its best since the count
    started; ``literal_replan``: fall
    through L10 to L11 as printed.
    """

    w_th: int = 3
    r_th_mm: float = 5.0
    c_min_mm: float = 8.0
    c_max_mm: float = 12.0
    backward_mm: float = 10.0
    rotate_step_deg: float = 30.0
    on_path_tol_mm: float = 2.0
    on_path_fork_radii: float = 1.0
    stall_mm: float = 1.0
    forward_stall_loops: int = 3
    forward_stall_mm: float = 3.0
    forward_stall_from_best: bool = False
    literal_replan: bool = False

    def __post_init__(self) -> None:
        for name in ("r_th_mm", "c_min_mm", "c_max_mm", "backward_mm", "rotate_step_deg",
                     "on_path_tol_mm", "on_path_fork_radii", "stall_mm", "forward_stall_mm"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"{type(self).__name__}.{name} must be finite and >= 0, "
                                 f"got {value}")
        if self.w_th < 0 or self.forward_stall_loops < 0:
            raise ValueError(f"{type(self).__name__}: w_th and forward_stall_loops must be "
                             f">= 0, got {self.w_th}, {self.forward_stall_loops}")
        if self.c_max_mm < self.c_min_mm:
            raise ValueError(f"{type(self).__name__}.c_max_mm must be >= c_min_mm")


@dataclass(frozen=True, eq=False)
class StrategyState:
    """A snapshot of Algorithm 1's state (for logs and tests). ``path`` is None before the
    first usable loop; ``replan_pending``: L7's replan waits for the next estimate."""

    flag_back: bool
    flag_on_path_last: bool
    w: int
    path: NDArray[np.int64] | None
    replan_pending: bool


class BackwardForward:
    """Algorithm 1 of the paper (see the module docstring for the listing and our choices).

    ``reset(tree, target_node, rng)`` once per episode, then ``step(obs)`` once per loop; the
    answer is ``done`` once the estimated tip is within ``r_th_mm`` of the target point (and
    the view can show it there: ``Observation.reach_visible``).
    """

    name = "vp3d"

    def __init__(self, params: BackwardForwardParams | None = None):
        self.params = params if params is not None else BackwardForwardParams()
        self._tree: VesselTree | None = None

    # ------------------------------------------------------------------ episode
    def reset(self, tree: VesselTree, target_node: int, rng: np.random.Generator, *,
              target_mm: ArrayLike | None = None) -> None:
        """Start an episode toward ``target_node`` (point ``target_mm``, default the node's);
        L1: both flags True, w = 0, no path until the first usable estimate (p_s)."""
        target_node = int(target_node)
        if not 0 <= target_node < len(tree):
            raise ValueError(f"target_node={target_node} outside [0, {len(tree) - 1}]")
        if not isinstance(rng, np.random.Generator):
            raise TypeError("rng must be a numpy.random.Generator")
        point = tree.points_mm[target_node] if target_mm is None else np.asarray(target_mm, float)
        if point.shape != (3,) or not np.isfinite(point).all():
            raise ValueError(f"target_mm must be 3 finite numbers, got {target_mm!r}")
        self._tree, self._rng = tree, rng
        self.target_node, self.target_mm = target_node, point.copy()
        self._flag_back, self._flag_on_path_last, self._w = True, True, 0   # L1
        self._path: NDArray[np.int64] | None = None
        self._arc: tuple[NDArray[np.int64], NDArray[np.float64]] | None = None
        self._replan_pending = False
        self._last_tip_mm: NDArray[np.float64] | None = None
        self._last_was_l5 = False
        self._last_was_forward = False
        self._forward_stalls = 0
        self._last_left_mm = math.inf     # the last estimate's distance to the target (path)
        self._best_left_mm = math.inf     # the nearest since the stall count last reset

    @property
    def state(self) -> StrategyState:
        """The current state of the state machine."""
        self._require_reset()
        return StrategyState(self._flag_back, self._flag_on_path_last, self._w,
                             None if self._path is None else self._path.copy(),
                             self._replan_pending)

    @property
    def path(self) -> NDArray[np.int64] | None:
        """The planned node path (tip to target) or None before the first usable loop."""
        return None if self._path is None else self._path.copy()

    # ------------------------------------------------------------------ the loop
    def step(self, obs: Observation) -> Command:
        """One loop of Algorithm 1 for the estimate ``obs``."""
        tree = self._require_reset()
        if not obs.usable:
            why = "tip not found" if not obs.tip_found else "registration failed"
            return Command(0.0, 0.0, rule=f"hold: {why}")
        if not 0 <= obs.tip_node < len(tree):
            raise ValueError(f"Observation.tip_node={obs.tip_node} outside [0, {len(tree) - 1}]")
        if self._path is None or self._replan_pending:   # p_s (L1), or L7 after the command
            self._plan(obs)
            self._replan_pending = False
        if obs.reach_visible and float(
                np.linalg.norm(obs.tip_mm - self.target_mm)) <= self.params.r_th_mm:
            cmd = Command(0.0, 0.0, done=True, rule="L2 reached")
        elif self._flag_back:
            cmd = self._backward_phase(obs)
        else:
            cmd = self._forward_phase(obs)
        self._last_was_l5 = cmd.rule.endswith("L5 backward")
        self._last_was_forward = cmd.translate_mm > 0
        self._last_tip_mm = obs.tip_mm
        if self.params.forward_stall_from_best:
            self._last_left_mm = self._left_mm(obs)
        self._after_command(obs, cmd)
        return cmd

    def _backward_phase(self, obs: Observation) -> Command:
        """L4-L7."""
        p = self.params
        stalled = (self._last_was_l5 and self._last_tip_mm is not None and float(
            np.linalg.norm(obs.tip_mm - self._last_tip_mm)) < p.stall_mm)
        if not stalled and self._backward_on_path(obs):                            # L4
            return Command(-self._backward_mm(obs), 0.0, rule="L5 backward")
        self._flag_back, self._replan_pending = False, True                        # L7
        return Command(self._leave_backward_mm(obs), 0.0,
                       rule="L6 forward (backward stalled)" if stalled else "L6 forward")

    def _forward_phase(self, obs: Observation) -> Command:
        """L8-L15."""
        p = self.params
        prefix = ""
        if self._w > p.w_th:                                                       # L8
            self._plan(obs)                                                        # L9
            self._w, self._flag_back = 0, True                                     # L9-L10
            if not p.literal_replan:
                cmd = self._backward_phase(obs)
                return Command(cmd.translate_mm, cmd.rotate_deg, rule=f"L9-10 replan, {cmd.rule}")
            prefix = "L9-10 replan, "
        on = self._on_path(obs)                                                    # L11
        junction = False
        if (not on and p.on_path_fork_radii and self._flag_on_path_last
                and self._last_was_forward):
            on = junction = _within_fork(self._tree, int(obs.tip_node), self._path,
                                         p.on_path_fork_radii)
        stalled = False
        if on and self._last_was_forward and p.forward_stall_loops:
            if p.forward_stall_from_best and not junction:
                if self._forward_stalls == 0:
                    self._best_left_mm = self._last_left_mm   # where the first push started
                left = self._left_mm(obs)
                progressed = left <= self._best_left_mm - p.forward_stall_mm
                if progressed:
                    self._best_left_mm = left
            else:
                moved = float(np.linalg.norm(obs.tip_mm - self._last_tip_mm))
                progressed = moved >= p.forward_stall_mm
            self._forward_stalls = 0 if progressed else self._forward_stalls + 1
            if self._forward_stalls >= p.forward_stall_loops:
                on, stalled, self._forward_stalls = False, True, 0
        else:
            self._forward_stalls = 0
        if on:
            self._w = 0                                                            # L12
            if self._flag_on_path_last:
                cmd = Command(self._advance_mm(obs), self._rotate_deg(obs, "L13"),
                              rule=prefix + "L13 forward")
            else:
                cmd = Command(self._advance_mm(obs), self._rotate_deg(obs, "L14"),
                              rule=prefix + "L14 forward and rotate")
        else:
            cmd = Command(-self._retreat_mm(obs), self._rotate_deg(obs, "L15"),
                          rule=prefix + "L15 backward and rotate"
                          + (" (forward stalled)" if stalled else ""))
            self._w += 1
        self._flag_on_path_last = on
        return cmd

    # ------------------------------------------------------------------ pieces
    def _require_reset(self) -> VesselTree:
        if self._tree is None:
            raise RuntimeError(f"{type(self).__name__}.reset() must be called before step()")
        return self._tree

    def _plan(self, obs: Observation) -> None:
        """Plan the path from the estimated tip's node to the target node."""
        self._path = self._tree.path(obs.tip_node, self.target_node)  # type: ignore[union-attr]

    def _left_mm(self, obs: Observation) -> float:
        """How far the estimate is from the target along the planned path (inf without one)."""
        if self._path is None:
            return math.inf
        path = self._path
        if self._arc is None or self._arc[0] is not path:
            self._arc = (path, route_arc_mm(self._tree, path))
        return route_position(self._tree, path, self._arc[1], obs.tip_mm).to_end_mm

    def _on_path(self, obs: Observation) -> bool:
        """The paper's M(L()): the tip's node lies on the path, or the tip lies within
        ``on_path_tol_mm`` of the path's centerline. The node test matters in a wide vessel,
        where a real wire lies against the wall, up to a radius (10 mm in the aorta) off the
        centerline, while it is still on the path."""
        return _on(self._tree, obs, self._path, self.params.on_path_tol_mm)

    def _c_mm(self) -> float:
        return float(self._rng.uniform(self.params.c_min_mm, self.params.c_max_mm))

    # Motion hooks: the paper's fixed intensities (vp3d-plus overrides them).
    def _backward_on_path(self, obs: Observation) -> bool:
        """The L4 test."""
        return self._on_path(obs)

    def _backward_mm(self, obs: Observation) -> float:
        """L5's retraction (> 0)."""
        return self.params.backward_mm

    def _leave_backward_mm(self, obs: Observation) -> float:
        """L6's advance."""
        return self.params.backward_mm

    def _advance_mm(self, obs: Observation) -> float:
        """c of L13/L14."""
        return self._c_mm()

    def _retreat_mm(self, obs: Observation) -> float:
        """c of L15 (> 0; sent negated)."""
        return self._c_mm()

    def _rotate_deg(self, obs: Observation, rule: str) -> float:
        """The roll of L13 (``rule="L13"``: 0) and the "1" of L14 and L15."""
        return 0.0 if rule == "L13" else self.params.rotate_step_deg

    def _after_command(self, obs: Observation, cmd: Command) -> None:
        """Called with every issued command (bookkeeping for subclasses)."""


def _on(tree: VesselTree | None, obs: Observation, path: NDArray[np.int64] | None,
        tol_mm: float) -> bool:
    """M(.) on ``path`` (see :meth:`BackwardForward._on_path`)."""
    assert tree is not None and path is not None
    if np.isin(obs.tip_node, path):
        return True
    return bool(tree.on_path(obs.tip_mm, path, tol_mm))


def _within_fork(tree: VesselTree, node: int, path: NDArray[np.int64], radii: float) -> bool:
    """``node`` lies off ``path`` but less than ``radii`` radii of the fork (along the tree)
    past the path node where its branch leaves the path: still inside the junction."""
    forks = [tree.lowest_common_ancestor(node, int(end)) for end in (path[0], path[-1])]
    forks = [f for f in forks if f != node and np.isin(f, path)]
    if not forks:
        return False
    fork = max(forks, key=lambda f: tree.depth[f])
    return tree.path_length_mm(tree.path(fork, node)) <= radii * float(tree.radii_mm[fork])
