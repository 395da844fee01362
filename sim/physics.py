"""The one module that talks to PyBullet: the lumen wall and the distal guidewire.

Modelling choices (measured in ``shared/notes/pybullet-guidewire.md``):

- 1 simulator unit = 10 mm (more stable than mm or m); masses in kg, so a force unit is 0.01 N.
- The wall is a static concave triangle mesh loaded from an OBJ file.
- The distal wire is a chain of capsules, two hinge joints per segment (x then y): no twist
  joint, so a roll of the base reaches the tip exactly. Bending is held by position motors
  toward the rest pose (straight, bent at the tip) with a moment cap, solved with the Dantzig LCP
  solver: rigid-plastic bending, enough for branch selection.
- The base is floating, with inertia set, and pulled every step by a fixed user constraint whose
  pose follows the path the wire has travelled (teleporting it lets the wire escape the wall).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as pb
from numpy.typing import NDArray

from vp3d.sim.params import PhysicsParams, WireParams

__all__ = ["WirePhysics", "UNIT_PER_MM", "NEWTON_PER_UNIT"]

UNIT_PER_MM = 0.1
NEWTON_PER_UNIT = 0.01  # kg * (10 mm) / s^2

Vec = NDArray[np.float64]


class WirePhysics:
    """A PyBullet world (DIRECT client) with the wall mesh and the distal wire.

    ``chain_mm`` (n_links + 1, 3) gives the initial joint positions (base first); ``base_quat``
    (x, y, z, w) the base orientation, whose z axis points along the first link. The tip starts
    straight and bends toward its rest shape under its motors.
    """

    def __init__(self, mesh_path: str | Path, wire: WireParams, physics: PhysicsParams,
                 chain_mm: Vec, base_quat: Vec):
        self.wire, self.physics = wire, physics
        self._client = pb.connect(pb.DIRECT)
        self._closed = False
        c = self._client
        pb.setGravity(0, 0, 0, physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=physics.dt_s,
                                     numSolverIterations=physics.solver_iterations,
                                     constraintSolverType=pb.CONSTRAINT_SOLVER_LCP_DANTZIG,
                                     physicsClientId=c)
        wall_shape = pb.createCollisionShape(pb.GEOM_MESH, fileName=str(mesh_path),
                                             meshScale=[UNIT_PER_MM] * 3,
                                             flags=pb.GEOM_FORCE_CONCAVE_TRIMESH,
                                             physicsClientId=c)
        if wall_shape < 0:
            raise RuntimeError(f"PyBullet could not load the wall mesh {mesh_path}")
        self._wall = pb.createMultiBody(0, wall_shape, physicsClientId=c)
        pb.changeDynamics(self._wall, -1, lateralFriction=physics.wall_friction,
                          physicsClientId=c)
        if physics.wall_margin_mm > 0:
            pb.changeDynamics(self._wall, -1, collisionMargin=physics.wall_margin_mm * UNIT_PER_MM,
                              physicsClientId=c)
        self._n = wire.n_links
        self._wire = self._create_wire(chain_mm, base_quat)
        self._capsules = list(range(1, 2 * self._n, 2))
        self._shaft = list(range(2 * (self._n - wire.tip_links)))
        self._rolling = False
        self._constraint = pb.createConstraint(
            self._wire, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
            (chain_mm[0] * UNIT_PER_MM).tolist(), childFrameOrientation=list(base_quat),
            physicsClientId=c)
        pb.changeConstraint(self._constraint, (chain_mm[0] * UNIT_PER_MM).tolist(),
                            list(base_quat), maxForce=physics.base_max_force, physicsClientId=c)

    # ------------------------------------------------------------------ construction
    def _create_wire(self, chain_mm: Vec, base_quat: Vec) -> int:
        c, w, n = self._client, self.wire, self._n
        r_u, l_u, m = w.diameter_mm / 2 * UNIT_PER_MM, w.link_mm * UNIT_PER_MM, w.link_mass_kg
        capsule = pb.createCollisionShape(pb.GEOM_CAPSULE, radius=r_u, height=l_u - 2 * r_u,
                                          collisionFramePosition=[0, 0, l_u / 2],
                                          physicsClientId=c)
        sphere = pb.createCollisionShape(pb.GEOM_SPHERE, radius=r_u, physicsClientId=c)
        masses, shapes, positions, inertial, parents, axes = [], [], [], [], [], []
        for i in range(n):
            # A massless-looking hinge link (x axis), then the capsule on a y hinge.
            masses += [0.1 * m, m]
            shapes += [-1, capsule]
            positions += [[0, 0, 0] if i == 0 else [0, 0, l_u], [0, 0, 0]]
            inertial += [[0, 0, 0], [0, 0, l_u / 2]]
            parents += [2 * i, 2 * i + 1]
            axes += [[1, 0, 0], [0, 1, 0]]
        k = 2 * n
        body = pb.createMultiBody(
            baseMass=m, baseCollisionShapeIndex=sphere,
            basePosition=(chain_mm[0] * UNIT_PER_MM).tolist(), baseOrientation=list(base_quat),
            linkMasses=masses, linkCollisionShapeIndices=shapes, linkVisualShapeIndices=[-1] * k,
            linkPositions=positions, linkOrientations=[[0, 0, 0, 1]] * k,
            linkInertialFramePositions=inertial, linkInertialFrameOrientations=[[0, 0, 0, 1]] * k,
            linkParentIndices=parents, linkJointTypes=[pb.JOINT_REVOLUTE] * k,
            linkJointAxis=axes, physicsClientId=c)
        # Without explicit inertia a shape-less body gets zero inertia and NaNs on step one.
        pb.changeDynamics(body, -1, localInertiaDiagonal=[m * r_u**2] * 3, physicsClientId=c)
        for j in range(k):
            mj = masses[j]
            bend = mj * (l_u**2 / 12 + r_u**2)
            pb.changeDynamics(body, j, localInertiaDiagonal=[bend, bend, mj * r_u**2],
                              physicsClientId=c)
        # One keyword per call: several at once can be silently dropped.
        for j in range(-1, k):
            pb.changeDynamics(body, j, linearDamping=0.0, physicsClientId=c)
            pb.changeDynamics(body, j, angularDamping=0.0, physicsClientId=c)
            pb.changeDynamics(body, j, lateralFriction=w.wire_friction, physicsClientId=c)
            if w.angular_damping > 0:
                pb.changeDynamics(body, j, angularDamping=w.angular_damping, physicsClientId=c)
            if w.max_joint_speed_rad_s > 0 and j >= 0:
                pb.changeDynamics(body, j, maxJointVelocity=w.max_joint_speed_rad_s,
                                  physicsClientId=c)
        if self.physics.ccd_tip:
            for j in range(2 * (n - w.tip_links) + 1, k, 2):
                pb.changeDynamics(body, j, ccdSweptSphereRadius=r_u * 0.9, physicsClientId=c)
        self._set_initial_shape(body, chain_mm, base_quat)
        rest = np.zeros(k)
        tip = w.tip_links
        rest[2 * (n - tip):: 2] = np.radians(w.tip_angle_deg) / tip
        caps = np.full(k, w.shaft_moment_cap)
        caps[2 * (n - tip):] *= w.tip_moment_ratio
        pb.setJointMotorControlArray(body, list(range(k)), pb.POSITION_CONTROL,
                                     targetPositions=rest.tolist(), forces=caps.tolist(),
                                     physicsClientId=c)
        self._rest, self._caps = rest, caps
        return body

    def _set_initial_shape(self, body: int, chain_mm: Vec, base_quat: Vec) -> None:
        """Joint angles that lay the links along ``chain_mm`` (x hinge, then y hinge)."""
        R = np.array(pb.getMatrixFromQuaternion(list(base_quat))).reshape(3, 3)
        for i in range(self._n):
            d = chain_mm[i + 1] - chain_mm[i]
            z = R.T @ (d / np.linalg.norm(d))
            b = float(np.arcsin(np.clip(z[0], -1.0, 1.0)))
            a = float(np.arctan2(-z[1], z[2]))
            pb.resetJointState(body, 2 * i, a, physicsClientId=self._client)
            pb.resetJointState(body, 2 * i + 1, b, physicsClientId=self._client)
            ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
            R = R @ np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]]) @ np.array(
                [[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])

    # ------------------------------------------------------------------ stepping
    def drive(self, base_mm: Vec, base_quat: Vec) -> None:
        """Move the base constraint's target (the robot's grip on the wire)."""
        pb.changeConstraint(self._constraint, (base_mm * UNIT_PER_MM).tolist(), list(base_quat),
                            maxForce=self.physics.base_max_force, physicsClientId=self._client)

    def roll_material(self, angle_rad: float) -> None:
        """Twist the wire's material by ``angle_rad`` (call once per step while the base rolls).

        A real wire twists inside the vessel: the bends the walls impose stay where they are
        while the material turns. Hinge chains cannot twist, so rolling the base alone would
        crank the whole bent chain around like a drill. While rolling, each shaft joint's motor
        therefore aims at its current bend vector (x angle, y angle) rotated by ``-angle_rad``,
        which keeps the shape in space (exact for small bends), through the motors' capped
        torque rather than a teleport. The tip's motors keep their rest bend, which lives in the
        material frame, so the angled tip turns with the roll. :meth:`release` ends the roll.
        """
        states = pb.getJointStates(self._wire, self._shaft, physicsClientId=self._client)
        angles = np.array([st[0] for st in states]).reshape(-1, 2)
        c, s = np.cos(angle_rad), np.sin(angle_rad)
        rotated = np.stack([c * angles[:, 0] + s * angles[:, 1],
                            -s * angles[:, 0] + c * angles[:, 1]], axis=1).ravel()
        pb.setJointMotorControlArray(self._wire, self._shaft, pb.POSITION_CONTROL,
                                     targetPositions=rotated.tolist(),
                                     forces=self._caps[: len(self._shaft)].tolist(),
                                     physicsClientId=self._client)
        self._rolling = True

    def release(self) -> None:
        """Back to the rest pose as the shaft's motor targets (straight), after a roll."""
        if self._rolling:
            pb.setJointMotorControlArray(self._wire, self._shaft, pb.POSITION_CONTROL,
                                         targetPositions=self._rest[: len(self._shaft)].tolist(),
                                         forces=self._caps[: len(self._shaft)].tolist(),
                                         physicsClientId=self._client)
            self._rolling = False

    def step(self) -> float:
        """One physics step; returns the largest wall contact force on one link (N)."""
        pb.stepSimulation(physicsClientId=self._client)
        contacts = pb.getContactPoints(self._wire, self._wall, physicsClientId=self._client)
        if not contacts:
            return 0.0
        per_link: dict[int, float] = {}
        for contact in contacts:
            per_link[contact[3]] = per_link.get(contact[3], 0.0) + contact[9]
        return max(per_link.values()) * NEWTON_PER_UNIT

    def base_force_n(self) -> float:
        """Magnitude of the force the robot's grip (the base constraint) applied in the last
        step (N): the push and pull the wire transmits. PyBullet caps each translational row at
        ``base_max_force``, so the magnitude is at most sqrt(3) times that."""
        f = pb.getConstraintState(self._constraint, physicsClientId=self._client)
        return float(np.linalg.norm(f[:3])) * NEWTON_PER_UNIT

    def joint_position_mm(self, i: int) -> Vec:
        """Position (mm) of joint ``i`` (0: at the base; i: the start of capsule i)."""
        state = pb.getLinkState(self._wire, 2 * i + 1, computeForwardKinematics=1,
                                physicsClientId=self._client)
        return np.asarray(state[4]) / UNIT_PER_MM

    def chain_mm(self) -> Vec:
        """(n_links + 2, 3): the base, every joint, and the tip end, in mm."""
        states = pb.getLinkStates(self._wire, self._capsules, computeForwardKinematics=1,
                                  physicsClientId=self._client)
        base = pb.getBasePositionAndOrientation(self._wire, physicsClientId=self._client)[0]
        pts = np.empty((self._n + 2, 3))
        pts[0] = base
        pts[1:-1] = [s[4] for s in states]
        R_last = np.array(pb.getMatrixFromQuaternion(states[-1][5])).reshape(3, 3)
        pts[-1] = np.asarray(states[-1][4]) + R_last[:, 2] * self.wire.link_mm * UNIT_PER_MM
        return pts / UNIT_PER_MM

    def tip_direction(self) -> Vec:
        """Unit direction of the last link (the way the tip points)."""
        state = pb.getLinkState(self._wire, self._capsules[-1], computeForwardKinematics=1,
                                physicsClientId=self._client)
        return np.array(pb.getMatrixFromQuaternion(state[5])).reshape(3, 3)[:, 2]

    def close(self) -> None:
        """Disconnect the client; safe to call twice."""
        if not self._closed:
            self._closed = True
            pb.disconnect(physicsClientId=self._client)

    def __del__(self) -> None:  # a forgotten close must not leak the client
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown may have removed pybullet
            pass
