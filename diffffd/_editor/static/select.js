// Selection tools: box and lasso multi-select (Shift adds, Ctrl/Alt removes), the selection
// moved (G, or a drag of a selected point), rotated (E) and scaled (S) about its pivot (the
// centroid, or where the pivot cross was dragged), soft selection (O: points within the
// falloff radius follow with weight w = (1 - (d/r)^2)^2, d their distance to the nearest
// selected point; the wheel or the radius field sets r), the onion skin of the previous and
// next keys, and the rest-mode tension/normal handle's ghosts. Each transform is one
// `move_points` edit (start, moves, end: one undo step); the server applies pins in pose mode.

import { S, changed, hasMesh, onChange, shownPoints } from './doc.js';

const PICK_PX = 10;
const $ = (id) => document.getElementById(id);

// the falloff (README, "The editor"): 1 at the selection, 0 from the radius on, smooth
export function softWeight(d, r) {
  if (!(r > 0)) return d <= 0 ? 1 : 0;
  const t = Math.min(1, d / r);
  return (1 - t * t) ** 2;
}

export class Selection {
  constructor(tools) {
    this.tools = tools;
    this.canvas = tools.canvas;
    this.net = tools.net;
    this.ui = tools.ui;
    S.sel = new Set();
    S.pivot = null;        // [x, y] image px; null: the selection's centroid
    S.soft = false;
    S.softRadius = 20;     // image px
    S.onion = false;
    S.band = null;         // {kind: 'box'|'lasso', pts: [[x, y], ...], how: 'set'|'add'|'remove'}
    S.xform = null;        // a transform in progress
    S.preview = null;      // rest mode: Map vertex -> [x, y] shown while transforming
    S.restGhosts = null;   // {ghosts, bases, owner, version} of the rest mesh
    this.pointer = null;   // last pointer position over the canvas (image px)
    this.pivotDrag = false;
    this.canvas.addEventListener('pointermove', (e) => { this.pointer = tools.toImage(e); });
    this.canvas.addEventListener('wheel', (e) => this.wheel(e), { passive: false });
    this.net.on('rest_ghosts', (m) => {
      S.restGhosts = { ghosts: m.ghosts, bases: m.bases, owner: m.owner, version: m.version };
      changed('restghosts');
    });
    onChange((what) => {
      if (what === 'doc') this.docChanged();
      if (what === 'mode') { this.cancel(); this.askRestGhosts(); }
    });
    const radius = $('soft-radius');
    if (radius) {
      radius.value = String(S.softRadius);
      radius.addEventListener('change', () => {
        const r = Number(radius.value);
        if (r > 0) { S.softRadius = r; this.retarget(); changed('soft'); }
      });
    }
    const soft = $('soft');
    if (soft) soft.addEventListener('change', () => { S.soft = soft.checked; this.retarget(); changed('soft'); });
    const onion = $('ov-onion');
    if (onion) onion.addEventListener('change', () => { S.onion = onion.checked; changed('onion'); });
    tools.overlay.under = (c, ov) => this.drawOnion(c, ov);
    tools.overlay.extra = (c, ov) => this.draw(c, ov);
  }

  // -- the selection ---------------------------------------------------------------------
  selection() {
    if (S.sel.size) return [...S.sel];
    return S.selected >= 0 ? [S.selected] : [];
  }

  setSelection(set) {
    S.sel = set;
    S.pivot = null;
    S.selected = set.size === 1 ? [...set][0] : -1;
    this.showInfo();
    changed('selection');
  }

  showInfo() {
    const el = $('multi-info');
    if (el) el.textContent = S.sel.size > 1 ? `${S.sel.size} points selected` : '';
  }

  docChanged() {
    const n = hasMesh() ? S.doc.mesh.points.length : 0;
    if ([...S.sel].some((v) => v >= n)) { S.sel = new Set(); S.pivot = null; this.showInfo(); }
    this.askRestGhosts();
  }

