"""The editor on a puppet (:class:`~diffffd.Puppet`): one document, one *active part*.

A :class:`PuppetDocument` is a :class:`~diffffd._editor.document.Document` whose state also
holds the puppet and the name of the active part (:attr:`State.puppet`, :attr:`State.active`).
The one-part machinery (rest-mode mesh edits, pose-mode drags, keys, undo) edits the active
part's mesh, pose and keys as it edits a one-part document; :func:`puppet_of` stores them back
into the puppet. The document's picture is the active part's picture placed on the canvas (the
mesh is in canvas pixels), so its texture coordinates are what the puppet's are.

Part changes (select, show/hide, draw order, parent, clip, order keys) are states too: each is
one undo step. :meth:`PuppetDocument.frame` is the composited canvas of the current pose, made
by :func:`diffffd.render_puppet` itself; saving writes a scene 2.0.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from diffffd._editor.document import Document, EditorError, Key, State, _frozen, rest_state
from diffffd._puppet import OrderKey, Part, Puppet, _placed
from diffffd._scene import Playback, Pose

__all__ = ["PuppetDocument", "part_state", "puppet_of", "puppet_document", "part_edit"]


def part_state(puppet: Puppet, name: str, *, time: float = 0.0) -> State:
    """The state that edits part ``name`` of ``puppet``: its mesh, its keys, posed at rest or
    at its key at ``time`` (the nearest earlier key)."""
    part = puppet.parts[puppet.index(name)]
    pb = puppet.playback if puppet.playback is not None else Playback()
    keys = tuple(
        Key(p.time, _frozen(p.points), _frozen(p.tension), _frozen(p.normal), p.method or pb.method)
        for p in part.poses
    )
    base = rest_state(part.mesh, method=pb.method, playback=pb)
    state = replace(base, keys=keys, time=float(time), puppet=puppet, active=name)
    earlier = [k for k in keys if k.time <= time] or list(keys[:1])
    if earlier:
        k = earlier[-1]
        state = replace(state, points=k.points, tension=k.tension, normal=k.normal)
    return state


def puppet_of(state: State, *, pose_at: float | None = None) -> Puppet:
    """The puppet of a state, its active part's mesh, keys and playback stored back;
    ``pose_at``: the active part shows its current pose at that time instead of its keys
    (what the page shows while a pose is edited)."""
    puppet = state.puppet
    if puppet is None or state.active is None:
        raise EditorError("this document is not a puppet; open a layered picture or a 2.0 scene.")
    if pose_at is None:
        poses = tuple(state.keys)
    else:
        poses = (Pose(state.points, state.tension, state.normal, time=float(pose_at)),)
    puppet = puppet.replace_part(state.active, mesh=state.mesh, poses=poses)
    return replace(puppet, playback=state.playback)


def _order_now(puppet: Puppet, time: float) -> list[str]:
    return [puppet.names[i] for i in puppet.order_at(time)]


class PuppetDocument(Document):
    """A document on a puppet (see the module). Build it with :func:`puppet_document`."""

    def __post_init__(self):
        super().__post_init__()
        self._pictures: dict = {}
        self._sync()

    # -- the active part's picture follows the state --------------------------------------
    def _sync(self) -> None:
        s = self.state
        if s.puppet is None or s.active is None:
            return
        part = s.puppet.parts[s.puppet.index(s.active)]
        key = (s.active, id(part.image), part.offset)
        if key not in self._pictures:
            self._pictures[key] = _placed(part.image, part.offset, s.puppet.shape)
        self.image = self._pictures[key]

    def commit(self, new: State) -> State:
        """As :meth:`Document.commit`; a state made without the puppet (a new mesh: auto-mesh,
        triangulate, a net tool) is the active part's, the puppet carried over."""
        if new.puppet is None and self.state.puppet is not None:
            new = replace(new, puppet=self.state.puppet, active=self.state.active)
        out = super().commit(new)
        self._sync()
        return out

    def undo(self) -> bool:
        done = super().undo()
        self._sync()
        return done

    def redo(self) -> bool:
        done = super().redo()
        self._sync()
        return done

    @property
    def puppet(self) -> Puppet:
        """The puppet of the current state (the active part's edits stored back)."""
        return puppet_of(self.settled())

    # -- parts -----------------------------------------------------------------------------
    def select_part(self, name: str) -> State:
        """Make ``name`` the active part (one undo step); the part left keeps its edits."""
        s = self.settled()
        puppet = puppet_of(s)
        if name not in puppet.names:
            raise EditorError(f"there is no part {name!r}; the parts are {list(puppet.names)}.")
        new = part_state(puppet, name, time=s.time)
        return self.commit(replace(new, method=s.method, pins=() if name != s.active else s.pins))

    def _with_puppet(self, puppet: Puppet) -> State:
        s = self.settled()
        return self.commit(replace(s, puppet=puppet))

    def set_part(self, name: str, **changes) -> State:
        """Change ``visible``, ``parent`` or ``clip`` of part ``name`` (one undo step; a
        parent or clip ``None`` or ``""``: none). A cycle or an unknown name is refused."""
        allowed = {"visible", "parent", "clip", "opacity"}
        bad = sorted(set(changes) - allowed)
        if bad:
            raise EditorError(f"a part's {bad[0]!r} cannot be set here; set {sorted(allowed)}.")
        for k in ("parent", "clip"):
            if k in changes and not changes[k]:
                changes[k] = None
        puppet = puppet_of(self.settled())
        if name not in puppet.names:
            raise EditorError(f"there is no part {name!r}; the parts are {list(puppet.names)}.")
        try:
            new = puppet.replace_part(name, **changes)
        except ValueError as exc:
            raise EditorError(str(exc)) from None
        return self._with_puppet(new)

    def move_part(self, name: str, step: int) -> State:
        """Move part ``name`` ``step`` places up (+, drawn later) or down (-) in the draw
        order (one undo step). The puppet's base order changes; where order keys exist, the
        key in force at the current time is changed instead (use :meth:`key_order`)."""
        s = self.settled()
        puppet = puppet_of(s)
        order = _order_now(puppet, s.time)
        i = order.index(name) if name in order else -1
        if i < 0:
            raise EditorError(f"there is no part {name!r}; the parts are {list(puppet.names)}.")
        j = min(max(i + int(step), 0), len(order) - 1)
        if j == i:
            raise EditorError(f"part {name!r} is already at the {'top' if j else 'bottom'}.")
        order.insert(j, order.pop(i))
        if puppet.order_keys:
            return self.key_order(order)
        parts = [puppet.parts[puppet.index(n)] for n in order]
        return self._with_puppet(replace(puppet, parts=parts))

    def key_order(self, order=None) -> State:
        """An order key at the current time (one undo step): ``order`` (part names, bottom
        first), default the order in force now; an existing key at that time is replaced."""
        s = self.settled()
        puppet = puppet_of(s)
        order = _order_now(puppet, s.time) if order is None else list(order)
        try:
            key = OrderKey(s.time, order)
        except ValueError as exc:
            raise EditorError(str(exc)) from None
        keys = [k for k in puppet.order_keys if k.time != s.time] + [key]
        keys.sort(key=lambda k: k.time)
        try:
            new = replace(puppet, order_keys=tuple(keys))
        except ValueError as exc:
            raise EditorError(str(exc)) from None
        return self._with_puppet(new)

    def delete_order_key(self, time: float) -> State:
        s = self.settled()
        puppet = puppet_of(s)
        keys = [k for k in puppet.order_keys if k.time != time]
        if len(keys) == len(puppet.order_keys):
            raise EditorError(f"there is no order key at {time:g} s.")
        return self._with_puppet(replace(puppet, order_keys=tuple(keys)))

    def parts_json(self) -> dict:
        """What the parts panel shows: the parts in the draw order now (bottom first), the
        active part and the order keys."""
        s = self.state
        puppet = s.puppet
        order = _order_now(puppet, s.time)
        parts = []
        for n in order:
            p: Part = puppet.parts[puppet.index(n)]
            parts.append({"name": n, "visible": p.visible, "parent": p.parent, "clip": p.clip})
        keys = [{"time": k.time, "order": list(k.order)} for k in puppet.order_keys]
        return {"active": s.active, "parts": parts, "order_keys": keys}

    # -- pictures and files ----------------------------------------------------------------
    def frame(self, state: State | None = None) -> np.ndarray:
        """The composited canvas ``(H, W, 4)`` of a state at its time, the active part in its
        current pose: :func:`diffffd.render_puppet`'s frame."""
        from diffffd._animate import RenderSettings
        from diffffd._rig import render_puppet

        s = self.settled() if state is None else state
        puppet = replace(puppet_of(s, pose_at=s.time), levels=self.levels)
        pb = s.playback if s.playback is not None else Playback()
        render = RenderSettings(background=None, antialias=pb.antialias)
        return dict(render_puppet(puppet, [s.time], render=render))[0]

    def load_scene(self, scene) -> State:
        """Replace the document by a loaded puppet (undoable; e.g. a recovery file), its top
        part active."""
        if not isinstance(scene, Puppet):
            raise EditorError("a puppet document opens puppet scenes (format 2.0) only.")
        state = part_state(scene, scene.names[-1])
        self.surface(state.mesh)
        return self.commit(state)

    def scene(self, state: State | None = None):
        """The puppet to save (scene 2.0)."""
        s = self.settled() if state is None else state
        return replace(puppet_of(s), levels=self.levels)

    def save(self, path: Path) -> Path:
        from diffffd._io.puppetfile import save_puppet

        out = save_puppet(path, self.scene())
        self.saved_version = self.version
        return out


