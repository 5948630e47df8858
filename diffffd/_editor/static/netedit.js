// Net tools with constrained edges (Rest mode), routed here by tools.js:
//  - Erase (W): click a triangle to remove it, or drag a box: every triangle whose centroid
//    is inside goes (holes and concave outlines; a removal that would break the net is
//    refused by the server with the triangle named).
//  - Connect (J): click a vertex, then another: a straight edge between them (the edges it
//    crosses are flipped, or split where they are constrained); it becomes a constraint.
//  - Outline (U): click corners; Enter closes the loop (a loop inside another is a hole);
//    Enter with no open loop, or Triangulate, meshes the Points clicked inside the outline.
// Edges connected or flipped by hand (the document's `constraints`) are drawn thick orange;
// Add and Triangulate (Enter in Points with no points clicked: re-Delaunay) keep them.

import { S, changed, hasMesh, shownPoints } from './doc.js';

export const NET_EDIT_TOOLS = new Set(['erase', 'connect', 'outline']);
export const NET_EDIT_KEYS = { w: 'erase', j: 'connect', u: 'outline' };
const BOX_MIN_PX = 4;  // a drag shorter than this (CSS px) is a click

export class NetEdit {
  constructor(tools, net, ui, overlay) {
    this.tools = tools;
    this.net = net;
    this.ui = ui;
    this.overlay = overlay;
    this.box = null;      // {x0, y0, x1, y1, cx, cy} while an Erase box is dragged
    this.first = -1;      // the first vertex of a Connect
    this.loops = [];      // closed outline loops [[x, y], ...]
    this.open = [];       // the outline loop being clicked
    const draw = overlay.draw.bind(overlay);
    overlay.draw = () => { draw(); this.draw(); };
  }

  // pointer down on the canvas (image coordinates): true when handled here
  down(e, x, y) {
    const tool = S.tool;
    if (!NET_EDIT_TOOLS.has(tool)) return false;
    if (tool === 'outline') { this.open.push([x, y]); changed('clicks'); return true; }
    if (!hasMesh()) { this.ui.status('make a net first: Auto-mesh, or Points then Triangulate', true); return true; }
    if (tool === 'erase') {
      this.box = { x0: x, y0: y, x1: x, y1: y, cx: e.clientX, cy: e.clientY };
      this.tools.canvas.setPointerCapture(e.pointerId);
      return true;
    }
    const v = this.tools.nearestVertex(x, y);
    if (v < 0) { this.ui.status('connect: click on a vertex', true); return true; }
    if (this.first < 0 || this.first === v) {
      this.first = v;
      this.ui.status(`connect: vertex ${v}; now click the other vertex`);
    } else {
      this.net.send('connect', { a: this.first, b: v });
      this.first = -1;
    }
    changed('clicks');
    return true;
  }

  move(e) {
    if (!this.box) return false;
    const [x, y] = this.tools.toImage(e);
    this.box.x1 = x; this.box.y1 = y;
    changed('clicks');
    return true;
  }

  up(e) {
    const b = this.box;
    if (!b) return false;
    this.box = null;
    const [x, y] = this.tools.toImage(e);
    let faces;
    if (Math.hypot(e.clientX - b.cx, e.clientY - b.cy) < BOX_MIN_PX) {
      const f = this.tools.faceAt(x, y);
      faces = f >= 0 ? [f] : [];
    } else {
      faces = facesInBox(Math.min(b.x0, x), Math.min(b.y0, y), Math.max(b.x0, x), Math.max(b.y0, y));
    }
    if (faces.length) this.net.send('remove_triangles', { faces });
    else this.ui.status('erase: no triangle there', true);
    changed('clicks');
    return true;
  }

  // Enter / Triangulate: true when handled here
  finish() {
    if (S.tool === 'outline' && this.open.length) {
      if (this.open.length < 3) { this.ui.status('an outline loop needs at least 3 corners', true); return true; }
      this.loops.push(this.open);
      this.open = [];
      this.ui.status(`${this.loops.length} outline loop(s): Enter or Triangulate meshes the points inside`);
      changed('clicks');
      return true;
    }
    if ((S.tool === 'outline' || S.tool === 'points') && this.loops.length) {
      this.net.send('triangulate_outline', { points: S.clicks, outline: this.loops });
      this.loops = []; S.clicks = [];
      changed('clicks');
      return true;
    }
    if (S.tool === 'points' && S.clicks.length === 0 && hasMesh()) {
      this.net.send('retriangulate');  // re-Delaunay keeping the constrained edges
      return true;
    }
    return false;
  }

  cancel() { this.box = null; this.first = -1; this.open = []; this.loops = []; }

  draw() {
    const o = this.overlay, c = o.ctx, d = o.dpr || 1;
    if (S.tool !== 'connect') this.first = -1;  // a half connection ends with its tool
    if (S.tool !== 'outline' && S.tool !== 'points' && (this.open.length || this.loops.length)) {
      this.open = []; this.loops = [];  // so does an outline (Points may mesh inside it)
    }
    const line = (pts, close) => {
      c.beginPath();
      pts.forEach(([x, y], i) => (i ? c.lineTo(o.X(x), o.Y(y)) : c.moveTo(o.X(x), o.Y(y))));
      if (close) c.closePath();
      c.stroke();
    };
    if (hasMesh() && S.mode === 'rest' && S.doc.constraints && S.doc.constraints.length) {
      const pts = shownPoints();
      c.strokeStyle = 'rgba(255, 150, 40, 0.95)'; c.lineWidth = 3 * d;
      for (const [a, b] of S.doc.constraints) if (a < pts.length && b < pts.length) line([pts[a], pts[b]], false);
    }
    c.strokeStyle = '#ff66cc'; c.lineWidth = 2 * d;
    for (const lp of this.loops) line(lp, true);
    if (this.open.length) { c.setLineDash([4 * d, 3 * d]); line(this.open, false); c.setLineDash([]); }
    if (this.first >= 0 && hasMesh()) {
      const p = shownPoints()[this.first];
      if (p) { c.strokeStyle = '#ff9628'; c.lineWidth = 2 * d; c.strokeRect(o.X(p[0]) - 7 * d, o.Y(p[1]) - 7 * d, 14 * d, 14 * d); }
    }
    if (this.box) {
      const b = this.box;
      c.strokeStyle = '#ff5555'; c.lineWidth = 1.5 * d; c.setLineDash([5 * d, 4 * d]);
      c.strokeRect(o.X(Math.min(b.x0, b.x1)), o.Y(Math.min(b.y0, b.y1)),
        Math.abs(b.x1 - b.x0) * o.scale, Math.abs(b.y1 - b.y0) * o.scale);
      c.setLineDash([]);
    }
  }
}

// triangles of the rest mesh whose centroid lies in the box (image pixels)
export function facesInBox(x0, y0, x1, y1) {
  const pts = S.doc.mesh.points, out = [];
  S.doc.mesh.triangles.forEach(([a, b, c], f) => {
    const x = (pts[a][0] + pts[b][0] + pts[c][0]) / 3, y = (pts[a][1] + pts[b][1] + pts[c][1]) / 3;
    if (x >= x0 && x <= x1 && y >= y0 && y <= y1) out.push(f);
  });
  return out;
}