  askRestGhosts() {
    if (S.mode !== 'rest' || !hasMesh()) return;
    if (S.restGhosts && S.restGhosts.version === S.version) return;
    if (this.asked === S.version) return;
    this.asked = S.version;
    this.net.send('rest_ghosts');
  }

  // positions the transform starts from: the document's own (float64), as the server has them
  basePoints() {
    if (S.mode === 'rest') return S.doc.mesh.points;
    return S.doc.pose ? S.doc.pose.points : shownPoints();
  }

  centroid(pts, sel) {
    let x = 0, y = 0;
    for (const v of sel) { x += pts[v][0]; y += pts[v][1]; }
    return [x / sel.length, y / sel.length];
  }

  pivot() {
    const sel = this.selection();
    if (S.pivot) return S.pivot;
    if (!sel.length || !hasMesh()) return null;
    return this.centroid(this.basePoints(), sel);
  }

  // -- pointer -----------------------------------------------------------------------------
  // First look at every pointer press: a transform in progress ends (left: apply, right:
  // cancel). True: the press is taken.
  modal(e) {
    if (!S.xform) return false;
    if (e.button === 2) { this.cancel(); return true; }
    if (e.button === 0) { this.confirm(); return true; }
    return true;
  }

  // A press of the drag or lasso tool at image (x, y) that selects, moves the pivot, or grabs
  // the selection. True: taken (the single-point drag does not run).
  down(e, x, y) {
    const tool = S.tool;
    if (tool !== 'drag' && tool !== 'lasso') return false;
    const how = e.shiftKey ? 'add' : (e.ctrlKey || e.metaKey || e.altKey) ? 'remove' : 'set';
    const piv = this.selection().length > 1 ? this.pivot() : null;
    if (piv && Math.hypot(piv[0] - x, piv[1] - y) * this.tools.zoom() < PICK_PX && how === 'set') {
      this.pivotDrag = true;
      this.canvas.setPointerCapture(e.pointerId);
      return true;
    }
    if (tool === 'lasso') { this.startBand('lasso', x, y, how, e); return true; }
    const v = this.tools.nearestVertex(x, y);
    if (v < 0) { this.startBand('box', x, y, how, e); return true; }
    if (how !== 'set') {
      const sel = new Set(this.selection());
      if (how === 'add') sel.add(v); else sel.delete(v);
      this.setSelection(sel);
      return true;
    }
    if (S.sel.size > 1 && S.sel.has(v)) {  // a drag of a selected point moves them all
      this.canvas.setPointerCapture(e.pointerId);
      this.begin('move', [x, y], { mouse: true, cx: e.clientX, cy: e.clientY });
      return true;
    }
    S.sel = new Set([v]);  // the single-point drag goes on (tools.js)
    S.pivot = null;
    this.showInfo();
    return false;
  }

  startBand(kind, x, y, how, e) {
    S.band = { kind, pts: [[x, y]], how, cx: e.clientX, cy: e.clientY, moved: false };
    this.canvas.setPointerCapture(e.pointerId);
    changed('band');
  }

  move(e) {
    if (!S.band && !S.xform && !this.pivotDrag) return false;
    const [x, y] = this.tools.toImage(e);
    this.pointer = [x, y];
    if (this.pivotDrag) { S.pivot = [x, y]; changed('pivot'); return true; }
    if (S.band) {
      const b = S.band;
      if (!b.moved && e.clientX === b.cx && e.clientY === b.cy) return true;
      b.moved = true;
      if (b.kind === 'box') b.pts = [b.pts[0], [x, y]];
      else b.pts.push([x, y]);
      changed('band');
      return true;
    }
    this.update([x, y], e.timeStamp);
    return true;
  }

