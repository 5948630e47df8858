// Pointer and keyboard interaction: each tool turns clicks and drags on the overlay into
// messages to the server. Drag moves are flow-controlled: one in flight at a time, the
// newest pending move replaces older ones, so the picture follows the pointer without a queue.

import { S, changed, hasMesh, shownPoints, tagSlot } from './doc.js';
import { handleGeometry, handleValues } from './overlay.js';
import { Selection } from './select.js';
import { NET_EDIT_KEYS, NET_EDIT_TOOLS } from './netedit.js';

const PICK_PX = 10;       // pick radius in CSS pixels
const NET_TOOLS = new Set(['add', 'remove', 'flip', 'cut', 'layer', 'points']);
for (const t of NET_EDIT_TOOLS) NET_TOOLS.add(t);  // erase, connect, outline (netedit.js)

export class Tools {
  constructor(canvas, net, overlay, ui) {
    this.canvas = canvas;
    this.net = net;
    this.overlay = overlay;
    this.ui = ui;
    this.inflight = null;  // seq of the move awaiting its frame
    this.pending = null;   // {op, fields, t0}
    this.sentAt = new Map();
    this.latencies = [];   // [{event_to_drawn, event_to_presented}] in ms
    canvas.addEventListener('pointerdown', (e) => this.down(e));
    // raw pointer updates as they come (not held for the next animation frame, as
    // pointermove is), where the browser has them
    const raw = 'onpointerrawupdate' in canvas;
    canvas.addEventListener(raw ? 'pointerrawupdate' : 'pointermove', (e) => this.move(e));
    canvas.addEventListener('pointerup', (e) => this.up(e));
    canvas.addEventListener('pointercancel', (e) => this.up(e));
    canvas.addEventListener('dblclick', (e) => { e.preventDefault(); this.finish(); });
    canvas.addEventListener('contextmenu', (e) => e.preventDefault());
    window.addEventListener('keydown', (e) => this.key(e));
    this.select = new Selection(this);  // box/lasso, move/rotate/scale, soft selection
  }

  // CSS px per image px
  zoom() { return this.canvas.getBoundingClientRect().width / S.size[0]; }

  toImage(e) {
    const r = this.canvas.getBoundingClientRect();
    return [(e.clientX - r.left) / r.width * S.size[0] - 0.5,
            (e.clientY - r.top) / r.height * S.size[1] - 0.5];
  }

  nearestVertex(x, y) {
    const pts = shownPoints();
    let best = -1, bd = (PICK_PX / this.zoom()) ** 2;
    for (let i = 0; i < pts.length; i++) {
      const d = (pts[i][0] - x) ** 2 + (pts[i][1] - y) ** 2;
      if (d < bd) { bd = d; best = i; }
    }
    return best;
  }

  nearestEdge(x, y) {
    const pts = S.doc.mesh.points;
    let best = null, bd = PICK_PX / this.zoom();
    for (const [a, b, c] of S.doc.mesh.triangles) {
      for (const [u, v] of [[a, b], [b, c], [c, a]]) {
        const d = segDist(x, y, pts[u], pts[v]);
        if (d < bd) { bd = d; best = [u, v]; }
      }
    }
    return best;
  }

  faceAt(x, y) {
    const pts = S.doc.mesh.points;
    const tri = S.doc.mesh.triangles;
    for (let f = tri.length - 1; f >= 0; f--) {
      const [a, b, c] = tri[f];
      if (inTriangle(x, y, pts[a], pts[b], pts[c])) return f;
    }
    return -1;
  }

