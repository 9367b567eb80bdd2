"""A tf2-style transform buffer in numpy, and the quaternion helpers it needs.

Semantics (those of tf2's ``lookupTransform(target, source, time)``):
- every frame has at most one parent; a transform ``parent -> child`` gives the child's pose in the
  parent (so it maps points from ``child`` into ``parent``);
- static transforms are valid at all times (the latest one given wins);
- dynamic transforms are interpolated between the two samples around the stamp, translation
  linearly and rotation by slerp; a stamp before the first or after the last sample is not
  extrapolated: the lookup is invalid there (a single sample is valid at its own stamp only);
- a lookup chains through any number of frames, up from the source and the target to their
  common ancestor.

Stamps are float seconds. Quaternions are ``(x, y, z, w)``. Everything is vectorised over stamps.
A sample tf2 would refuse is ignored and counted, with a warning, as tf2's ``setTransform`` does: a
NaN or infinite stamp or value, or a rotation that is not a unit quaternion (all zero, huge, or
``|q|^2`` off 1 by more than ``QUATERNION_TOLERANCE``); never read as the identity.
Odometry and pose topics are fed into the same buffer as ordinary dynamic transforms
(``parent = header.frame_id``, ``child = the body frame``), see formats/ros.md.

About 400 lines: the buffer, the quaternion algebra its interpolation and chaining are written in,
and the two ways other pose sources become a buffer (pose topics, a TUM trajectory).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

IDENTITY_Q = np.array([0.0, 0.0, 0.0, 1.0])
QUATERNION_TOLERANCE = 0.01  # on |q|^2 - 1: tf2's QUATERNION_NORMALIZATION_TOLERANCE


def normalize_frame(frame: str) -> str:
    """tf2 ignores a leading slash (old ROS1 tf_prefix style ``/odom``)."""
    return frame.lstrip("/")


# -- quaternion algebra, (..., 4) arrays in x, y, z, w order ------------------------------------


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4)."""
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(norm > 0, q / np.where(norm > 0, norm, 1.0), IDENTITY_Q)


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc; ``alpha`` (...,) in [0, 1]."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where((dot < 0)[..., None], -q1, q1)
    dot = np.abs(dot)
    a = alpha[..., None]
    close = (dot > 0.9995)[..., None]  # nearly parallel: lerp avoids dividing by sin(~0)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))[..., None]
    sin_theta = np.sin(theta)
    safe = np.where(close, 1.0, sin_theta)
    w0 = np.where(close, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(close, a, np.sin(a * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)


def yaw_of(quaternions: np.ndarray) -> np.ndarray:
    """Heading (rotation about z) of quaternions ``(..., 4)`` xyzw, in radians."""
    q = np.asarray(quaternions, dtype=np.float64)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_from_yaw(yaw: np.ndarray) -> np.ndarray:
    yaw = np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(yaw)
    return np.stack([zeros, zeros, np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)


def compose(ta: np.ndarray, qa: np.ndarray, tb: np.ndarray, qb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a * b): the pose b given in frame a, expressed in a's parent."""
    return ta + quat_rotate(qa, tb), quat_multiply(qa, qb)


def invert(t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    qi = quat_conjugate(q)
    return -quat_rotate(qi, t), qi


# -- the buffer --------------------------------------------------------------------------------


@dataclass
class _Edge:
    parent: str
    static: bool
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    stamps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    translations: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    quaternions: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    def compile(self) -> None:
        """Merge the pending parts: sorted by stamp, one sample per stamp (the last one given)."""
        if not self.parts:
            return
        stamps = np.concatenate([self.stamps, *(p[0] for p in self.parts)])
        trans = np.concatenate([self.translations, *(p[1] for p in self.parts)])
        quats = np.concatenate([self.quaternions, *(p[2] for p in self.parts)])
        self.parts = []
        if self.static:  # the latest stamp wins, valid at all times
            last = int(np.argmax(stamps[::-1] == stamps.max()))
            keep = np.array([stamps.shape[0] - 1 - last])
        else:
            order = np.argsort(stamps, kind="stable")
            stamps, trans, quats = stamps[order], trans[order], quats[order]
            keep = np.flatnonzero(np.append(stamps[1:] != stamps[:-1], True))
        self.stamps, self.translations = stamps[keep], trans[keep]
        self.quaternions = quat_normalize(quats[keep])

    def at(self, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self.compile()
        n = stamps.shape[0]
        if self.static:
            return (
                np.broadcast_to(self.translations[-1], (n, 3)),
                np.broadcast_to(self.quaternions[-1], (n, 4)),
                np.ones(n, dtype=bool),
            )
        s = self.stamps
        valid = (stamps >= s[0]) & (stamps <= s[-1])
        i0 = np.clip(np.searchsorted(s, stamps, side="right") - 1, 0, s.shape[0] - 1)
        i1 = np.minimum(i0 + 1, s.shape[0] - 1)
        span = s[i1] - s[i0]
        alpha = np.where(span > 0, (stamps - s[i0]) / np.where(span > 0, span, 1.0), 0.0)
        alpha = np.clip(alpha, 0.0, 1.0)
        t0, t1 = self.translations[i0], self.translations[i1]
        trans = t0 + (t1 - t0) * alpha[:, None]
        quats = slerp(self.quaternions[i0], self.quaternions[i1], alpha)
        return trans, quats, valid


@dataclass
class EdgeInfo:
    parent: str
    child: str
    static: bool
    count: int
    start: float
    end: float


class TransformBuffer:
    """All transforms of a log, looked up in batches (tf2 semantics, see the module docstring)."""

    def __init__(self) -> None:
        self._edges: dict[str, _Edge] = {}
        self.warnings: list[str] = []
        self.ignored: dict[tuple[str, str], list[int]] = {}  # (parent, child) -> [ignored, given] samples

    def add(
        self,
        parent: str,
        child: str,
        stamps: np.ndarray,
        translations: np.ndarray,
        quaternions: np.ndarray,
        static: bool,
    ) -> None:
        """Add samples of the transform ``parent -> child`` (the child's pose in the parent).

        A child keeps the first parent (and kind, static or dynamic) it was given: conflicting
        samples are dropped with a warning in ``self.warnings``.
        """
        parent, child = normalize_frame(parent), normalize_frame(child)
        stamps = np.atleast_1d(np.asarray(stamps, dtype=np.float64))
        translations = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
        quaternions = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
        if not (stamps.shape[0] == translations.shape[0] == quaternions.shape[0]):
            raise ValueError("stamps, translations and quaternions differ in length")
        stamps, translations, quaternions = self._usable(parent, child, stamps, translations, quaternions)
        if stamps.shape[0] == 0:
            return
        if parent == child:
            self._warn(f"transform {parent} -> {child} points to itself: ignored")
            return
        edge = self._edges.get(child)
        if edge is None:
            if self._is_ancestor(child, parent):
                self._warn(f"transform {parent} -> {child} would close a loop in the tf tree: ignored")
                return
            edge = self._edges[child] = _Edge(parent, static)
        elif edge.parent != parent or edge.static != static:
            kind = "static" if static else "dynamic"
            self._warn(
                f"frame {child} already has {'static' if edge.static else 'dynamic'} parent {edge.parent}: "
                f"ignored {stamps.shape[0]} {kind} transform(s) from {parent}"
            )
            return
        edge.parts.append((stamps.copy(), translations.copy(), quaternions.copy()))

    def lookup(self, target: str, source: str, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pose of ``source`` in ``target`` at ``stamps``: ((T,3) translation, (T,4) xyzw, (T,) valid).

        Invalid entries (no data at that stamp, or frames not connected) hold the identity.
        """
        stamps = np.atleast_1d(np.asarray(stamps, dtype=np.float64))
        n = stamps.shape[0]
        trans = np.zeros((n, 3))
        quats = np.broadcast_to(IDENTITY_Q, (n, 4)).copy()
        target, source = normalize_frame(target), normalize_frame(source)
        chain = self._chain(target, source)
        if chain is None:
            return trans, quats, np.zeros(n, dtype=bool)
        up_source, up_target = chain
        ts, qs, valid = self._compose_up(up_source, stamps)
        tt, qt, valid_t = self._compose_up(up_target, stamps)
        ti, qi = invert(tt, qt)
        trans, quats = compose(ti, qi, ts, qs)
        valid &= valid_t
        trans[~valid] = 0.0
        quats[~valid] = IDENTITY_Q
        return trans, quats, valid

    def can_transform(self, target: str, source: str) -> bool:
        """Whether the two frames are connected at all (at some time)."""
        return self._chain(normalize_frame(target), normalize_frame(source)) is not None

    def coverage(self, target: str, source: str) -> tuple[float, float] | None:
        """The time interval in which ``lookup(target, source)`` is valid; None if not connected.

        (-inf, inf) when the chain is static only; an empty interval has start > end.
        """
        chain = self._chain(normalize_frame(target), normalize_frame(source))
        if chain is None:
            return None
        start, end = -np.inf, np.inf
        for child in chain[0] + chain[1]:
            edge = self._edges[child]
            edge.compile()
            if not edge.static:
                start, end = max(start, float(edge.stamps[0])), min(end, float(edge.stamps[-1]))
        return start, end

    def is_dynamic_chain(self, target: str, source: str) -> bool:
        """True when the chain between the frames holds at least one dynamic transform."""
        chain = self._chain(normalize_frame(target), normalize_frame(source))
        return chain is not None and any(not self._edges[c].static for c in chain[0] + chain[1])

    def root_of(self, frame: str) -> str | None:
        """The top of the tree ``frame`` hangs from (itself if it has no parent); None if unknown."""
        frame = normalize_frame(frame)
        if frame not in self.frames():
            return None
        while frame in self._edges:
            frame = self._edges[frame].parent
        return frame

    def static_root_of(self, frame: str) -> str:
        """The highest frame reached from ``frame`` through static transforms only."""
        frame = normalize_frame(frame)
        while frame in self._edges and self._edges[frame].static:
            frame = self._edges[frame].parent
        return frame

    def ancestors(self, frame: str) -> list[str]:
        """``frame`` and its parents up to the root of its tree."""
        return self._ancestry(normalize_frame(frame))

    def tree(self) -> dict[str, str]:
        """child -> parent."""
        return {child: edge.parent for child, edge in self._edges.items()}

    def frames(self) -> set[str]:
        return set(self._edges) | {e.parent for e in self._edges.values()}

    def edges(self) -> list[EdgeInfo]:
        out = []
        for child, edge in sorted(self._edges.items()):
            edge.compile()
            out.append(EdgeInfo(edge.parent, child, edge.static, int(edge.stamps.shape[0]),
                                float(edge.stamps[0]), float(edge.stamps[-1])))
        return out

    def ignored_note(self) -> str:
        """What was ignored, for a message that says why frames are not connected ("" if nothing)."""
        return "; ".join(self._ignored_warning(*key) for key in self.ignored)

    # -- internals

    def _usable(self, parent: str, child: str, stamps: np.ndarray, translations: np.ndarray,
                quaternions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The samples tf2 would take; the others are counted (per edge) and warned about."""
        with np.errstate(over="ignore", invalid="ignore"):
            norm2 = np.sum(quaternions * quaternions, axis=1)
            good = (np.isfinite(stamps) & np.isfinite(translations).all(axis=1) & np.isfinite(norm2)
                    & (np.abs(norm2 - 1.0) <= QUATERNION_TOLERANCE))
        count = self.ignored.setdefault((parent, child), [0, 0])
        count[1] += int(stamps.shape[0])
        if good.all():
            if not count[0]:
                del self.ignored[(parent, child)]
            return stamps, translations, quaternions
        old = self._ignored_warning(parent, child) if count[0] else None
        count[0] += int((~good).sum())
        new = self._ignored_warning(parent, child)
        self.warnings = [new if w == old else w for w in self.warnings]
        self._warn(new)
        return stamps[good], translations[good], quaternions[good]

    def _ignored_warning(self, parent: str, child: str) -> str:
        bad, given = self.ignored[(parent, child)]
        return (f"transform {parent} -> {child}: ignored {bad} of {given} sample(s) with a NaN or infinite value or a "
                f"rotation that is not a unit quaternion (zero, huge, or |q|^2 off 1 by more than "
                f"{QUATERNION_TOLERANCE:g}), as tf2 does")

    def _warn(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)

    def _is_ancestor(self, frame: str, of: str) -> bool:
        node = of
        while node in self._edges:
            node = self._edges[node].parent
            if node == frame:
                return True
        return node == frame

    def _ancestry(self, frame: str) -> list[str]:
        path = [frame]
        while path[-1] in self._edges:
            path.append(self._edges[path[-1]].parent)
        return path

    def _chain(self, target: str, source: str) -> tuple[list[str], list[str]] | None:
        """Children whose edges lead up from source, and from target, to their common ancestor."""
        if target == source:
            return [], []
        up_source, up_target = self._ancestry(source), self._ancestry(target)
        common = set(up_target)
        for i, frame in enumerate(up_source):
            if frame in common:
                j = up_target.index(frame)
                return up_source[:i], up_target[:j]
        return None

    def _compose_up(self, children: list[str], stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pose of ``children[0]`` in the parent of ``children[-1]`` (identity for an empty chain)."""
        n = stamps.shape[0]
        trans = np.zeros((n, 3))
        quats = np.broadcast_to(IDENTITY_Q, (n, 4)).copy()
        valid = np.ones(n, dtype=bool)
        for child in children:  # T_parent_x = T_parent_child * T_child_x
            et, eq, ev = self._edges[child].at(stamps)
            trans, quats = compose(et, eq, trans, quats)
            valid &= ev
        return trans, quats, valid


# -- odometry and pose topics ------------------------------------------------------------------


def pose_topic_buffer(
    tf: TransformBuffer,
    scan_frame: str,
    samples: dict[tuple[str, str], np.ndarray],
    *,
    odometry: bool,
    topic: str = "",
) -> tuple[TransformBuffer, list[str]]:
    """A buffer of the static tf plus the samples of an odometry or pose topic.

    ``samples``: (header.frame_id, child_frame_id or "") -> rows of stamp, x y z, qx qy qz qw.
    Each becomes the dynamic transform ``header.frame_id -> body``. The body is the Odometry's
    ``child_frame_id`` when the scan frame hangs from it through static tf; otherwise (and always
    for PoseStamped / PoseWithCovarianceStamped) the top of the static chain the scan frame hangs
    from (``laser -> base_link -> base_footprint`` gives ``base_footprint``; the scan frame itself
    without static tf). A static parent the body may have is dropped: the topic replaces it.
    Returns the buffer and warnings.
    """
    static = TransformBuffer()
    for edge in tf.edges():
        if edge.static:
            t, q, _ = tf.lookup(edge.parent, edge.child, np.zeros(1))
            static.add(edge.parent, edge.child, np.zeros(1), t, q, True)
    chain = static.ancestors(scan_frame)
    warnings: list[str] = []
    bodies: dict[tuple[str, str], str] = {}
    for parent, child in samples:
        body = chain[-1]
        if odometry and child:
            if normalize_frame(child) in chain:
                body = normalize_frame(child)
            else:
                warnings.append(f"odometry child frame {child!r} is not above the scan frame {chain[0]!r} in the "
                                f"static tf: using {topic or 'the odometry'} as the pose of {body!r}")
        bodies[(parent, child)] = body
    buffer = TransformBuffer()
    for edge in static.edges():
        if edge.child not in bodies.values():
            t, q, _ = static.lookup(edge.parent, edge.child, np.zeros(1))
            buffer.add(edge.parent, edge.child, np.zeros(1), t, q, True)
    for key, rows in samples.items():
        buffer.add(key[0], bodies[key], rows[:, 0], rows[:, 1:4], rows[:, 4:8], static=False)
    return buffer, warnings


# -- an external trajectory --------------------------------------------------------------------


def trajectory_buffer(
    tf: TransformBuffer,
    body: str,
    fixed: str,
    stamps: np.ndarray,
    translations: np.ndarray,
    quaternions: np.ndarray,
) -> TransformBuffer:
    """A buffer of the static tf of ``tf`` plus a trajectory: the poses of ``body`` in ``fixed``,
    as the dynamic transform ``fixed -> body``. A static parent ``body`` may have is dropped (the
    trajectory replaces it); the static frames below ``body`` (the lasers) keep their transforms.
    ValueError when ``fixed`` is itself a static frame below ``body``.
    """
    body, fixed = normalize_frame(body), normalize_frame(fixed)
    buffer = TransformBuffer()
    for edge in tf.edges():
        if edge.static and edge.child != body:
            t, q, _ = tf.lookup(edge.parent, edge.child, np.zeros(1))
            buffer.add(edge.parent, edge.child, np.zeros(1), t, q, True)
    if fixed in buffer.frames() and body in buffer.ancestors(fixed):
        raise ValueError(f"is a frame below {body!r} in the log's static tf, so it cannot be the trajectory's frame")
    buffer.add(fixed, body, stamps, translations, quaternions, static=False)
    return buffer