  up(e) {
    if (this.pivotDrag) { this.pivotDrag = false; return true; }
    if (S.band) {
      const b = S.band;
      S.band = null;
      if (!b.moved) {  // a click on nothing: the selection is cleared (a plain click)
        if (b.how === 'set') this.setSelection(new Set());
        else changed('band');
        return true;
      }
      const inside = this.inside(b);
      const sel = b.how === 'set' ? new Set() : new Set(this.selection());
      for (const v of inside) { if (b.how === 'remove') sel.delete(v); else sel.add(v); }
      this.setSelection(sel);
      return true;
    }
    if (S.xform && S.xform.mouse) {
      if (e.type === 'pointerup') this.update(this.tools.toImage(e), e.timeStamp);
      this.confirm();
      return true;
    }
    return !!S.xform;
  }

  inside(b) {
    const pts = shownPoints();
    const out = [];
    if (b.kind === 'box') {
      const [[x0, y0], [x1, y1]] = b.pts;
      const lx = Math.min(x0, x1), hx = Math.max(x0, x1), ly = Math.min(y0, y1), hy = Math.max(y0, y1);
      for (let i = 0; i < pts.length; i++) {
        const [x, y] = pts[i];
        if (x >= lx && x <= hx && y >= ly && y <= hy) out.push(i);
      }
      return out;
    }
    const poly = b.pts;
    if (poly.length < 3) return out;
    for (let i = 0; i < pts.length; i++) if (inPolygon(pts[i][0], pts[i][1], poly)) out.push(i);
    return out;
  }

  wheel(e) {
    if (!S.soft) return;
    e.preventDefault();
    S.softRadius = Math.max(0.5, S.softRadius * (e.deltaY > 0 ? 1 / 1.1 : 1.1));
    const f = $('soft-radius');
    if (f) f.value = String(+S.softRadius.toFixed(2));
    this.retarget();
    changed('soft');
  }

  // -- keys --------------------------------------------------------------------------------
  // True: the key is taken.
  key(e, k, mod) {
    if (S.xform) {
      if (mod) return true;
      e.preventDefault();
      const x = S.xform;
      if (k === 'escape') this.cancel();
      else if (k === 'enter') this.confirm();
      else if (k === 'backspace') { x.typed = x.typed.slice(0, -1); this.update(this.pointer, e.timeStamp); }
      else if (/^[0-9.\-]$/.test(k) && x.kind !== 'move') { x.typed += k; this.update(this.pointer, e.timeStamp); }
      return true;
    }
    if (e.altKey && !mod && k === 'g') { e.preventDefault(); this.net.send('rest_pose'); return true; }
    if (mod || e.altKey) return false;
    if (k === 'q') { this.ui.setTool('lasso'); return true; }
    if (k === 'o') {
      S.soft = !S.soft;
      const f = $('soft');
      if (f) f.checked = S.soft;
      changed('soft');
      return true;
    }
    const kinds = { g: 'move', e: 'rotate', s: 'scale' };
    if (k in kinds) {
      if (!hasMesh() || !this.selection().length) {
        this.ui.status('select points first: drag a box (V) or a lasso (Q) around them', true);
        return true;
      }
      this.begin(kinds[k], this.pointer, { mouse: false });
      return true;
    }
    if (k === 'escape' && S.sel.size) { this.setSelection(new Set()); return false; }
    return false;
  }

  // -- transforms --------------------------------------------------------------------------
  begin(kind, at, how) {
    const sel = this.selection();
    const base = this.basePoints();
    const pivot = this.pivot() || this.centroid(base, sel);
    const start = at || [pivot[0] + 20, pivot[1]];
    S.xform = { kind, sel, base, pivot, start, mouse: how.mouse, typed: '', mode: S.mode, now: start };
    this.weigh();
    const fields = this.fields('start', S.xform.vertices.map((v) => base[v]));
    if (S.mode === 'rest') this.net.send('move_points', fields);  // (no frame answers it)
    else this.tools.send('move_points', fields, performance.now(), true);
    if (S.mode === 'rest') S.preview = new Map();
    this.ui.status(kind === 'move' ? 'move: click or Enter applies, Esc cancels'
      : `${kind}: move the mouse or type a value (${kind === 'rotate' ? 'degrees' : 'factor'}); click or Enter applies, Esc cancels`);
    changed('xform');
  }