  down(e) {
    if (this.select.modal(e)) return;  // a transform in progress: a click ends it
    if (e.button !== 0) return;
    this.canvas.focus({ preventScroll: true });
    const [x, y] = this.toImage(e);
    const tool = S.tool;
    if (NET_TOOLS.has(tool) && S.mode !== 'rest') {
      this.ui.status('switch to Rest mode (R) to edit the net', true);
      return;
    }
    if (tool === 'points') { S.clicks.push([x, y]); changed('clicks'); return; }
    if (tool === 'cut') { S.polyline.push([x, y]); changed('clicks'); return; }
    if (this.netEdit && this.netEdit.down(e, x, y)) return;
    if (tool === 'landmark') { this.landmark(x, y); return; }
    if (!hasMesh()) { this.ui.status('make a net first: Auto-mesh, or Points then Triangulate', true); return; }
    if (tool === 'add') { this.net.send('add_point', { x, y }); return; }
    if (tool === 'layer') {
      const f = this.faceAt(x, y);
      if (f < 0) return;
      this.net.send('set_layer', { face: f, layer: this.ui.int('layer', 0), part: this.ui.checked('layer-part') });
      return;
    }
    if (tool === 'flip') {
      const edge = this.nearestEdge(x, y);
      if (edge) this.net.send('flip_edge', { a: edge[0], b: edge[1] });
      return;
    }
    if (tool === 'drag') {  // (rest mode: the rest tension/normal, set when it ends)
      const h = handleGeometry(shownPoints(), this.overlay.scale);
      if (h && Math.hypot(h.knob[0] - x, h.knob[1] - y) * this.zoom() < PICK_PX) {
        S.handle = { hs: h.hs, vertex: S.selected, rest: S.mode === 'rest' };
        this.canvas.setPointerCapture(e.pointerId);
        const v = handleValues(h, x, y);
        if (v && !S.handle.rest) this.send('tag_drag', { phase: 'start', vertex: S.selected, ...v }, e.timeStamp, true);
        return;
      }
    }
    if (this.select.down(e, x, y)) return;  // box/lasso, pivot, a selection's drag
    const v = this.nearestVertex(x, y);
    if (v < 0) { S.selected = -1; changed('selection'); return; }
    if (tool === 'remove') { this.net.send('remove_point', { vertex: v }); return; }
    if (tool === 'tag') { S.selected = v; this.net.send('toggle_tag', { vertex: v }); changed('selection'); return; }
    if (tool === 'pin') { this.net.send('toggle_pin', { vertex: v }); return; }
    // drag
    S.selected = v;
    const p = shownPoints()[v];
    S.drag = { vertex: v, dx: p[0] - x, dy: p[1] - y, x: p[0], y: p[1], moved: false, cx: e.clientX, cy: e.clientY };
    this.canvas.setPointerCapture(e.pointerId);
    this.send('drag', { phase: 'start', vertex: v, x: p[0], y: p[1], mode: S.mode }, e.timeStamp, true);
    changed('selection');
  }

  move(e) {
    if (this.netEdit && this.netEdit.move(e)) return;
    if (this.select.move(e)) return;
    if (!S.drag && !S.handle) return;
    const events = e.getCoalescedEvents ? e.getCoalescedEvents() : [];
    const last = events.length ? events[events.length - 1] : e;
    const [x, y] = this.toImage(last);
    if (S.handle) {
      const h = handleGeometry(shownPoints(), this.overlay.scale);
      const v = h && handleValues(h, x, y);
      if (v && S.handle.rest) { S.handle.at = [x, y]; changed('drag'); return; }
      if (v) this.send('tag_drag', { phase: 'move', vertex: S.handle.vertex, ...v }, e.timeStamp);
      return;
    }
    const d = S.drag;
    if (!d.moved && last.clientX === d.cx && last.clientY === d.cy) return;  // not moved yet
    d.x = x + d.dx; d.y = y + d.dy; d.moved = true;
    if (S.mode === 'rest') { changed('drag'); return; }
    this.send('drag', { phase: 'move', vertex: d.vertex, x: d.x, y: d.y, mode: 'pose' }, e.timeStamp);
  }

  up(e) {
    if (this.netEdit && this.netEdit.up(e)) return;
    if (this.select.up(e)) return;
    if (S.handle) {
      const [x, y] = this.toImage(e);
      const h = handleGeometry(shownPoints(), this.overlay.scale);
      const v = (h && handleValues(h, x, y)) || {};
      const j = tagSlot(S.handle.vertex);
      if (S.handle.rest) {
        if (S.handle.at && v.tension !== undefined) this.net.send('set_tag', { vertex: S.handle.vertex, tension: v.tension, normal: v.normal, target: 'rest' });
        S.handle = null;
        changed('drag');
        return;
      }
      const fields = { phase: 'end', vertex: S.handle.vertex,
        tension: v.tension ?? S.doc.pose.tension[j], normal: v.normal ?? S.doc.pose.normal[j] };
      this.flushThen('tag_drag', fields);
      S.handle = null;
      return;
    }
    const d = S.drag;
    if (!d) return;
    if (e.type === 'pointerup' && (d.moved || e.clientX !== d.cx || e.clientY !== d.cy)) {
      const [x, y] = this.toImage(e);
      d.x = x + d.dx; d.y = y + d.dy;
    }  // (a click without a move ends where it started: a selection, not an edit)
    this.flushThen('drag', { phase: 'end', vertex: d.vertex, x: d.x, y: d.y, mode: S.mode });
    S.drag = null;
  }

  // The end of a drag goes after any pending move (never dropped).
  flushThen(op, fields) {
    this.pending = null;
    this.inflight = null;
    this.net.send(op, fields);
  }

  send(op, fields, t0, force = false) {
    if (this.inflight !== null && !force) { this.pending = { op, fields, t0 }; return; }
    const seq = this.net.send(op, fields);
    if (!(op === 'drag' && fields.mode === 'rest')) {
      this.inflight = seq;
      this.sentAt.set(seq, [t0, performance.now()]);
    }
  }

