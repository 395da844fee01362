"""Parameters of the simulated world: the guidewire, the physics, vessel motion, latencies.

Frozen dataclasses with units in the names; each validates itself at construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

__all__ = ["WireParams", "PhysicsParams", "MotionParams", "LatencyParams"]


def _check(obj: object, positive: tuple[str, ...] = (), non_negative: tuple[str, ...] = ()) -> None:
    for f in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if isinstance(value, float | int) and not math.isfinite(value):
            raise ValueError(f"{type(obj).__name__}.{f.name} must be finite, got {value}")
    for name in positive:
        if getattr(obj, name) <= 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be positive, "
                             f"got {getattr(obj, name)}")
    for name in non_negative:
        if getattr(obj, name) < 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be >= 0, got {getattr(obj, name)}")


@dataclass(frozen=True)
class WireParams:
    """A 0.035" guidewire with an angled tip.

    The distal ``n_links * link_mm`` (30 mm by default: the angled tip and two shaft links) is
    simulated with contact dynamics; the proximal shaft lies on the path the tip has travelled,
    like a catheter advanced over the wire behind its tip (see ``vp3d.sim.track``): only the
    dynamic 30 mm can buckle or prolapse, so a push reaches the tip along that path. Branch
    selection is then decided by where the tip goes, and a tip hooked into an ostium is easier
    to advance than a free wire in a wide aorta would be (a catheter-assisted wire). Bending is
    rigid-plastic: each joint holds its rest angle until the bending moment exceeds its cap,
    then yields at that moment, and springs back when unloaded. The tip is softer than the
    shaft (half its moment cap; stEVE's tip/shaft stiffness ratio is about 0.2).
    """

    diameter_mm: float = 0.89
    length_mm: float = 1500.0
    link_mm: float = 3.0
    n_links: int = 10
    # A 90 degree angled tip spread over 24 mm (bend radius ~15 mm, free lateral reach ~15 mm):
    # long and stiff enough to preload its end against the wall of the 20-27 mm aorta and arch,
    # so it drops into an ostium it passes. The former 15 mm, 72 degree J with a 0.15 cap ratio
    # reached only ~8.8 mm off the aorta's axis (wall at 9.55 mm), slid over the renal ostia and
    # folded back when it caught (vp3d issue 3).
    tip_angle_deg: float = 90.0
    tip_length_mm: float = 24.0
    shaft_moment_cap: float = 0.4    # bending moment cap per joint, simulator units (see physics)
    tip_moment_ratio: float = 0.5    # tip cap / shaft cap
    link_mass_kg: float = 1e-3       # heavier than nitinol (12 mg) for a stable contact solver
    wire_friction: float = 0.1
    max_joint_speed_rad_s: float = 0.0   # 0: unlimited; a cap stops a jammed tip from whipping
    angular_damping: float = 0.5      # stabilises the motor-held chain (0 lets the tip whip)

    def __post_init__(self) -> None:
        _check(self, positive=("diameter_mm", "length_mm", "link_mm", "n_links",
                               "tip_length_mm", "shaft_moment_cap", "tip_moment_ratio",
                               "link_mass_kg"),
               non_negative=("tip_angle_deg", "wire_friction"))
        if self.tip_length_mm > self.n_links * self.link_mm:
            raise ValueError("WireParams.tip_length_mm must not exceed the dynamic length")
        if self.length_mm <= self.dynamic_length_mm:
            raise ValueError("WireParams.length_mm must exceed the dynamic length")

    @property
    def dynamic_length_mm(self) -> float:
        return self.n_links * self.link_mm

    @property
    def tip_links(self) -> int:
        return max(1, round(self.tip_length_mm / self.link_mm))


@dataclass(frozen=True)
class PhysicsParams:
    """Time step, solver and actuation. Speeds default to stEVE's caps (35 mm/s, pi rad/s)."""

    dt_s: float = 1.0 / 240.0
    solver_iterations: int = 20
    wall_friction: float = 1.0
    translate_speed_mm_s: float = 35.0
    rotate_speed_deg_s: float = 180.0
    max_translate_mm: float = 50.0   # the largest single command
    max_rotate_deg: float = 360.0
    base_max_force: float = 15.0     # pull of the robot on the wire base, simulator units (0.15 N)
    escape_mm: float = 2.0           # a wire point this far outside the lumen is a physics failure
    wall_margin_mm: float = 0.5      # contact margin of the wall: keeps the wire from tunnelling
    ccd_tip: bool = False            # swept-sphere continuous collision for the tip links
    # Optional (off by default; did not help the oracle, see results/sim/oracle.md): the shaft
    # lies off-centre in a wide vessel, the base shifted toward the side the tip bends to (away
    # from it if negative) by up to |shaft_offset_mm|, keeping shaft_margin_mm from the wall.
    shaft_offset_mm: float = 0.0
    shaft_margin_mm: float = 2.0
    # The base heads for the vessel holding joint steer_link, or, if steer_link >= n_links,
    # the tip end: then it turns into a side branch once the tip end is commit_mm outside the
    # tubes of its current path (see Simulator._steer).
    steer_link: int = 1000
    commit_mm: float = 1.0
    # Into a side branch the shaft runs diagonally across the parent to the ostium (see
    # track.OstiumChords), keeping chord_margin_mm inside the lumen.
    ostium_chords: bool = True
    chord_margin_mm: float = 0.6

    def __post_init__(self) -> None:
        _check(self, positive=("dt_s", "solver_iterations", "translate_speed_mm_s",
                               "rotate_speed_deg_s", "max_translate_mm", "max_rotate_deg",
                               "base_max_force", "escape_mm"),
               non_negative=("wall_friction", "shaft_margin_mm",
                             "steer_link", "commit_mm", "chord_margin_mm"))


    def check_command(self, translate_mm: float, rotate_deg: float) -> None:
        """ValueError unless both are finite numbers within the single-command limits."""
        for name, value, limit in (("translate_mm", translate_mm, self.max_translate_mm),
                                   ("rotate_deg", rotate_deg, self.max_rotate_deg)):
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
            if abs(value) > limit:
                raise ValueError(f"{name}={value} exceeds the limit of {limit}")

    def steps_for(self, translate_mm: float, rotate_deg: float) -> int:
        """Physics steps one command takes at the configured speeds (at least one)."""
        duration = max(abs(translate_mm) / self.translate_speed_mm_s,
                       abs(rotate_deg) / self.rotate_speed_deg_s)
        return max(math.ceil(duration / self.dt_s - 1e-9), 1)


@dataclass(frozen=True)
class MotionParams:
    """Vessel motion (off by default): respiratory translation along ``breath_axis`` (mostly
    cranio-caudal) and cardiac pulsation of the radii. The wire moves with the vessels."""

    breath_amplitude_mm: float = 0.0
    breath_period_s: float = 4.0
    breath_axis: tuple[float, float, float] = (0.2, -0.3, 1.0)
    pulse_amplitude: float = 0.0     # relative radius change, e.g. 0.05 for +-5 %
    pulse_period_s: float = 0.8

    def __post_init__(self) -> None:
        _check(self, positive=("breath_period_s", "pulse_period_s"),
               non_negative=("breath_amplitude_mm", "pulse_amplitude"))
        if self.pulse_amplitude >= 0.5:
            raise ValueError("MotionParams.pulse_amplitude must be below 0.5")

    @property
    def enabled(self) -> bool:
        return self.breath_amplitude_mm > 0 or self.pulse_amplitude > 0


@dataclass(frozen=True)
class LatencyParams:
    """Latencies of the real system, for estimating procedure time (the paper: 0.2 s from the
    C-arm to the pilot; 1.3-1.8 s of mechanics per command). Simulation does not sleep; the
    backend adds them to its clock."""

    imaging_s: float = 0.2
    mechanics_min_s: float = 1.3
    mechanics_max_s: float = 1.8

    def __post_init__(self) -> None:
        _check(self, non_negative=("imaging_s", "mechanics_min_s", "mechanics_max_s"))
        if self.mechanics_max_s < self.mechanics_min_s:
            raise ValueError("LatencyParams.mechanics_max_s must be >= mechanics_min_s")