  // each moved vertex's weight: 1 for the selection, the falloff for the others (soft); in
  // pose mode an unselected pin stays (the server holds it)
  weigh() {
    const x = S.xform;
    const chosen = new Set(x.sel);
    const pins = new Set(S.doc.pins || []);
    const vertices = [...x.sel], weights = x.sel.map(() => 1);
    if (S.soft && S.softRadius > 0) {
      const P = x.base, r = S.softRadius;
      for (let i = 0; i < P.length; i++) {
        if (chosen.has(i) || (x.mode === 'pose' && pins.has(i))) continue;
        let d = Infinity;
        for (const v of x.sel) d = Math.min(d, Math.hypot(P[i][0] - P[v][0], P[i][1] - P[v][1]));
        const w = softWeight(d, r);
        if (w > 0) { vertices.push(i); weights.push(w); }
      }
    }
    x.vertices = vertices;
    x.weights = weights;
  }

  retarget() {
    if (!S.xform) return;
    this.weigh();
    this.update(S.xform.now, performance.now());
  }

  // the transform of point p (image px) for the pointer at m
  transform(p, m) {
    const x = S.xform, c = x.pivot;
    if (x.kind === 'move') return [p[0] + m[0] - x.start[0], p[1] + m[1] - x.start[1]];
    const typed = x.typed !== '' && x.typed !== '-' && x.typed !== '.' ? Number(x.typed) : NaN;
    if (x.kind === 'rotate') {
      const a = Number.isFinite(typed) ? typed * Math.PI / 180
        : Math.atan2(m[1] - c[1], m[0] - c[0]) - Math.atan2(x.start[1] - c[1], x.start[0] - c[0]);
      const cs = Math.cos(a), sn = Math.sin(a), dx = p[0] - c[0], dy = p[1] - c[1];
      return [c[0] + cs * dx - sn * dy, c[1] + sn * dx + cs * dy];
    }
    const r0 = Math.hypot(x.start[0] - c[0], x.start[1] - c[1]);
    const s = Number.isFinite(typed) ? typed : (r0 > 0 ? Math.hypot(m[0] - c[0], m[1] - c[1]) / r0 : 1);
    return [c[0] + s * (p[0] - c[0]), c[1] + s * (p[1] - c[1])];
  }

  targets(m) {
    const x = S.xform;
    return x.vertices.map((v, i) => {
      const p = x.base[v], q = this.transform(p, m), w = x.weights[i];
      return w === 1 ? q : [p[0] + w * (q[0] - p[0]), p[1] + w * (q[1] - p[1])];
    });
  }

  fields(phase, points) {
    return { phase, vertices: S.xform.vertices, points, mode: S.xform.mode };
  }

  update(m, t0) {
    const x = S.xform;
    if (!x) return;
    if (m) x.now = m;
    const pts = this.targets(x.now);
    x.last = pts;
    if (x.mode === 'rest') {
      S.preview = new Map(x.vertices.map((v, i) => [v, pts[i]]));
      changed('xform');
      return;
    }
    this.tools.send('move_points', this.fields('move', pts), t0);
  }

  confirm() {
    const x = S.xform;
    if (!x) return;
    const pts = x.last || x.vertices.map((v) => x.base[v]);
    this.finish(pts);
    if (S.pivot && x.kind === 'move') S.pivot = this.transform(S.pivot, x.now);
  }

  cancel() {
    const x = S.xform;
    if (!x) return;
    this.finish(x.vertices.map((v) => x.base[v]));  // back where it started: no edit
  }

  finish(pts) {
    this.tools.flushThen('move_points', this.fields('end', pts));
    S.xform = null;
    S.preview = null;
    this.ui.status('');
    changed('xform');
  }

