"""The editor's document: one immutable :class:`State` (mesh, pose, tags, keys, pins), an
undo history of states, and every edit as a function ``State -> State`` that either returns a
valid new state or raises a :class:`~diffffd.DiffffdError` (the document is then untouched).

What the server derives from a state (the :class:`~diffffd.Surface`, its finest positions)
is cached here by mesh and never stored in the document. The document's JSON
(:meth:`Document.to_json`) is the single description used for saving, for undo tests and for
the page.

Poses are absolute control point positions (pixels, ``(x, y)``, y down). When the topology
changes, the pose and every key are carried over to the new vertices: a vertex at the same
rest position as an old one takes that vertex's pose; a new vertex is placed by the
barycentric coordinates of its rest position in the old rest control triangle holding it
(nearest old vertex's displacement when it lies outside the old mesh).
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

import diffffd
from diffffd._editor.constraints import carried_constraints, flipped_constraints, valid_constraints
from diffffd._errors import DiffffdError, MeshError
from diffffd._keyframes import Keyframes, Pose
from diffffd._mesh import ControlMesh
from diffffd._scene import Playback, Scene
from diffffd._surface import Surface

__all__ = [
    "Key",
    "State",
    "Document",
    "EditorError",
    "MAX_UNDO",
    "EDITOR_PLAYBACK",
    "playback_changes",
    "fit_done",
    "readable",
]

MAX_UNDO = 200  # at least 100 steps are promised
#: Keys a document holds at most (every edit carries each key; more: split the film).
MAX_KEYS = 250
METHODS = ("cubic", "linear")
#: The film of a document that has none yet (a picture opened to be meshed): 12 fps, up to
#: the last key, black behind the object.
EDITOR_PLAYBACK = Playback(fps=12.0)


class EditorError(DiffffdError):
    """An edit the document refuses (bad message content, no mesh yet, ...)."""


def Key(time: float, points, tension, normal, method: str = "cubic") -> Pose:  # noqa: N802
    """A key of the document: the one pose record (:class:`diffffd.Pose`) with its ``time``
    (seconds) and its ``method`` (``"cubic"`` or ``"linear"``, the interpolation from it to
    the next key) always set."""
    return Pose(points, tension, normal, time=float(time), method=method)


@dataclass(frozen=True, eq=False)
class State:
    """One version of the document (never mutated; edits make new states)."""

    mesh: ControlMesh | None = None
    points: np.ndarray | None = None  # pose (n, 2)
    tension: np.ndarray | None = None  # pose (k,)
    normal: np.ndarray | None = None  # pose (k,)
    keys: tuple[Pose, ...] = ()  # each with its time and method (see Key)
    pins: tuple[int, ...] = ()
    method: str = "cubic"  # the interpolation of new keys
    #: How the keys play as a film (saved with the scene, used by the export); None: the
    #: editor's default, :data:`EDITOR_PLAYBACK`.
    playback: Playback | None = None
    time: float = 0.0  # the time shown (the last key set or key gone to); saved
    #: Edges ``(a, b)``, ``a < b``, connected or flipped by hand: Add and Triangulate keep
    #: them (:mod:`diffffd._editor.constraints`); saved
    constraints: tuple[tuple[int, int], ...] = ()
    #: A puppet's editor (:mod:`diffffd._editor.puppetdoc`): the puppet (its other parts,
    #: bindings, draw order, order keys) and the name of the part this state edits; None: a
    #: one-part document
    puppet: Any = None
    active: str | None = None


def _frozen(a, dtype=np.float64) -> np.ndarray:
    out = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


def rest_state(
    mesh: ControlMesh, *, method: str = "cubic", playback: Playback | None = None
) -> State:
    """The state of ``mesh`` posed at rest, with no keys and no pins."""
    return State(
        mesh=mesh,
        points=_frozen(mesh.points),
        tension=_frozen(mesh.tension),
        normal=_frozen(mesh.normal),
        method=method,
        playback=playback,
    )


# --- carrying poses across topology changes -------------------------------------------------


def _vertex_map(old: ControlMesh, new: ControlMesh):
    """For each new vertex: ``(old index or -1, barycentric (3,), old triangle or -1)``."""
    lookup = {(float(x), float(y)): i for i, (x, y) in enumerate(old.points)}
    n = new.n_points
    same = np.full(n, -1, dtype=np.int64)
    for i, (x, y) in enumerate(new.points):
        same[i] = lookup.get((float(x), float(y)), -1)
    return same


def _carry_points(old: ControlMesh, new: ControlMesh, points: np.ndarray, same: np.ndarray):
    """Pose ``points`` of ``old`` carried to the vertices of ``new`` (see the module doc)."""
    out = np.array(new.points, dtype=np.float64)
    hit = same >= 0
    out[hit] = points[same[hit]]
    miss = np.flatnonzero(~hit)
    if miss.size:
        disp = points - old.points
        tri = old.triangles
        a, b, c = (old.points[tri[:, j]] for j in range(3))
        for i in miss:
            q = new.points[i]
            d = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (
                a[:, 1] - c[:, 1]
            )
            l1 = (
                (b[:, 1] - c[:, 1]) * (q[0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (q[1] - c[:, 1])
            ) / d
            l2 = (
                (c[:, 1] - a[:, 1]) * (q[0] - c[:, 0]) + (a[:, 0] - c[:, 0]) * (q[1] - c[:, 1])
            ) / d
            l3 = 1.0 - l1 - l2
            inside = np.flatnonzero((l1 >= -1e-9) & (l2 >= -1e-9) & (l3 >= -1e-9))
            if inside.size:
                f = int(inside[0])
                w = np.array([l1[f], l2[f], l3[f]])
                out[i] = q + w @ disp[tri[f]]
            else:
                j = int(np.argmin(((old.points - q) ** 2).sum(axis=1)))
                out[i] = q + disp[j]
    return out


def _carry_tags(old: ControlMesh, new: ControlMesh, tension, normal, same: np.ndarray):
    """Pose tension/normal of ``old``'s tags carried to ``new``'s tags (new tags: own values)."""
    slot = {v: j for j, v in enumerate(old.interpolating)}
    ten = np.array(new.tension, dtype=np.float64)
    nor = np.array(new.normal, dtype=np.float64)
    for j, v in enumerate(new.interpolating):
        o = int(same[v])
        if o >= 0 and o in slot:
            ten[j] = tension[slot[o]]
            nor[j] = normal[slot[o]]
    return ten, nor


def carry_state(state: State, new: ControlMesh, *, keep_tags_of_pose: bool = True) -> State:
    """``state`` with its pose, keys and pins carried onto the new mesh ``new``."""
    old = state.mesh
    if old is None:
        return rest_state(new, method=state.method, playback=state.playback)
    same = _vertex_map(old, new)
    pts = _carry_points(old, new, state.points, same)
    if keep_tags_of_pose:
        ten, nor = _carry_tags(old, new, state.tension, state.normal, same)
    else:
        ten, nor = np.array(new.tension), np.array(new.normal)
    keys = []
    for k in state.keys:
        kt, kn = _carry_tags(old, new, k.tension, k.normal, same)
        pts_k = _frozen(_carry_points(old, new, k.points, same))
        keys.append(Key(k.time, pts_k, _frozen(kt), _frozen(kn), k.method))
    inverse = {int(o): i for i, o in enumerate(same) if o >= 0}
    pins = tuple(sorted({inverse[p] for p in state.pins if p in inverse}))
    return replace(
        state,
        mesh=new,
        points=_frozen(pts),
        tension=_frozen(ten),
        normal=_frozen(nor),
        keys=tuple(keys),
        pins=pins,
        constraints=carried_constraints(new, state.constraints, same),
    )


# --- JSON -------------------------------------------------------------------------------------


def _pose_json(points, tension, normal) -> dict:
    return {
        "points": np.asarray(points, dtype=np.float64).tolist(),
        "tension": np.asarray(tension, dtype=np.float64).tolist(),
        "normal": np.asarray(normal, dtype=np.float64).tolist(),
    }


def state_json(state: State, *, levels: int, image: str | None) -> dict:
    """The document JSON of a state (exact: floats round-trip through ``repr``)."""
    from diffffd._io.meshfile import mesh_to_json

    doc: dict[str, Any] = {"image": image, "levels": levels, "method": state.method}
    doc["time"] = state.time
    doc["playback"] = playback_json(state)
    doc["constraints"] = [list(e) for e in state.constraints]
    if state.mesh is None:
        doc.update(mesh=None, pose=None, keys=[], pins=[])
        return doc
    doc["mesh"] = mesh_to_json(state.mesh, header=False)
    doc["pose"] = _pose_json(state.points, state.tension, state.normal)
    doc["keys"] = [
        {"time": k.time, "method": k.method, **_pose_json(k.points, k.tension, k.normal)}
        for k in state.keys
    ]
    doc["pins"] = list(state.pins)
    return doc


def playback_json(state: State) -> dict:
    """The film of a state as the page shows it: the playback's fields, and ``n_frames``,
    the frame count it gives with the state's keys (``None`` without keys)."""
    from diffffd._commands.film import keys_past_film
    from diffffd._scene import playback_times

    pb = state.playback or EDITOR_PLAYBACK
    bg = pb.background
    out: dict[str, Any] = {
        "fps": pb.fps,
        "frames": pb.frames,
        "duration": pb.duration,
        "background": list(bg) if isinstance(bg, tuple) else bg,
        "antialias": pb.antialias,
        "n_frames": None,
        "note": None,
    }
    if state.mesh is not None and state.keys:
        keys = Keyframes(state.mesh, state.keys, method=state.method)
        try:
            out["n_frames"] = len(playback_times(keys, pb))
            out["note"] = keys_past_film(keys, pb)
        except DiffffdError as exc:  # too many frames: say so instead of a count
            out["note"] = str(exc)
    return out


