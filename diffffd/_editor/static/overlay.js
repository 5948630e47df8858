// The 2D overlay over the picture: control mesh, tags and pins, the selection and its
// tension/normal handle, ghost points, the limit border, folded (inverted) finest
// triangles, and the clicks of a tool in progress.

import { S, hasMesh, shownPoints, tagSlot } from './doc.js';
import { vertexFaces } from './gl.js';

export class Overlay {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext('2d', { willReadFrequently: true });
    this.scale = 1;
  }

  // CSS size (px) of the stage; the overlay matches it at device resolution.
  resize(cssW, cssH) {
    const dpr = window.devicePixelRatio || 1;
    this.canvas.style.width = `${cssW}px`;
    this.canvas.style.height = `${cssH}px`;
    this.canvas.width = Math.round(cssW * dpr);
    this.canvas.height = Math.round(cssH * dpr);
    this.scale = (cssW / S.size[0]) * dpr;
    this.dpr = dpr;
  }

  // Image pixel (x, y) -> overlay canvas pixel.
  X(x) { return (x + 0.5) * this.scale; }
  Y(y) { return (y + 0.5) * this.scale; }

  draw() {
    const c = this.ctx;
    c.clearRect(0, 0, this.canvas.width, this.canvas.height);
    if (!hasMesh()) { this.drawClicks(); return; }
    const pts = shownPoints();
    const pose = S.mode === 'pose';
    if (this.under) this.under(c, this);  // (select.js: the onion skin)
    if (pose && S.overlays.folds) this.drawFolds();
    if (pose && S.overlays.border) this.drawBorder();
    if (S.overlays.mesh) this.drawMesh(pts);
    if (pose && S.overlays.ghosts) this.drawGhosts(pts);
    this.drawPoints(pts);
    this.drawHandle(pts);  // (rest mode: the rest tension/normal)
    this.drawClicks();
    if (this.extra) this.extra(c, this);  // (select.js: selection, pivot, soft radius, box)
  }

  drawMesh(pts) {
    const c = this.ctx;
    const tri = S.doc.mesh.triangles;
    const layers = S.doc.mesh.layers;
    c.lineWidth = 1 * this.dpr;
    c.strokeStyle = 'rgba(120, 220, 255, 0.75)';
    if (this.edgesOf !== S.doc.mesh) {  // each edge once (cached per mesh)
      const seen = new Set(), edges = [];
      const n = pts.length;
      for (const [a, b, d] of tri) {
        for (const [u, v] of [[a, b], [b, d], [d, a]]) {
          const key = u < v ? u * n + v : v * n + u;
          if (!seen.has(key)) { seen.add(key); edges.push(u, v); }
        }
      }
      this.edges = edges;
      this.edgesOf = S.doc.mesh;
    }
    const E = this.edges;
    c.beginPath();
    for (let i = 0; i < E.length; i += 2) {
      c.moveTo(this.X(pts[E[i]][0]), this.Y(pts[E[i]][1]));
      c.lineTo(this.X(pts[E[i + 1]][0]), this.Y(pts[E[i + 1]][1]));
    }
    c.stroke();
    if (S.mode === 'rest' && layers.some((l) => l !== 0)) {
      for (let f = 0; f < tri.length; f++) {
        if (layers[f] === 0) continue;
        const hue = (layers[f] * 67) % 360;
        c.fillStyle = `hsla(${hue}, 80%, 55%, 0.25)`;
        const [a, b, d] = tri[f];
        c.beginPath();
        c.moveTo(this.X(pts[a][0]), this.Y(pts[a][1]));
        c.lineTo(this.X(pts[b][0]), this.Y(pts[b][1]));
        c.lineTo(this.X(pts[d][0]), this.Y(pts[d][1]));
        c.fill();
      }
    }
  }

  drawPoints(pts) {
    const c = this.ctx;
    const r = 3 * this.dpr;
    const tagged = new Set(S.doc.mesh.interpolating.map((t) => t.vertex));
    const pins = new Set(S.doc.pins);
    // one path per kind of mark (a draw call each, not one per point)
    const plain = new Path2D(), tags = new Path2D(), pinned = new Path2D();
    for (let i = 0; i < pts.length; i++) {
      const x = this.X(pts[i][0]), y = this.Y(pts[i][1]);
      if (tagged.has(i)) tags.rect(x - r, y - r, 2 * r, 2 * r);
      else { plain.moveTo(x + r * 0.8, y); plain.arc(x, y, r * 0.8, 0, 2 * Math.PI); }
      if (pins.has(i)) { pinned.moveTo(x + 2 * r, y); pinned.arc(x, y, 2 * r, 0, 2 * Math.PI); }
    }
    c.fillStyle = '#66ddff'; c.fill(plain);
    c.fillStyle = '#ffcc33'; c.fill(tags);
    c.strokeStyle = '#ff5555'; c.lineWidth = 2 * this.dpr; c.stroke(pinned);
    const v = S.selected;
    if (v >= 0 && v < pts.length) {
      const x = this.X(pts[v][0]), y = this.Y(pts[v][1]);
      c.strokeStyle = '#ffffff'; c.lineWidth = 1.5 * this.dpr;
      c.strokeRect(x - 2 * r, y - 2 * r, 4 * r, 4 * r);
    }
  }

  drawGhosts(pts) {
    const f = S.frame, t = S.topology;
    if (!f || !t || f.ghosts.length !== 2 * t.ghostOwner.length) return;
    const c = this.ctx;
    c.strokeStyle = 'rgba(255, 170, 60, 0.7)';
    c.fillStyle = 'rgba(255, 170, 60, 0.9)';
    c.lineWidth = 1 * this.dpr;
    c.beginPath();
    for (let j = 0; j < t.ghostOwner.length; j++) {
      const o = t.ghostOwner[j];
      if (o >= pts.length) continue;
      c.moveTo(this.X(pts[o][0]), this.Y(pts[o][1]));
      c.lineTo(this.X(f.ghosts[2 * j]), this.Y(f.ghosts[2 * j + 1]));
    }
    c.stroke();
    const r = 2 * this.dpr;
    for (let j = 0; j < t.ghostOwner.length; j++) {
      c.fillRect(this.X(f.ghosts[2 * j]) - r, this.Y(f.ghosts[2 * j + 1]) - r, 2 * r, 2 * r);
    }
  }

  drawBorder() {
    const f = S.frame, t = S.topology;
    if (!f || !t) return;
    const c = this.ctx, P = f.finest;
    c.strokeStyle = 'rgba(120, 255, 120, 0.9)';
    c.lineWidth = 1.5 * this.dpr;
    c.beginPath();
    for (const loop of t.loops) {
      if (!loop.length) continue;
      c.moveTo(this.X(P[2 * loop[0]]), this.Y(P[2 * loop[0] + 1]));
      for (let i = 1; i < loop.length; i++) c.lineTo(this.X(P[2 * loop[i]]), this.Y(P[2 * loop[i] + 1]));
      c.closePath();
    }
    c.stroke();
  }

  drawFolds() {
    const folds = foldedTriangles();
    if (!folds.length) return;
    const f = S.frame, t = S.topology, P = f.finest, T = t.triangles;
    const c = this.ctx;
    c.fillStyle = 'rgba(255, 40, 40, 0.55)';
    c.beginPath();
    for (const k of folds) {
      const a = T[3 * k], b = T[3 * k + 1], d = T[3 * k + 2];
      c.moveTo(this.X(P[2 * a]), this.Y(P[2 * a + 1]));
      c.lineTo(this.X(P[2 * b]), this.Y(P[2 * b + 1]));
      c.lineTo(this.X(P[2 * d]), this.Y(P[2 * d + 1]));
      c.closePath();
    }
    c.fill();
  }

  drawHandle(pts) {
    const h = handleGeometry(pts, this.scale);
    if (!h) return;
    const c = this.ctx;
    c.strokeStyle = '#ffee88';
    c.lineWidth = 2 * this.dpr;
    c.beginPath();
    c.moveTo(this.X(2 * h.p[0] - h.knob[0]), this.Y(2 * h.p[1] - h.knob[1]));
    c.lineTo(this.X(h.knob[0]), this.Y(h.knob[1]));
    c.stroke();
    c.fillStyle = '#ffee88';
    c.beginPath();
    c.arc(this.X(h.knob[0]), this.Y(h.knob[1]), 5 * this.dpr, 0, 2 * Math.PI);
    c.fill();
  }

  drawClicks() {
    const c = this.ctx;
    const r = 3 * this.dpr;
    if (S.polyline.length) {
      c.strokeStyle = '#ff66cc'; c.lineWidth = 2 * this.dpr;
      c.beginPath();
      S.polyline.forEach(([x, y], i) => (i ? c.lineTo(this.X(x), this.Y(y)) : c.moveTo(this.X(x), this.Y(y))));
      c.stroke();
    }
    c.fillStyle = '#ff66cc';
    for (const [x, y] of S.clicks) c.fillRect(this.X(x) - r, this.Y(y) - r, 2 * r, 2 * r);
    c.strokeStyle = '#cc99ff'; c.lineWidth = 1.5 * this.dpr;
    for (const [sx, sy, tx, ty] of S.landmarks) {
      c.beginPath(); c.moveTo(this.X(sx), this.Y(sy)); c.lineTo(this.X(tx), this.Y(ty)); c.stroke();
      c.strokeRect(this.X(tx) - r, this.Y(ty) - r, 2 * r, 2 * r);
    }
    if (S.landmarkHalf) {
      const [x, y] = S.landmarkHalf;
      c.strokeRect(this.X(x) - r, this.Y(y) - r, 2 * r, 2 * r);
    }
  }
}