def puppet_document(puppet: Puppet, *, path: Path, levels: int | None = None) -> PuppetDocument:
    """The document that edits ``puppet`` (read from ``path``), its top part active."""
    if not puppet.parts:
        raise EditorError(f"{path}: the puppet has no parts.")
    lv = puppet.levels if levels is None else levels
    state = part_state(puppet, puppet.names[-1])
    canvas = np.zeros((*puppet.shape, 4))
    return PuppetDocument(image=canvas, image_path=Path(path).resolve(), levels=lv, state=state)


def part_edit(document: Document, op: str, f: dict) -> None:
    """Apply a page's part op (``part_select``, ``part_set``, ``part_move``, ``order_key``,
    ``delete_order_key``; fields as :data:`diffffd._editor.protocol.OPS` checks them)."""
    if not isinstance(document, PuppetDocument):
        raise EditorError(
            f"{op}: this document is one picture, not a puppet; open a layered picture."
        )
    if op == "part_select":
        document.select_part(f["name"])
    elif op == "part_set":
        changes = {k: f[k] for k in ("visible", "parent", "clip") if f.get(k) is not None}
        document.set_part(f["name"], **changes)
    elif op == "part_move":
        document.move_part(f["name"], f["step"])
    elif op == "order_key":
        document.key_order()
    elif op == "delete_order_key":
        document.delete_order_key(f["time"])
    else:  # pragma: no cover (OPS and PART_OPS disagree)
        raise EditorError(f"op {op!r} is not a part op.")


#: The page's part ops (handled by :func:`part_edit`).
PART_OPS = frozenset({"part_select", "part_set", "part_move", "order_key", "delete_order_key"})