  // -- drawing -----------------------------------------------------------------------------
  draw(c, ov) {
    if (!hasMesh()) return;
    const pts = shownPoints();
    const sel = this.selection();
    const dpr = ov.dpr || 1;
    if (sel.length > 1 || S.xform || (S.soft && sel.length)) {
      c.fillStyle = '#ff8c1a';
      c.beginPath();
      for (const v of sel) {
        if (v >= pts.length) continue;
        c.moveTo(ov.X(pts[v][0]) + 4.5 * dpr, ov.Y(pts[v][1]));
        c.arc(ov.X(pts[v][0]), ov.Y(pts[v][1]), 4.5 * dpr, 0, 2 * Math.PI);
      }
      c.fill();
      const p = S.xform ? S.xform.pivot : this.pivot();
      if (p) {
        const X = ov.X(p[0]), Y = ov.Y(p[1]), r = 7 * dpr;
        c.strokeStyle = '#ffffff';
        c.lineWidth = 1.5 * dpr;
        c.beginPath();
        c.moveTo(X - r, Y); c.lineTo(X + r, Y); c.moveTo(X, Y - r); c.lineTo(X, Y + r);
        c.stroke();
        if (S.soft) {
          c.setLineDash([4 * dpr, 4 * dpr]);
          c.beginPath();
          c.arc(X, Y, S.softRadius * ov.scale, 0, 2 * Math.PI);
          c.stroke();
          c.setLineDash([]);
        }
      }
    }
    const b = S.band;
    if (b && b.moved) {
      c.strokeStyle = '#ffffff';
      c.lineWidth = 1 * dpr;
      c.setLineDash([3 * dpr, 3 * dpr]);
      c.beginPath();
      if (b.kind === 'box') {
        const [[x0, y0], [x1, y1]] = b.pts;
        c.rect(ov.X(Math.min(x0, x1)), ov.Y(Math.min(y0, y1)), Math.abs(x1 - x0) * ov.scale, Math.abs(y1 - y0) * ov.scale);
      } else {
        b.pts.forEach(([x, y], i) => (i ? c.lineTo(ov.X(x), ov.Y(y)) : c.moveTo(ov.X(x), ov.Y(y))));
        c.closePath();
      }
      c.stroke();
      c.setLineDash([]);
    }
  }

  // the previous and next keys (before and after the time shown), faint, in pose mode
  drawOnion(c, ov) {
    if (!S.onion || S.mode !== 'pose' || !hasMesh() || !S.doc.keys) return;
    const { prev, next } = neighbourKeys(S.doc.keys, S.time);
    const tri = S.doc.mesh.triangles;
    const paint = (key, rgb) => {
      if (!key || key.points.length !== S.doc.mesh.points.length) return;
      const P = key.points;
      c.fillStyle = `rgba(${rgb}, 0.18)`;
      c.strokeStyle = `rgba(${rgb}, 0.45)`;
      c.lineWidth = 1 * (ov.dpr || 1);
      c.beginPath();
      for (const [a, b, d] of tri) {
        c.moveTo(ov.X(P[a][0]), ov.Y(P[a][1]));
        c.lineTo(ov.X(P[b][0]), ov.Y(P[b][1]));
        c.lineTo(ov.X(P[d][0]), ov.Y(P[d][1]));
        c.closePath();
      }
      c.fill();
      c.stroke();
    };
    paint(prev, '255, 80, 80');
    paint(next, '80, 255, 120');
  }
}

// the last key before time t and the first after it
export function neighbourKeys(keys, t) {
  let prev = null, next = null;
  for (const k of keys) {
    if (k.time < t - 1e-9 && (!prev || k.time > prev.time)) prev = k;
    if (k.time > t + 1e-9 && (!next || k.time < next.time)) next = k;
  }
  return { prev, next };
}

function inPolygon(x, y, poly) {
  let inside = false;
  for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
    const [xi, yi] = poly[i], [xj, yj] = poly[j];
    if ((yi > y) !== (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi) inside = !inside;
  }
  return inside;
}