// Finest triangles with non-positive signed area at the current pose (folds). Kept per
// triangle from frame to frame: a delta frame re-tests only the triangles of its moved
// vertices.
let foldCache = null;  // {topology, frame, flags (per triangle), count, list}

export function foldedTriangles() {
  const f = S.frame, t = S.topology;
  if (!f || !t || !f.finest || f.finest.length !== t.rest.length) return [];
  const c = foldCache;
  if (c && c.topology === t && c.frame === f) return c.list;
  const P = f.finest, T = t.triangles, M = T.length / 3;
  const folded = (k) => {
    const a = 2 * T[3 * k], b = 2 * T[3 * k + 1], d = 2 * T[3 * k + 2];
    return (P[b] - P[a]) * (P[d + 1] - P[a + 1]) - (P[b + 1] - P[a + 1]) * (P[d] - P[a]) <= 0;
  };
  let flags, count = 0;
  if (c && c.topology === t && f.base === c.frame && f.indices) {
    flags = c.flags;
    count = c.count;
    const { start, faces } = vertexFaces(T, t.rest.length / 2);
    for (const v of f.indices) {
      for (let q = start[v]; q < start[v + 1]; q++) {
        const k = faces[q], now = folded(k) ? 1 : 0;
        count += now - flags[k];
        flags[k] = now;
      }
    }
  } else {
    flags = new Uint8Array(M);
    for (let k = 0; k < M; k++) if (folded(k)) { flags[k] = 1; count += 1; }
  }
  const list = [];
  if (count) for (let k = 0; k < M; k++) if (flags[k]) list.push(k);
  foldCache = { topology: t, frame: f, flags, count, list };
  return list;
}