  // Called by main after a pose frame is drawn.
  frameDrawn(seq, arrived) {
    const sent = this.sentAt.get(seq);
    if (sent !== undefined) {
      this.sentAt.delete(seq);
      const [t0, ts] = sent;  // pointer event time, time the message left
      const drawn = performance.now() - t0;
      requestAnimationFrame(() => {
        this.latencies.push({ drawn, presented: performance.now() - t0, arrived: arrived - t0, sent: ts - t0 });
        if (this.latencies.length > 5000) this.latencies.shift();
      });
    }
    if (this.inflight !== null && seq >= this.inflight) {
      this.inflight = null;
      if (this.pending) {
        const p = this.pending;
        this.pending = null;
        this.send(p.op, p.fields, p.t0);
      }
    }
  }

  landmark(x, y) {
    if (!S.landmarkHalf) { S.landmarkHalf = [x, y]; this.ui.status('landmark: now click its target'); }
    else { S.landmarks.push([...S.landmarkHalf, x, y]); S.landmarkHalf = null; this.ui.status(`${S.landmarks.length} landmark pairs`); }
    changed('clicks');
  }

  finish() {
    if (this.netEdit && this.netEdit.finish()) return;
    if (S.tool === 'cut' && S.polyline.length >= 2) {
      this.net.send('cut', { polyline: S.polyline });
      S.polyline = [];
      changed('clicks');
    } else if (S.tool === 'points' && S.clicks.length >= 3) {
      this.net.send('triangulate', { points: S.clicks, pin_border: this.ui.checked('pin-border') });
      S.clicks = [];
      changed('clicks');
    }
  }

  cancel() {
    S.polyline = []; S.clicks = []; S.landmarkHalf = null;
    if (this.netEdit) this.netEdit.cancel();
    changed('clicks');
  }

  key(e) {
    const t = e.target;
    const k = e.key.toLowerCase();
    const mod = e.ctrlKey || e.metaKey;
    if (isTextField(t)) {  // typing: only Ctrl+S, and Escape leaves the field
      if (mod && k === 's') { e.preventDefault(); this.ui.save(); }
      if (k === 'escape') { t.blur(); this.canvas.focus({ preventScroll: true }); }
      return;
    }
    if (this.select.key(e, k, mod)) return;  // G/E/S transforms, O soft, Q lasso
    // any other control (a button, the slider, a checkbox) keeps the shortcuts; Space and
    // Enter are the editor's, not a press of the focused button
    if (t && t !== this.canvas && (k === ' ' || k === 'enter') && !mod) e.preventDefault();
    if (mod && k === 'z') { e.preventDefault(); this.net.send(e.shiftKey ? 'redo' : 'undo'); return; }
    if (mod && k === 'y') { e.preventDefault(); this.net.send('redo'); return; }
    if (mod && k === 's') { e.preventDefault(); this.ui.save(); return; }
    if (mod || e.altKey) return;
    const tools = { v: 'drag', t: 'tag', n: 'pin', a: 'add', x: 'remove', f: 'flip', c: 'cut', l: 'layer', d: 'points', m: 'landmark' };
    if (k in tools) { this.ui.setTool(tools[k]); return; }
    if (k in NET_EDIT_KEYS) { this.ui.setTool(NET_EDIT_KEYS[k]); return; }
    if (k === 'r') { this.ui.setMode('rest'); return; }
    if (k === 'p') { this.ui.setMode('pose'); return; }
    if (k === 'k') { this.ui.setKey(); return; }
    if (k === ' ') { e.preventDefault(); this.ui.togglePlay(); return; }
    if (k === 'enter') { this.finish(); return; }
    if (k === 'escape') { this.cancel(); return; }
    if ((k === 'delete' || k === 'backspace') && S.selected >= 0 && S.mode === 'rest') {
      this.net.send('remove_point', { vertex: S.selected });
    }
  }
}

// fields that take typed text: while one has focus, letters are text, not shortcuts
const TEXT_TYPES = new Set(['text', 'number', 'search', 'email', 'url', 'password', 'tel']);
function isTextField(t) {
  if (!t || !t.tagName) return false;
  if (t.isContentEditable || t.tagName === 'TEXTAREA') return true;
  return t.tagName === 'INPUT' && TEXT_TYPES.has((t.type || 'text').toLowerCase());
}

function segDist(x, y, p, q) {
  const dx = q[0] - p[0], dy = q[1] - p[1];
  const L = dx * dx + dy * dy;
  let u = L > 0 ? ((x - p[0]) * dx + (y - p[1]) * dy) / L : 0;
  u = Math.max(0, Math.min(1, u));
  return Math.hypot(p[0] + u * dx - x, p[1] + u * dy - y);
}

function inTriangle(x, y, a, b, c) {
  const s = (p, q) => (q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0]);
  const d1 = s(a, b), d2 = s(b, c), d3 = s(c, a);
  return (d1 >= 0 && d2 >= 0 && d3 >= 0) || (d1 <= 0 && d2 <= 0 && d3 <= 0);
}
