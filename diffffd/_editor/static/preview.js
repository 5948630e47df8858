// The live auto-mesh preview and the Fix button of a refused tag (see preview.py).
//
// Preview: a change of the Net panel's points / mesh / threshold / dark / pin-border controls
// asks the server, 250 ms after the last change, for a `mesh_preview` job (auto_mesh's fields;
// it runs outside the edit lock); a newer request cancels the one running and is sent when
// that one ends. The net and the object's outlines it sends back are drawn on a canvas of
// their own over the picture (no pointer events) until Auto-mesh applies a mesh.
//
// Fix: a refusal whose message names `diffffd.fix_tag(mesh, V)` gets a Fix button next to the
// status; it sends `fix_tag` (the local edit and the tag, one undo step).

import { S } from './doc.js';

const $ = (id) => document.getElementById(id);
const DEBOUNCE_MS = 250;
const CONTROLS = ['n-points', 'threshold', 'dark', 'mesh-what', 'pin-border'];

export class Preview {
  constructor(net, ui, hooks) {
    this.net = net;
    this.ui = ui;
    this.hooks = hooks;
    hooks.previews = [];
    this.timer = null;
    this.inflight = false;  // a mesh_preview job asked for and not ended
    this.jobId = null;  // its id, once acknowledged
    this.cancelled = false;
    this.pending = null;  // the fields of the request that waits for it to end
    this.last = null;  // the preview shown
    const c = document.createElement('canvas');
    c.id = 'preview';
    c.style.cssText = 'position:absolute;left:0;top:0;pointer-events:none;';
    $('canvas-box').appendChild(c);
    this.canvas = c;
    for (const id of CONTROLS) {
      $(id).addEventListener('input', () => this.schedule());
      $(id).addEventListener('change', () => this.schedule());
    }
    net.on('ack', (m) => {
      if (m.job !== 'mesh_preview') return;
      this.jobId = m.id;
      if (this.pending) this.cancel();
    });
    net.on('preview', (m) => { this.show(m); this.ended(); });
    net.on('cancelled', (m) => { if (m.job === 'mesh_preview') this.ended(); });
    net.on('error', (m) => { if (m.job === 'mesh_preview' || (this.inflight && m.seq === this.seq)) this.ended(); });
    net.on('done', (m) => { if (m.job === 'auto_mesh') this.clear(); });
    window.addEventListener('resize', () => this.draw());
    this.fixButton(net, ui, hooks);
  }

  fields() {
    const f = {
      n_points: this.ui.int('n-points', 60),
      pin_border: this.ui.checked('pin-border'),
      whole: $('mesh-what').value,
      dark: this.ui.checked('dark'),
    };
    const th = $('threshold').value.trim();
    if (th !== '') {
      const v = Number(th);
      if (!(v >= 0 && v <= 1)) return null;  // typed half-way: wait for a number in [0, 1]
      f.threshold = v;
    }
    if (!(f.n_points >= 8)) return null;
    return f;
  }

  schedule() {
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this.request(), DEBOUNCE_MS);
  }

  request() {
    const f = this.fields();
    if (!f) return;
    if (this.inflight) {  // the newest wins: stop the running one, send this when it ends
      this.pending = f;
      if (this.jobId !== null) this.cancel();
      return;
    }
    this.send(f);
  }

  send(f) {
    this.inflight = true;
    this.jobId = null;
    this.cancelled = false;
    this.seq = this.net.send('mesh_preview', f);
  }

  cancel() {
    if (this.cancelled) return;
    this.cancelled = true;
    this.net.send('cancel', { job: 'mesh_preview', id: this.jobId });
  }

  ended() {
    this.inflight = false;
    this.jobId = null;
    if (this.pending) {
      const f = this.pending;
      this.pending = null;
      this.send(f);
    }
  }

  show(m) {
    this.last = m;
    this.hooks.previews.push({ n_points: m.n_points, n_triangles: m.triangles.length,
      outlines: m.outlines.length, points: m.points, triangles: m.triangles });
    if (this.hooks.previews.length > 50) this.hooks.previews.shift();
    this.draw();
  }

  clear() {
    this.last = null;
    this.pending = null;
    clearTimeout(this.timer);
    this.draw();
  }

  draw() {
    const box = $('overlay').getBoundingClientRect();
    const c = this.canvas;
    c.width = Math.max(1, Math.round(box.width));
    c.height = Math.max(1, Math.round(box.height));
    c.style.width = `${c.width}px`;
    c.style.height = `${c.height}px`;
    const g = c.getContext('2d');
    g.clearRect(0, 0, c.width, c.height);
    const m = this.last;
    if (!m || !S.size) return;
    const k = c.width / S.size[0];
    const at = (p) => [(p[0] + 0.5) * k, (p[1] + 0.5) * k];
    g.lineWidth = 1;
    g.strokeStyle = 'rgba(255, 220, 60, 0.55)';
    g.beginPath();
    for (const t of m.triangles) {
      const [a, b, d] = t.map((i) => at(m.points[i]));
      g.moveTo(...a); g.lineTo(...b); g.lineTo(...d); g.closePath();
    }
    g.stroke();
    g.lineWidth = 2;
    g.strokeStyle = 'rgba(60, 230, 255, 0.95)';
    for (const loop of m.outlines) {
      if (loop.length < 2) continue;
      g.beginPath();
      g.moveTo(...at(loop[0]));
      for (const p of loop.slice(1)) g.lineTo(...at(p));
      g.closePath();
      g.stroke();
    }
  }

  fixButton(net, ui, hooks) {
    const b = document.createElement('button');
    b.id = 'fix-tag';
    b.hidden = true;
    b.title = 'apply the local edit the message names, then the tag (one undo step)';
    $('status').after(b);
    let vertex = -1;
    net.on('error', (m) => {
      const hit = /fix_tag\(mesh, (\d+)\)/.exec(String(m.message));
      vertex = hit ? Number(hit[1]) : -1;
      b.hidden = vertex < 0;
      b.textContent = `Fix (tag ${vertex})`;
    });
    let version = -1;
    net.on('doc', (m) => {  // the document changed: the refusal shown is history
      if (m.version !== version && version >= 0) b.hidden = true;
      version = m.version;
    });
    b.addEventListener('click', () => {
      if (vertex < 0) return;
      b.hidden = true;
      ui.status(`fixing the tag of vertex ${vertex} ...`);
      net.send('fix_tag', { vertex });
    });
    hooks.fixTag = () => (b.hidden ? -1 : vertex);
  }
}