// The tension/normal handle of the selected tagged vertex in pose mode: a line through the
// vertex along its ghost line (g - P = R(normal) b / tension, b the offset at tension 1 and
// normal 0). The knob sits at P + hs (g - P); hs keeps it at least 30 screen px out.
export function handleGeometry(pts, scale) {
  const v = S.selected;
  const j = tagSlot(v);
  const f = S.mode === 'rest' ? S.restGhosts : S.frame;  // rest: the rest mesh's ghosts
  if (j < 0 || !f || f.bases.length <= 2 * j || v >= pts.length) return null;
  const b = [f.bases[2 * j], f.bases[2 * j + 1]];
  const blen = Math.hypot(b[0], b[1]);
  if (!(blen > 0)) return null;
  const owner = S.mode === 'rest' ? f.owner : S.topology ? S.topology.ghostOwner : [];
  const g = owner.indexOf(v);
  if (g < 0 || f.ghosts.length <= 2 * g + 1) return null;
  const p = pts[v];
  const off = [f.ghosts[2 * g] - p[0], f.ghosts[2 * g + 1] - p[1]];
  const hs = (S.handle && S.handle.hs) || Math.max(1, 30 / (blen * (scale / (window.devicePixelRatio || 1))));
  const knob = (S.handle && S.handle.at) || [p[0] + hs * off[0], p[1] + hs * off[1]];
  return { p, b, hs, knob };
}

// Tension and normal that put the knob at image point (x, y).
export function handleValues(h, x, y) {
  const d = [(x - h.p[0]) / h.hs, (y - h.p[1]) / h.hs];
  const dl = Math.hypot(d[0], d[1]);
  if (!(dl > 1e-9)) return null;
  const normal = Math.atan2(h.b[0] * d[1] - h.b[1] * d[0], h.b[0] * d[0] + h.b[1] * d[1]);
  const tension = Math.min(1000, Math.max(0.001, Math.hypot(h.b[0], h.b[1]) / dl));
  return { tension, normal };
}
