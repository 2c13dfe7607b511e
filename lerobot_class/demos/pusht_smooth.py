"""A Push-T expert built for imitation: its contact choice depends on the block's pose error only.

A kNN policy averages the action chunks of demonstrations whose states are near the query. That works when
nearby states get nearby actions and the same block pose is always handled the same way, whatever the demo.
`PushTFeedbackExpert` ranks ~60 contacts by gain per step including the walk there, so its choice flips with
the agent's position and between nearly equal candidates. This expert instead, like a person with a mouse:

* works on the pose error in the block frame: e_t (goal centroid minus centroid, body axes) and e_r (angle);
* has one push per face of the T (8 faces; contacts are frictionless, so a face pushes along its normal) whose
  point on the face is a continuous lever: a push of length s moves the block by s n and turns it by s c / I
  (c the moment arm about the centre of gravity, I = 3000). For each face the linearised error
  |e_t - s n|^2 + rho^2 (e_r - s c / I)^2 is minimised in closed form over s >= 0 and c in the face's range;
* takes the face with the largest reduction (the switch surfaces are those of this argmax, in pose-error
  space only; the agent's position never changes the choice), walks around the T to that face (the feedback
  expert's visibility graph), moves in along the normal and pushes at a speed that shrinks with the
  remaining push length s, so pushes near the goal are slow and small.

Nothing is remembered between steps, so it labels any state (DART).
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from lerobot_class.demos.pusht_feedback import (
    AGENT_RADIUS,
    ARENA_HI,
    ARENA_LO,
    CENTROID,
    COG,
    GOAL,
    LEAD,
    MOMENT,
    NODES,
    OUTLINE,
    RHO2,
    PushTFeedbackExpert,
    _rot,
    to_world,
)

WALK_SPEED = 24.0  # px / step around the block
APPROACH_SPEED = 6.0  # px / step on the last stretch along the normal
MAX_PUSH_SPEED = 10.0
MIN_PUSH_SPEED = 0.75
PUSH_TIME = 3.0  # a push of length s runs at about s / PUSH_TIME px / step: slow near its end
APPROACH_OUT = 12.0  # the approach point sits this far beyond touching, along the outward normal
CORRIDOR = 5.0  # the agent moves in along the normal once it is this close to the normal line
SLIDE_SPEED = 4.0  # px / step along a face towards the lever point
TOUCH_GAP = 4.0  # the agent is on a face when its centre is within radius + this of it
KEEP_PUSH = 1.0  # px: a push in progress is finished down to this remaining length
MIN_REDUCTION = 0.5  # px^2: below this no push is worth it (the block is at the goal)

# The T's 8 faces in the body frame, counter-clockwise as in OUTLINE. Each row: x0, y0 (face start), x1, y1
# (face end), lo, hi (the usable stretch, px from the start): the disc touching there touches only that face.
_FACE_RANGES = np.array(
    [
        # bar bottom y=0, x in [-55, 55]
        (-60.0, 0.0, 60.0, 0.0, 5.0, 115.0),
        # bar right end x=60, y in [5, 25]
        (60.0, 0.0, 60.0, 30.0, 5.0, 25.0),
        # bar top right y=30, x from 60 down to 32
        (60.0, 30.0, 15.0, 30.0, 5.0, 28.0),
        # stem right side x=15, y from 47 to 115
        (15.0, 30.0, 15.0, 120.0, 17.0, 85.0),
        # stem tip y=120, x from 10 to -10
        (15.0, 120.0, -15.0, 120.0, 5.0, 25.0),
        # stem left side x=-15, y from 115 down to 47
        (-15.0, 120.0, -15.0, 30.0, 5.0, 73.0),
        # bar top left y=30, x from -32 to -55
        (-15.0, 30.0, -60.0, 30.0, 17.0, 40.0),
        # bar left end x=-60, y from 25 to 5
        (-60.0, 30.0, -60.0, 0.0, 5.0, 25.0),
    ]
)


def _faces() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per face: start point, unit tangent, inward normal, usable [lo, hi] along it, moment arm at lo / hi."""
    a, b = _FACE_RANGES[:, :2], _FACE_RANGES[:, 2:4]
    tangent = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    inward = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)  # left of a CCW edge points inside
    span = _FACE_RANGES[:, 4:6]
    ends = a[:, None, :] + span[..., None] * tangent[:, None, :]  # (8, 2, 2)
    r = ends - COG
    arm = r[..., 0] * inward[:, None, 1] - r[..., 1] * inward[:, None, 0]  # (8, 2): z of r x n
    return a, tangent, inward, span, arm


