// The page's view of the document: a mirror of what the server holds (the server owns the
// document and its undo history), the last topology and pose frames, and the page-only
// state (mode, tool, selection, clicks in progress).

export const S = {
  doc: null,          // document JSON from the server (mesh, pose, keys, pins, method)
  version: -1,
  undo: 0, redo: 0, dirty: false,
  output: '',
  size: [1, 1],       // image [W, H]
  topology: null,     // {triangles, rest, loops, ghostOwner, topology}
  frame: null,        // {finest, control, ghosts, bases, seq, topology}
  mode: 'pose',       // 'rest' (edit the net, texture coordinates) or 'pose' (deform)
  tool: 'drag',
  selected: -1,
  drag: null,         // {vertex, x, y} while dragging
  handle: null,       // tag handle drag in progress
  polyline: [],       // cut in progress
  clicks: [],         // points clicked for triangulation
  landmarks: [],      // [sx, sy, tx, ty] pairs; a half pair in landmarkHalf
  landmarkHalf: null,
  time: 0,
  overlays: { mesh: true, ghosts: true, border: true, folds: true, backdrop: false },
};

const listeners = new Set();
export function onChange(fn) { listeners.add(fn); }
export function changed(what) { for (const fn of listeners) fn(what); }

export function setDoc(msg) {
  S.doc = msg.doc;
  S.version = msg.version;
  S.undo = msg.undo;
  S.redo = msg.redo;
  S.dirty = msg.dirty;
  S.output = msg.output;
  if (msg.parts !== undefined) S.parts = msg.parts;  // a puppet's parts and order keys
  if (Array.isArray(msg.size)) S.size = msg.size;
  const n = nPoints();
  if (S.selected >= n) S.selected = -1;
  changed('doc');
}

export function hasMesh() { return !!(S.doc && S.doc.mesh); }
export function nPoints() { return hasMesh() ? S.doc.mesh.points.length : 0; }

export function tagSlot(v) {
  if (!hasMesh()) return -1;
  return S.doc.mesh.interpolating.findIndex((t) => t.vertex === v);
}

// Control point positions shown in the current mode: rest points, or the posed ones (from
// the last pose frame, which includes the result of pins).
export function shownPoints() {
  if (!hasMesh()) return [];
  if (S.mode === 'rest') return S.doc.mesh.points.map((p, i) =>
    (S.drag && S.drag.vertex === i) ? [S.drag.x, S.drag.y] : (S.preview && S.preview.get(i)) || p);
  const c = S.frame && S.frame.control;
  if (c && c.length === 2 * nPoints()) {
    const out = new Array(nPoints());
    for (let i = 0; i < out.length; i++) out[i] = [c[2 * i], c[2 * i + 1]];
    return out;
  }
  return S.doc.pose.points;
}