# --- the document -----------------------------------------------------------------------------


@dataclass
class Document:
    """The edited document: source image, subdivision levels, current state, undo history.

    Args:
        image: source image ``(H, W[, C])`` float in [0, 1] (the texture).
        image_path: its file (written into saved scenes).
        levels: subdivision levels of the surface.
        state: the initial state.
    """

    image: np.ndarray
    image_path: Path
    levels: int = 3
    state: State = field(default_factory=State)
    undo_stack: list = field(default_factory=list)
    redo_stack: list = field(default_factory=list)
    version: int = 0  # bumps on every change of the state
    saved_version: int = 0

    def __post_init__(self):
        self._surfaces: OrderedDict = OrderedDict()
        self._pins_cache: OrderedDict = OrderedDict()
        self._csr: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        self._drag_before: State | None = None
        self._drag_from: np.ndarray | None = None
        self.drag_owner: Any = None  # who drags now (a connection); others are refused
        self._keyframes: tuple | None = None  # (keys, method, Keyframes) of the last scrub
        self._reference: tuple | None = None  # (pose, mesh, pose as a mesh) of a pinned drag

    @property
    def playback(self) -> Playback:
        """How the document's keys play (a loaded scene's, else :data:`EDITOR_PLAYBACK`);
        saved with the scene and used by the export. Part of the state (undoable through
        :meth:`set_playback`); setting it replaces the current state's without an undo step."""
        return self.state.playback or EDITOR_PLAYBACK

    @playback.setter
    def playback(self, value: Playback | None) -> None:
        self.state = replace(self.state, playback=value)
        self.version += 1

    # -- derived data (cached per mesh) ---------------------------------------------------
    def surface(self, mesh: ControlMesh | None = None) -> Surface:
        mesh = self.state.mesh if mesh is None else mesh
        if mesh is None:
            raise EditorError("there is no mesh yet; make one (Auto-mesh or click points).")
        with self._lock:
            key = id(mesh)
            hit = self._surfaces.get(key)
            if hit is not None and hit.mesh is mesh:
                self._surfaces.move_to_end(key)
                return hit
        surface = Surface(mesh, levels=self.levels)
        with self._lock:
            self._surfaces[key] = surface
            while len(self._surfaces) > 6:
                self._surfaces.popitem(last=False)
        return surface

    def positions(self, state: State | None = None) -> np.ndarray:
        """Finest limit positions ``(N, 2)`` of a state's pose (float64 NumPy).

        The surface's own limit stencil (``Surface.limit_stencil``, the map
        :meth:`diffffd.Surface.evaluate` applies) times the ghost-extended control points, on
        the host: a sparse product costs about a millisecond and, unlike the jitted
        evaluation, never compiles, so a topology edit does not stall the next frame.
        """
        s = self.state if state is None else state
        surf = self.surface(s.mesh)
        ext = surf.extended_points_numpy(s.points, tension=s.tension, normal=s.normal)
        return self.limit_csr(surf) @ ext

    def limit_csr(self, surf: Surface):
        """``surf.limit_stencil`` as CSR, built once per surface (the last few kept)."""
        with self._lock:
            csr = self._csr.get(id(surf))
            if csr is None or csr[0] is not surf:
                csr = (surf, surf.limit_stencil.to_csr())
                self._csr[id(surf)] = csr
                while len(self._csr) > 6:
                    self._csr.popitem(last=False)
        return csr[1]

    def ghosts(
        self, state: State | None = None, ghosts: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(ghosts (g, 2), handle bases (k, 2))`` of a state's pose: the ghost points (given,
        or computed), and for each tag the offset of its first ghost at tension 1 and normal 0
        (the handle's base)."""
        s = self.state if state is None else state
        surf = self.surface(s.mesh)
        g = (
            surf.ghost_positions(s.points, tension=s.tension, normal=s.normal)
            if ghosts is None
            else ghosts
        )
        k = len(s.mesh.interpolating)
        if k == 0:
            return g, np.zeros((0, 2))
        g1 = surf.ghost_positions(s.points, tension=np.ones(k), normal=np.zeros(k))
        owner = np.asarray(surf.layout.ghost_owner)
        slot = np.asarray(surf.layout.ghost_slot)
        bases = np.zeros((k, 2))
        seen = np.zeros(k, dtype=bool)
        for j in range(len(owner)):
            if not seen[slot[j]]:
                seen[slot[j]] = True
                bases[slot[j]] = g1[j] - s.points[owner[j]]
        return g, bases

    # -- history ---------------------------------------------------------------------------
    def commit(self, new: State) -> State:
        """Make ``new`` the current state (after building its surface: a state whose mesh has no
        valid surface is refused); the old one goes on the undo stack."""
        if new.mesh is not None:
            self.surface(new.mesh)
        self.undo_stack.append(self.state)
        del self.undo_stack[:-MAX_UNDO]
        self.redo_stack.clear()
        self.state = new
        self.version += 1
        return new

    def undo(self) -> bool:
        if not self.undo_stack:
            return False
        self.redo_stack.append(self.state)
        self.state = self.undo_stack.pop()
        self.version += 1
        return True

    def redo(self) -> bool:
        if not self.redo_stack:
            return False
        self.undo_stack.append(self.state)
        self.state = self.redo_stack.pop()
        self.version += 1
        return True

    @property
    def dirty(self) -> bool:
        return self.version != self.saved_version

    def to_json(self, state: State | None = None) -> dict:
        return state_json(
            self.state if state is None else state, levels=self.levels, image=str(self.image_path)
        )

    def _require_mesh(self) -> ControlMesh:
        if self.state.mesh is None:
            raise EditorError("there is no mesh yet; make one (Auto-mesh or click points).")
        return self.state.mesh

    # -- drags (one undo step per drag) ------------------------------------------------------
    def _begin_drag(self, phase: str, owner, target=None, vertex: int = 0) -> State:
        """The state a drag started from; one owner drags at a time (another one's drag is
        refused until the first ends, is cancelled, or its owner leaves). A point's drag
        (``target``: where it is now) also notes where the point started."""
        if self._drag_before is not None and self.drag_owner is not owner:
            raise EditorError("another window is dragging a point; wait until it lets go.")
        if phase == "start" or self._drag_before is None:
            self._drag_before = self.state
            self.drag_owner = owner
            # where the drag starts (the page sends the point as it shows it, in float32)
            if target is not None:
                start = target if phase == "start" else before_point(self.state, vertex)
                self._drag_from = start
        return self._drag_before

    @property
    def dragging(self) -> bool:
        """Is a drag in progress (its "before" state held)?"""
        return self._drag_before is not None

    def settled(self) -> State:
        """The state without a drag in progress (what saves, exports and fits start from)."""
        before = self._drag_before
        return self.state if before is None else before

    def drag(self, phase: str, vertex: int, x: float, y: float, *, mode: str, owner=None) -> State:
        """Move control point ``vertex`` to ``(x, y)``: in ``"pose"`` mode the pose (with the
        pins, as-rigid-as-possible when :class:`diffffd.Pins` exists); in ``"rest"`` mode the
        rest mesh (the texture coordinates), applied when the drag ends. ``owner`` (e.g. a
        connection) holds the drag until it ends."""
        mesh = self._require_mesh()
        _check_vertex(vertex, mesh.n_points)
        target = np.array([x, y], dtype=np.float64)
        before = self._begin_drag(phase, owner, target, vertex)
        if mode == "pose":
            if phase == "end" and np.array_equal(target, self._drag_from):
                # a click (a selection) or a drag back to the start: not an edit
                self._drag_before = self.drag_owner = None
                if self.state is not before:
                    self.state = before
                    self.version += 1
                return self.state
            pts = self._posed_points(before, vertex, target)
            cur = replace(self.state, points=_frozen(pts))
            self.state = cur
            if phase == "end":
                self._drag_before = self.drag_owner = None
                self.state = before
                if not np.array_equal(before.points, cur.points):
                    self.commit(cur)
            else:
                self.version += 1
            return self.state
        # rest mode: nothing changes until the end; then move the rest point (and the pose of
        # that vertex by the same amount, so an unposed vertex stays unposed).
        if phase != "end":
            return self.state
        self._drag_before = self.drag_owner = None
        delta = np.array([x, y]) - mesh.points[vertex]
        if not np.any(delta):
            return self.state
        new_mesh = diffffd.move_points(mesh, [vertex], np.array([[x, y]], dtype=np.float64))
        pts = np.array(self.state.points)
        pts[vertex] += delta
        new = replace(self.state, mesh=new_mesh, points=_frozen(pts))
        return self.commit(new)

    def _posed_points(self, before: State, vertex: int, target: np.ndarray) -> np.ndarray:
        return self.pinned_points(before, [vertex], np.asarray(target)[None, :])

    def pinned_points(self, before: State, vertices, targets) -> np.ndarray:
        """Control points with ``vertices`` at ``targets (k, 2)`` and every other pin where
        ``before`` holds it; the free points follow as rigidly as possible from ``before``'s
        pose (the solve's reference shape: earlier edits are kept), or from the rest shape
        where that pose is no valid mesh (a fold). No pins: only ``vertices`` move."""
        idx = [int(v) for v in np.asarray(vertices).reshape(-1)]
        pins = [p for p in before.pins if p not in set(idx)]
        pts = np.array(before.points, dtype=np.float64)
        tgt = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
        if pins and hasattr(diffffd, "Pins"):
            held = tuple(pins) + tuple(idx)
            try:
                solver = self._pins_solver(self._reference_mesh(before), held)
            except (DiffffdError, np.linalg.LinAlgError):  # a degenerate pose: from rest
                solver = self._pins_solver(before.mesh, held)
            want = np.concatenate([pts[pins], tgt], axis=0)
            return np.array(solver(want, initial=pts), dtype=np.float64)
        pts[idx] = tgt
        return pts

    def _reference_mesh(self, before: State) -> ControlMesh:
        """``before``'s mesh with its pose as the points (held for the drag it serves)."""
        held = self._reference
        if held is not None and held[0] is before.points and held[1] is before.mesh:
            return held[2]
        ref = before.mesh
        if not np.array_equal(before.points, ref.points):
            try:
                ref = ref.replace(points=np.array(before.points))
            except (DiffffdError, np.linalg.LinAlgError):
                ref = before.mesh
        self._reference = (before.points, before.mesh, ref)
        return ref

    def _pins_solver(self, mesh: ControlMesh, pins: tuple[int, ...]):
        key = (id(mesh), pins)
        hit = self._pins_cache.get(key)
        if hit is not None and hit[0] is mesh:
            return hit[1]
        solver = diffffd.Pins(mesh, list(pins))
        self._pins_cache[key] = (mesh, solver)
        while len(self._pins_cache) > 4:
            self._pins_cache.popitem(last=False)
        return solver

    def tag_drag(
        self, phase: str, vertex: int, tension: float, normal: float, *, owner=None
    ) -> State:
        """Set the pose tension and normal of tagged ``vertex`` (one undo step per drag)."""
        mesh = self._require_mesh()
        j = _slot(mesh, vertex)
        _check_tension(tension)
        before = self._begin_drag(phase, owner)
        ten = np.array(self.state.tension)
        nor = np.array(self.state.normal)
        ten[j], nor[j] = tension, normal
        cur = replace(self.state, tension=_frozen(ten), normal=_frozen(nor))
        self.state = cur
        if phase == "end":
            self._drag_before = self.drag_owner = None
            self.state = before
            changed = not (
                np.array_equal(before.tension, cur.tension)
                and np.array_equal(before.normal, cur.normal)
            )
            if changed:
                self.commit(cur)
        else:
            self.version += 1
        return self.state

    def cancel_drag(self) -> None:
        if self._drag_before is not None:
            self.state = self._drag_before
            self._drag_before = self.drag_owner = None
            self.version += 1

    # -- tags -------------------------------------------------------------------------------
    def set_tag(self, vertex: int, *, tension: float, normal: float, target: str) -> State:
        """Set tension/normal of tagged ``vertex`` on the pose (``target="pose"``) or on the
        rest mesh (``"rest"``: changes the rest surface)."""
        mesh = self._require_mesh()
        j = _slot(mesh, vertex)
        _check_tension(tension)
        if target == "pose":
            ten, nor = np.array(self.state.tension), np.array(self.state.normal)
            ten[j], nor[j] = tension, normal
            return self.commit(replace(self.state, tension=_frozen(ten), normal=_frozen(nor)))
        new_mesh = diffffd.set_interpolating(mesh, [vertex], tension=tension, normal=normal)
        return self.commit(replace(self.state, mesh=new_mesh))

    def toggle_tag(self, vertex: int) -> State:
        mesh = self._require_mesh()
        _check_vertex(vertex, mesh.n_points)
        if vertex in mesh.interpolating:
            new = diffffd.unset_interpolating(mesh, [vertex])
        else:
            new = diffffd.set_interpolating(mesh, [vertex])
        return self.commit(carry_state(self.state, new))

    def fix_tag(self, vertex: int) -> State:
        """Tag ``vertex`` after the local edit its refusal names (:func:`diffffd.fix_tag`),
        as one undo step."""
        mesh = self._require_mesh()
        _check_vertex(vertex, mesh.n_points)
        new = diffffd.fix_tag(mesh, vertex, levels=self.levels)
        return self.commit(carry_state(self.state, new))

    # -- topology ---------------------------------------------------------------------------
    def auto_mesh(
        self,
        *,
        n_points: int,
        pin_border: bool,
        whole: bool | None = None,
        threshold: float | None = None,
        dark: bool = False,
    ) -> State:
        """Mesh the picture (:meth:`meshed`) and make it the rest mesh (one undo step)."""
        mesh = self.meshed(
            n_points=n_points, pin_border=pin_border, whole=whole, threshold=threshold, dark=dark
        )
        return self.commit(rest_state(mesh, method=self.state.method, playback=self.state.playback))

    def meshed(
        self,
        *,
        n_points: int,
        pin_border: bool,
        whole: bool | None = None,
        threshold: float | None = None,
        dark: bool = False,
    ) -> ControlMesh:
        """The picture meshed as ``diffffd mesh`` does (:func:`~diffffd._commands.mesh.auto_mesh`):
        a photograph whole with a pinned frame, an object on alpha or a plain background (or
        with a ``threshold`` / ``dark`` object asked for) as its cut-out; ``whole`` decides.
        The document is not changed (the editor's auto-mesh job runs this outside its lock)."""
        from diffffd._commands.mesh import auto_mesh

        outline = None
        if threshold is not None or dark:
            outline = diffffd.OutlineOptions(threshold=threshold, dark=dark)
        mesh, _ = auto_mesh(
            self.image,
            whole=whole,
            n_points=n_points,
            pin_border=pin_border,
            outline=outline,
            levels=self.levels,
        )
        return mesh

    def auto_mesh_stoppable(
        self, *, n_points: int, pin_border: bool, cancel: threading.Event, poll_s: float = 0.05
    ) -> ControlMesh | None:
        """The mesh :meth:`auto_mesh` makes, made in a worker process that is stopped (and
        ``None`` returned) as soon as ``cancel`` is set (a mesh of thousands of points takes
        tens of seconds; a thread cannot be stopped midway). The document is not touched."""
        from diffffd._authoring.image import object_mask

        mask = object_mask(self.image)  # 1 byte a pixel to the worker
        return mesh_in_worker(
            mask, MeshJob(n_points, pin_border, self.levels), cancel=cancel, poll_s=poll_s
        )

    def triangulate(self, points: np.ndarray, *, pin_border: bool = False) -> State:
        """The Delaunay mesh of clicked ``points`` as the rest mesh (one undo step);
        ``pin_border``: its border pinned as auto-mesh's is (every border vertex
        interpolating but sharp corners and those whose ghosts cannot be placed)."""
        if len(points) < 3:
            raise EditorError(f"click at least 3 points to triangulate; got {len(points)}.")
        mesh = diffffd.mesh_from_points(points)
        if pin_border:
            from diffffd._authoring.image import _pin_border

            mesh = _pin_border(mesh)[0]
        return self.commit(rest_state(mesh, method=self.state.method, playback=self.state.playback))

    def add_point(self, x: float, y: float) -> State:
        mesh = self._require_mesh()
        new = diffffd.add_points(
            mesh, np.array([[x, y]], dtype=np.float64), constraints=self.state.constraints
        )
        return self.commit(carry_state(self.state, new))

    def remove_point(self, vertex: int) -> State:
        mesh = self._require_mesh()
        _check_vertex(vertex, mesh.n_points)
        new = diffffd.remove_points(mesh, [vertex])
        return self.commit(carry_state(self.state, new))

    def flip(self, a: int, b: int) -> State:
        mesh = self._require_mesh()
        _check_vertex(a, mesh.n_points)
        _check_vertex(b, mesh.n_points)
        new = diffffd.flip_edge(mesh, (a, b))
        s = carry_state(self.state, new)
        s = replace(s, constraints=flipped_constraints(s.constraints, mesh, new))
        return self.commit(s)

    def cut(self, polyline: np.ndarray) -> State:
        mesh = self._require_mesh()
        return self.commit(carry_state(self.state, diffffd.cut(mesh, polyline)))

    def set_layer(self, face: int, layer: int, *, part: bool) -> State:
        mesh = self._require_mesh()
        if not 0 <= face < mesh.n_triangles:
            raise EditorError(f"triangle {face} does not exist; the mesh has {mesh.n_triangles}.")
        faces = _component(mesh, face) if part else [face]
        return self.commit(carry_state(self.state, diffffd.set_layers(mesh, faces, layer)))

    def toggle_pin(self, vertex: int) -> State:
        mesh = self._require_mesh()
        _check_vertex(vertex, mesh.n_points)
        pins = set(self.state.pins) ^ {vertex}
        return self.commit(replace(self.state, pins=tuple(sorted(pins))))

    # -- keys -------------------------------------------------------------------------------
    def set_key(self, time: float) -> State:
        """Key the current pose at ``time``: a new key gets the state's method; a key at the
        same time is replaced, keeping its method."""
        self._require_mesh()
        s = self.state
        method = next((k.method for k in s.keys if k.time == float(time)), s.method)
        if len(s.keys) >= MAX_KEYS and all(k.time != float(time) for k in s.keys):
            raise EditorError(
                f"the editor holds at most {MAX_KEYS} keys (every edit carries each key); "
                "delete some keys, or split the film into scenes."
            )
        key = Key(float(time), s.points, s.tension, s.normal, method)
        keys = [k for k in s.keys if k.time != key.time] + [key]
        keys.sort(key=lambda k: k.time)
        return self.commit(replace(s, keys=tuple(keys), time=key.time))

    def delete_key(self, time: float) -> State:
        keys = tuple(k for k in self.state.keys if k.time != float(time))
        if len(keys) == len(self.state.keys):
            raise EditorError(f"there is no key at time {time:g}.")
        return self.commit(replace(self.state, keys=keys))

    def set_method(self, method: str) -> State:
        """Interpolate every key, and the keys set from now on, with ``method`` (undoable)."""
        _check_method(method)
        s = self.state
        keys = tuple(replace(k, method=method) for k in s.keys)
        return self.commit(replace(s, keys=keys, method=method))

    def set_key_method(self, time: float, method: str) -> State:
        """Interpolate from the key at ``time`` to the next one with ``method`` (undoable)."""
        _check_method(method)
        s = self.state
        if not any(k.time == float(time) for k in s.keys):
            raise EditorError(f"there is no key at time {time:g}; set one there first (K).")
        keys = tuple(replace(k, method=method) if k.time == float(time) else k for k in s.keys)
        return self.commit(replace(s, keys=keys))

    def set_playback(self, **changes) -> State:
        """Change how the keys play (``fps``, ``frames``, ``duration``, ``background``,
        ``antialias``; undoable), as ``diffffd animate``'s options change a scene's: a new fps
        keeps the film's length (see :func:`~diffffd._commands.film.changed_playback`)."""
        from diffffd._commands.film import changed_playback

        pb = changed_playback(self.playback, **changes)
        if pb == self.playback:
            return self.state
        return self.commit(replace(self.state, playback=pb))

    def keyframes(self, state: State | None = None):
        s = self.state if state is None else state
        if not s.keys:
            raise EditorError("there are no keys yet; set a key first (K).")
        cached = self._keyframes
        if cached is not None and cached[0] is s.keys and cached[1] == s.method:
            return cached[2]
        keys = Keyframes(s.mesh, s.keys, method=s.method)  # straight from the state's keys
        self._keyframes = (s.keys, s.method, keys)
        return keys

    def pose_at(self, time: float) -> State:
        """The current state posed by the keys at ``time`` (not committed; a preview)."""
        s = self.state
        pose = self.keyframes(s)(float(time))
        return replace(
            s,
            points=_frozen(pose.points),
            tension=_frozen(pose.tension),
            normal=_frozen(pose.normal),
        )

    def go_to(self, time: float) -> State:
        """Pose the document at ``time`` of the keys and show that time. Not an edit: no undo
        step (what is shown changes, not what is keyed), but the document is unsaved."""
        self.state = replace(self.pose_at(time), time=float(time))
        self.version += 1
        return self.state

    def rest_pose(self) -> State:
        """Put the pose back to the rest pose (points, tensions, normals of the mesh;
        undoable); the keys stay."""
        mesh = self._require_mesh()
        s = self.state
        return self.commit(
            replace(
                s,
                points=_frozen(mesh.points),
                tension=_frozen(mesh.tension),
                normal=_frozen(mesh.normal),
            )
        )

    def set_pose(self, points, tension, normal) -> State:
        """Replace the pose (e.g. with a fit result); undoable."""
        s = self.state
        return self.commit(
            replace(s, points=_frozen(points), tension=_frozen(tension), normal=_frozen(normal))
        )

    # -- files ------------------------------------------------------------------------------
    def scene(self, state: State | None = None):
        """The :class:`diffffd.Scene` of a state: its keys as timed poses (or, with no key, the
        current pose as the one untimed pose); the editor's own fields in ``metadata``."""
        s = self.state if state is None else state
        if s.mesh is None:
            raise EditorError("there is no mesh to save yet; make one first.")
        if s.keys:
            poses = s.keys
        else:
            poses = (Pose(s.points, s.tension, s.normal),)
        meta = {
            "editor": {
                "pose": _pose_json(s.points, s.tension, s.normal),
                "pins": list(s.pins),
                "method": s.method,
                "time": s.time,
            }
        }
        if s.constraints:  # edges connected or flipped by hand
            meta["editor"]["constraints"] = [list(e) for e in s.constraints]
        return Scene(
            s.mesh,
            image=self.image_path,
            levels=self.levels,
            poses=poses,
            metadata=meta,
            # (its method: the document's, for poses without one of their own)
            playback=replace(s.playback or EDITOR_PLAYBACK, method=s.method),
        )

    def save(self, path: Path) -> Path:
        from diffffd._io.meshfile import save_scene

        out = save_scene(path, self.scene())
        self.saved_version = self.version
        return out

    def load_scene(self, scene) -> State:
        """Replace the document by a loaded :class:`diffffd.Scene` (undoable); its playback
        becomes the document's."""
        return self.commit(state_from_scene(scene))


def state_from_scene(scene) -> State:
    """The state a scene file describes (inverse of :meth:`Document.scene`).

    A key takes its pose's ``method``; a pose without one (a scene of format 1.0 or 1.1) the
    scene's playback method, else the editor's method of an older editor's scene, else cubic
    -- what ``diffffd animate`` plays, except for an older editor's scene, which plays as
    that editor showed it.
    """
    mesh = scene.mesh
    base = rest_state(mesh)
    meta = dict(scene.metadata or {}).get("editor", {})
    method = meta.get("method", "cubic") if isinstance(meta, dict) else "cubic"
    if method not in METHODS:
        method = "cubic"
    fallback = scene.playback.method if scene.playback else method
    keys = []
    for p in scene.poses:
        if p.time is None:
            continue
        keys.append(
            Key(
                float(p.time),
                _frozen(mesh.points if p.points is None else p.points),
                _frozen(mesh.tension if p.tension is None else p.tension),
                _frozen(mesh.normal if p.normal is None else p.normal),
                p.method or fallback,
            )
        )
    keys.sort(key=lambda k: k.time)
    # a scene without a playback plays with diffffd animate's defaults: keep them
    playback = scene.playback if scene.playback is not None else Playback()
    state = replace(base, keys=tuple(keys), method=method, playback=playback)
    pose = meta.get("pose") if isinstance(meta, dict) else None
    n, k = mesh.n_points, len(mesh.interpolating)
    try:
        pts = np.array(pose["points"], dtype=np.float64)
        ten = np.array(pose["tension"], dtype=np.float64)
        nor = np.array(pose["normal"], dtype=np.float64)
        ok = pts.shape == (n, 2) and ten.shape == (k,) and nor.shape == (k,)
        ok = ok and np.isfinite(pts).all() and np.isfinite(nor).all() and (ten > 0).all()
    except (TypeError, KeyError, ValueError):
        ok = False
    if not ok and scene.poses:
        p = scene.poses[-1]
        pts = mesh.points if p.points is None else np.asarray(p.points)
        ten = mesh.tension if p.tension is None else np.asarray(p.tension)
        nor = mesh.normal if p.normal is None else np.asarray(p.normal)
        ok = True
    time = meta.get("time") if isinstance(meta, dict) else None
    timed = isinstance(time, int | float) and not isinstance(time, bool) and math.isfinite(time)
    if ok and keys and not timed:
        # an older editor's scene: no time shown was saved; show the first key, posed
        pose = Keyframes(mesh, keys, method=method)(keys[0].time)
        pts, ten, nor = pose.points, pose.tension, pose.normal
        time = keys[0].time
    elif not timed:
        time = 0.0
    state = replace(state, time=float(time))
    if ok:
        state = replace(state, points=_frozen(pts), tension=_frozen(ten), normal=_frozen(nor))
    pins = meta.get("pins", []) if isinstance(meta, dict) else []
    if isinstance(pins, list) and all(isinstance(v, int) and 0 <= v < n for v in pins):
        state = replace(state, pins=tuple(sorted(set(pins))))
    if isinstance(meta, dict) and meta.get("constraints"):
        state = replace(state, constraints=valid_constraints(mesh, meta["constraints"]))
    return state


def playback_changes(fields: dict) -> dict:
    """The :meth:`Document.set_playback` changes of a ``set_playback`` message's fields
    (``None``: not given; ``frames`` 0: none; ``background`` ``"none"``: black)."""
    out = {k: v for k, v in fields.items() if v is not None}
    if out.get("frames") == 0:
        out["frames"] = None
    if out.get("background") == "none":
        out["background"] = None
    return out


def before_point(state: State, vertex: int) -> np.ndarray:
    """The posed position of ``vertex`` in ``state`` (where a drag of it starts)."""
    return np.array(state.points[vertex], dtype=np.float64)


def readable(exc: BaseException, *, show=str) -> str:
    """One line for the page about a refused request: a :class:`~diffffd.DiffffdError` says
    itself; an operating-system error names the file (as ``show`` writes it: the editor shows
    paths relative to its root) and what is wrong in words (``nope.json: no such file``), not
    ``[Errno 2] ...``."""
    if isinstance(exc, OSError) and not isinstance(exc, DiffffdError):
        where = show(exc.filename) if exc.filename is not None else "the file"
        if isinstance(exc, FileNotFoundError):
            return f"{where}: there is no such file or folder; check the path."
        if isinstance(exc, PermissionError):
            return f"{where}: permission denied; choose a file you may read and write."
        if isinstance(exc, IsADirectoryError):
            return f"{where}: it is a folder; give a file's path."
        why = (exc.strerror or "the operating system refused it").lower()
        return f"{where}: {why}."
    return str(exc)


def fit_done(result, seq: int) -> dict:
    """The ``done`` message of a fit applied as the pose: its outcome in plain words, its
    ``success`` and its ``warnings`` (:class:`diffffd.FitWarning` messages), which the page
    shows as an error."""
    said = "fit applied as the pose (undo takes it back)"
    if not result.success:
        said = f"fit applied as the pose, but it did not succeed: {result.message}"
    return {
        "type": "done",
        "job": "fit",
        "seq": seq,
        "message": said,
        "success": bool(result.success),
        "warnings": list(result.warnings),
    }


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise EditorError(f"the interpolation must be one of {', '.join(METHODS)}; got {method!r}.")


def _check_vertex(v: int, n: int) -> None:
    if not 0 <= v < n:
        raise EditorError(f"vertex {v} does not exist; the mesh has {n} control points.")


def _slot(mesh: ControlMesh, vertex: int) -> int:
    _check_vertex(vertex, mesh.n_points)
    if vertex not in mesh.interpolating:
        raise EditorError(f"vertex {vertex} is not interpolating; tag it first (T).")
    return mesh.interpolating.index(vertex)


def _check_tension(t: float) -> None:
    if not (math.isfinite(t) and t > 0):
        raise MeshError(f"tension must be a finite positive number; got {t}.")


def _component(mesh: ControlMesh, face: int) -> list[int]:
    """Triangles connected to ``face`` through shared edges (a part: slits separate parts)."""
    tri = mesh.triangles
    by_edge: dict[tuple[int, int], list[int]] = {}
    for f, t in enumerate(tri):
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            by_edge.setdefault((min(a, b), max(a, b)), []).append(f)
    seen = {face}
    todo = [face]
    while todo:
        f = todo.pop()
        t = tri[f]
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            for g in by_edge[(min(a, b), max(a, b))]:
                if g not in seen:
                    seen.add(g)
                    todo.append(g)
    return sorted(seen)


# -- auto-mesh in a worker process ------------------------------------------------------------


@dataclass(frozen=True)
class MeshJob:
    """What :func:`mesh_in_worker` asks :func:`diffffd.mesh_from_image` for."""

    n_points: int
    pin_border: bool
    levels: int


def _mesh_child(conn, mask: np.ndarray, job: MeshJob) -> None:
    """(In the worker process) mesh ``mask`` and send ``(True, mesh)`` or ``(False, error)``.
    A Ctrl-C at the terminal reaches the whole process group: the worker ignores it (the
    editor cancels its jobs and stops the worker itself)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        mesh, _ = diffffd.mesh_from_image(
            mask, n_points=job.n_points, pin_border=job.pin_border, levels=job.levels
        )
        conn.send((True, mesh))
    except Exception as exc:  # the parent raises it (by its message if it won't pickle)
        try:
            conn.send((False, exc))
        except Exception:
            conn.send((False, MeshError(f"{type(exc).__name__}: {exc}")))
    finally:
        conn.close()


def _worker_context():
    """``forkserver`` (a clean process with diffffd imported once; each job a cheap fork of
    it) where the platform has it, else ``spawn``."""
    import multiprocessing

    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload([__name__, *_WORKER_PRELOAD])
        return ctx
    return multiprocessing.get_context("spawn")


#: Modules :func:`diffffd.mesh_from_image` imports as it runs: imported once by the fork
#: server, so that a job's process starts with them.
_WORKER_PRELOAD = (
    "diffffd._authoring.image",
    "diffffd._surface",
    "skimage.measure",
    "skimage.filters",
    "scipy.ndimage",
    "scipy.linalg",
    "matplotlib.path",
)

#: The process of the auto-mesh running now (tests look at how it ended).
last_worker: list = []


def mesh_in_worker(
    mask: np.ndarray, job: MeshJob, *, cancel: threading.Event, poll_s: float = 0.05
) -> ControlMesh | None:
    """:func:`diffffd.mesh_from_image` of ``mask`` in a worker process; ``None`` when
    ``cancel`` was set (the process is then terminated, not waited for)."""
    ctx = _worker_context()
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_mesh_child, args=(send, mask, job), daemon=True)
    last_worker[:] = [proc]
    proc.start()
    send.close()
    try:
        while not recv.poll(poll_s):
            if cancel.is_set():
                return None
            if not proc.is_alive() and not recv.poll(0):
                raise EditorError(
                    f"auto-mesh stopped unexpectedly (its worker exited with {proc.exitcode}); "
                    "try fewer points."
                )
        try:
            ok, value = recv.recv()
        except EOFError:
            raise EditorError("auto-mesh stopped unexpectedly; try fewer points.") from None
    finally:
        recv.close()
        if proc.is_alive():
            proc.terminate()
        proc.join(5)
        if proc.is_alive():
            proc.kill()
            proc.join(5)
    if cancel.is_set():
        return None
    if not ok:
        raise value if isinstance(value, Exception) else EditorError(str(value))
    return value