FACE_START, FACE_TANGENT, FACE_INWARD, FACE_SPAN, FACE_ARM = _faces()


def wrap(angle: float | np.ndarray) -> float | np.ndarray:
    """An angle (or array of angles) in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def body_error(
    pose: np.ndarray, goal: tuple[float, float, float] = GOAL
) -> tuple[np.ndarray, float | np.ndarray]:
    """(goal centroid - centroid in the block's body axes, goal angle - angle wrapped to [-pi, pi)).

    `pose` is one (3,) pose or a batch (..., 3); the results then carry the batch's leading dimensions.
    """
    rot = _rot(pose[..., 2])
    c = pose[..., :2] + rot @ CENTROID
    g = np.asarray(goal[:2]) + _rot(goal[2]) @ CENTROID
    return (np.swapaxes(rot, -1, -2) @ (g - c)[..., None])[..., 0], wrap(goal[2] - pose[..., 2])


def best_pushes(e_t: np.ndarray, e_r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per face: (error reduction, push length s, moment arm c) of the best linearised push.

    Reduction of a push with rotation rate alpha = c / I: (n.e_t + rho^2 alpha e_r)^2 / (1 + rho^2 alpha^2),
    maximal at alpha = e_r / (n.e_t) (the push's direction matches the error's); clipped to the face.
    """
    a = FACE_INWARD @ e_t  # (8,)
    b = RHO2 * e_r
    lo, hi = FACE_ARM.min(1) / MOMENT, FACE_ARM.max(1) / MOMENT
    with np.errstate(divide="ignore", invalid="ignore"):
        star = np.where(np.abs(a) > 1e-9, e_r / a, np.where(b * lo > b * hi, lo, hi))
    cands = np.stack([lo, hi, np.clip(star, lo, hi)], axis=1)  # (8, 3)
    lin = a[:, None] + b * cands
    red = np.where(lin > 0, lin**2 / (1.0 + RHO2 * cands**2), 0.0)
    j = red.argmax(1)
    alpha = cands[np.arange(8), j]
    reduction = red[np.arange(8), j]
    s = np.maximum(a + b * alpha, 0.0) / (1.0 + RHO2 * alpha**2)
    return reduction, s, alpha * MOMENT


def contact_point(face: int, arm: float) -> np.ndarray:
    """Body-frame point on `face` whose moment arm about the centre of gravity is `arm`."""
    lo, hi = FACE_SPAN[face]
    a_lo, a_hi = FACE_ARM[face]
    u = lo if abs(a_hi - a_lo) < 1e-9 else lo + (arm - a_lo) / (a_hi - a_lo) * (hi - lo)
    return FACE_START[face] + float(np.clip(u, min(lo, hi), max(lo, hi))) * FACE_TANGENT[face]


class PushTSmoothExpert:
    """Memoryless Push-T expert: `target(agent, block_pose)`; see the module docstring."""

    def __init__(self, goal: tuple[float, float, float] = GOAL):
        self.goal = goal
        self._paths = PushTFeedbackExpert(goal)._paths

    def _face_frame(self, agent: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The agent in each face's frame: (distance out from the face, position along it), each (8,)."""
        local = _rot(pose[2]).T @ (agent - pose[:2])
        rel = local[None] - FACE_START
        return -(rel * FACE_INWARD).sum(1), (rel * FACE_TANGENT).sum(1)

    def touched_face(self, agent: np.ndarray, pose: np.ndarray) -> int:
        """The face the agent rests on or is moving in to (within its usable span), else -1."""
        out, along = self._face_frame(agent, pose)
        lo, hi = FACE_SPAN.min(1), FACE_SPAN.max(1)
        near = (out > 0) & (out < AGENT_RADIUS + TOUCH_GAP) & (along >= lo - 2.0) & (along <= hi + 2.0)
        return int(np.flatnonzero(near)[out[near].argmin()]) if near.any() else -1

    def choose(self, pose: np.ndarray, agent: np.ndarray | None = None) -> tuple[int, float, float, float]:
        """(face, push length s, moment arm, reduction) for a block pose; -1 when nothing is worth a push.

        The face with the largest reduction, except that a push in progress (the agent on a face) is
        finished while it still wants more than KEEP_PUSH px: greedy switching would zigzag between two
        faces along the diagonal of their errors, walking around the T at every switch.
        """
        e_t, e_r = body_error(pose, self.goal)
        reduction, s, arm = best_pushes(e_t, e_r)
        if agent is not None:
            f = self.touched_face(agent, pose)
            if f >= 0 and s[f] > KEEP_PUSH and reduction[f] >= MIN_REDUCTION:
                return f, float(s[f]), float(arm[f]), float(reduction[f])
        order = self.ranked(pose, reduction, arm)
        if not order:
            return -1, 0.0, 0.0, 0.0
        f = order[0]
        return f, float(s[f]), float(arm[f]), float(reduction[f])

    @staticmethod
    def ranked(pose: np.ndarray, reduction: np.ndarray, arm: np.ndarray) -> list[int]:
        """Faces worth a push, best first, without those whose approach point is beyond the walls."""
        rot = _rot(pose[2])
        faces = []
        for f in np.argsort(-reduction):
            if reduction[f] < MIN_REDUCTION:
                break
            p = contact_point(int(f), float(arm[f]))
            approach = pose[:2] + rot @ (p + (AGENT_RADIUS + APPROACH_OUT) * -FACE_INWARD[f])
            if (approach >= ARENA_LO).all() and (approach <= ARENA_HI).all():
                faces.append(int(f))
        return faces

    def target(self, agent: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """The next target position (2,) for the agent at `agent` and the block at `pose` (x, y, angle)."""
        agent = np.asarray(agent, dtype=float)
        pose = np.asarray(pose, dtype=float)
        face, s, arm, _ = self.choose(pose, agent)
        if face < 0:
            return self._clip(agent)
        e_t, e_r = body_error(pose, self.goal)
        reduction, pushes, arms = best_pushes(e_t, e_r)
        pushes[face], arms[face] = s, arm
        # The chosen face; if the walls block every way round to it, the next best face that can be reached.
        order = [face] + [f for f in self.ranked(pose, reduction, arms) if f != face]
        poly = shapely.Polygon(to_world(pose, OUTLINE))
        nodes = np.clip(to_world(pose, NODES), ARENA_LO, ARENA_HI)
        rot = _rot(pose[2])
        touched = self.touched_face(agent, pose)
        for f in order:
            p = pose[:2] + rot @ contact_point(f, float(arms[f]))
            out = rot @ -FACE_INWARD[f]
            side = np.array([-out[1], out[0]])
            along, across = float((agent - p) @ out), float((agent - p) @ side)
            if 0 < along < AGENT_RADIUS + APPROACH_OUT + CORRIDOR:
                if abs(across) < CORRIDOR:  # on the normal line: move in and push
                    push_speed = float(np.clip(pushes[f] / PUSH_TIME, MIN_PUSH_SPEED, MAX_PUSH_SPEED))
                    depth = AGENT_RADIUS - min(LEAD * push_speed, float(pushes[f]))  # no deeper than wanted
                    return self._clip(p + max(along - LEAD * APPROACH_SPEED, depth) * out)
                if touched == f:  # on the right face, off the lever point: slide along it
                    slide = float(np.clip(-across, -LEAD * SLIDE_SPEED, LEAD * SLIDE_SPEED))
                    return self._clip(p + (across + slide) * side + (AGENT_RADIUS + 1.0) * out)
            q = p + (AGENT_RADIUS + APPROACH_OUT) * out
            length, polyline = self._paths(agent, q[None], poly, nodes)
            if np.isfinite(length[0]):
                return self._clip(PushTFeedbackExpert._along(polyline(0), LEAD * WALK_SPEED))
        p = pose[:2] + rot @ contact_point(face, arm)
        q = p + (AGENT_RADIUS + APPROACH_OUT) * (rot @ -FACE_INWARD[face])
        return self._clip(PushTFeedbackExpert._along(np.stack([agent, q]), LEAD * WALK_SPEED))

    @staticmethod
    def _clip(p: np.ndarray) -> np.ndarray:
        return np.clip(p, 0.0, 512.0)
