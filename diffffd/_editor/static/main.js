// The editor page: wires the socket, the document mirror, the WebGL drawer, the overlay,
// the tools, the timeline and the side panel.

import { Net } from './net.js';
import { S, changed, hasMesh, onChange, setDoc, shownPoints, tagSlot } from './doc.js';
import { Drawer } from './gl.js';
import { Overlay, foldedTriangles, handleGeometry } from './overlay.js';
import { Tools } from './tools.js';
import { Timeline } from './timeline.js';
import { NetEdit } from './netedit.js';
import { Preview } from './preview.js';
import { Parts } from './parts.js';

const $ = (id) => document.getElementById(id);
const token = new URLSearchParams(location.search).get('token') || '';
const hooks = { ready: false, frames: 0, stages: [], syncDraw: false, lastSeq: 0, errors: [], notices: [], version: -1, done: [] };
window.__diffffd = hooks;

const GL_LOST = 'WebGL context lost; restoring ...';

class UI {
  constructor(net) { this.net = net; this.standing = ''; this.sticky = ''; }

  // text '' shows the standing message (a lost WebGL context) while there is one
  status(text, error = false) {
    if (!text && this.standing) { text = this.standing; error = true; }
    const el = $('status');
    el.textContent = text;
    el.classList.toggle('error', !!error);
  }

  int(id, dflt) { const v = parseInt($(id).value, 10); return Number.isFinite(v) ? v : dflt; }
  checked(id) { return $(id).checked; }

  setTool(tool) {
    S.tool = tool;
    for (const b of document.querySelectorAll('#tools button')) b.classList.toggle('active', b.dataset.tool === tool);
    if (tool !== 'cut') S.polyline = [];
    changed('tool');
  }

  setMode(mode) {
    S.mode = mode;
    document.body.classList.toggle('mode-rest', mode === 'rest');
    document.body.classList.toggle('mode-pose', mode === 'pose');
    $('mode-banner').textContent = mode === 'rest'
      ? 'REST: editing the net (texture coordinates)' : 'POSE: deforming the picture';
    $('mode-rest').classList.toggle('active', mode === 'rest');
    $('mode-pose').classList.toggle('active', mode === 'pose');
    changed('mode');
  }

  save() { this.net.send('save', { path: $('file-path').value.trim() }); }
  setKey() { this.timeline.setKey(); }
  togglePlay() { this.timeline.togglePlay(); }
}

function loadImage(src) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error('the source picture could not be loaded'));
    img.src = src;
  });
}

async function start() {
  const net = new Net(token);
  const ui = new UI(net);
  const drawer = new Drawer($('gl'));
  const overlay = new Overlay($('overlay'));
  const tools = new Tools($('overlay'), net, overlay, ui);
  tools.netEdit = new NetEdit(tools, net, ui, overlay);  // erase, connect, outline
  hooks.netEdit = tools.netEdit;
  const timeline = new Timeline(net, ui);
  ui.timeline = timeline;
  hooks.preview = new Preview(net, ui, hooks);
  hooks.tools = tools;
  hooks.drawer = drawer;
  hooks.S = S;
  hooks.handle = () => handleGeometry(shownPoints(), overlay.scale);
  hooks.folds = () => foldedTriangles().length;
  hooks.redrawForBench = (withOverlay) => {  // redraw every pixel of the frame (benchmarks)
    drawer.draw(S.mode === 'pose' ? 'mesh' : 'picture', S.overlays.backdrop, true);
    if (withOverlay) overlay.draw();
  };


  // a large picture comes as a smaller copy; its own size (pixel coordinates) in a header
  const res = await fetch(`/api/image?token=${encodeURIComponent(token)}`);
  if (!res.ok) throw new Error('the source picture could not be loaded');
  const own = (res.headers.get('X-Diffffd-Size') || '').split(' ').map(Number);
  const img = await loadImage(URL.createObjectURL(await res.blob()));
  const ok = own.length === 2 && own.every((v) => Number.isInteger(v) && v > 0);
  S.size = ok ? own : [img.naturalWidth, img.naturalHeight];
  drawer.setImage(img, S.size);
  drawer.setSize(S.size[0], S.size[1]);
  hooks.parts = new Parts(net, token, {  // a puppet's parts panel (hidden for one picture)
    hooks, onPicture: (pic) => { drawer.setImage(pic, S.size); redraw(); } });
  $('order-key').addEventListener('click', () => net.send('order_key'));

  const layout = () => {
    const box = $('stage').getBoundingClientRect();
    const availW = Math.max(100, box.width - 20), availH = Math.max(100, window.innerHeight - box.top - 80);
    const fixed = Number(new URLSearchParams(location.search).get('zoom'));
    const zoom = fixed > 0 ? fixed : Math.max(0.1, Math.min(4, availW / S.size[0], availH / S.size[1]));
    const w = Math.round(S.size[0] * zoom), h = Math.round(S.size[1] * zoom);
    $('gl').style.width = `${w}px`;
    $('gl').style.height = `${h}px`;
    overlay.resize(w, h);
    redraw();
  };

  let scheduled = false;
  const redraw = () => {
    drawer.draw(S.mode === 'pose' && hasMesh() ? 'mesh' : 'picture', S.overlays.backdrop);
    overlay.draw();
  };
  drawer.onContextLost = () => { ui.standing = GL_LOST; ui.status(GL_LOST, true); };
  drawer.onContextRestored = () => {
    ui.standing = '';
    if ($('status').textContent === GL_LOST) ui.status('');
    redraw();  // in full: the drawer holds nothing drawn
  };
  const schedule = () => {
    if (scheduled) return;
    scheduled = true;
    requestAnimationFrame(() => { scheduled = false; overlay.draw(); });
  };

  net.on('doc', (m) => {
    if (m.partial) {  // only the fields that changed: the others are the ones held
      if (!S.doc || !m.doc || typeof m.doc !== 'object') { net.send('hello'); return; }
      m.doc = { ...S.doc, ...m.doc };
    }
    const prev = hooks.version;
    setDoc(m);
    $('undo').disabled = !m.undo;
    $('redo').disabled = !m.redo;
    $('undo').textContent = `Undo (${m.undo})`;
    $('redo').textContent = `Redo (${m.redo})`;
    $('undo').title = `Ctrl+Z: ${m.undo} edit${m.undo === 1 ? '' : 's'} to undo`;
    $('redo').title = `Ctrl+Shift+Z: ${m.redo} edit${m.redo === 1 ? '' : 's'} to redo`;
    $('history').textContent = m.dirty ? 'unsaved' : 'saved';
    if (m.doc && m.doc.time !== hooks.docTime) {  // a time the document shows (opened, gone to)
      hooks.docTime = m.doc.time;
      if (typeof m.doc.time === 'number') timeline.showTime(m.doc.time);
    }
    $('recover').hidden = !m.recovery;
    $('discard-recover').hidden = !m.recovery;
    if (!$('file-path').value) $('file-path').value = m.output;
    const backdrop = !!(m.doc.playback && m.doc.playback.background === 'source');
    if (backdrop !== S.overlays.backdrop) {
      S.overlays.backdrop = backdrop;
      $('ov-backdrop').checked = backdrop;
      redraw();
    }
    showSelection();
    // (a drag another window ended stays said until this page's next click)
    if (!ui.sticky && (!$('status').classList.contains('error') || m.version !== prev)) ui.status('');
    hooks.version = m.version;
    if (!hasMesh()) redraw();
    else schedule();
  });
  net.on('frame', (f) => {
    const arrived = performance.now();
    if (f.kind === 2) {
      S.topology = f;
      drawer.setTopology(f.triangles, f.rest);
      return;
    }
    if (!S.topology || f.topology !== S.topology.topology) return;
    if (f.kind === 3) {  // a delta against the last pose frame: applied in place
      const prev = S.frame && S.frame.finest;
      if (!prev || prev.length !== 2 * f.nFinest) { net.send('hello'); return; }
      const P = prev;
      for (let i = 0; i < f.indices.length; i++) {
        P[2 * f.indices[i]] = f.values[2 * i];
        P[2 * f.indices[i] + 1] = f.values[2 * i + 1];
      }
      f.finest = P;
      S.frame.base = null;  // one link only (no chain of old frames kept alive)
      f.base = S.frame;  // what the delta applies to (the overlay updates its folds from it)
      if (f.indices.length) hooks.deltas = (hooks.deltas || 0) + 1;
    }
    S.frame = f;
    const applied = performance.now();
    if (!drawer.setPositions(f.finest, f.kind === 3 ? f.indices : null)) return;
    const uploaded = performance.now();
    const partial = drawer.stats.partial;
    drawer.draw(S.mode === 'pose' ? 'mesh' : 'picture', S.overlays.backdrop);
    const glDrawn = performance.now();
    overlay.draw();
    const overlaid = performance.now();
    if (hooks.syncDraw) drawer.sync();  // profiling: wait for the GPU (a pixel read back)
    // per-stage times of this frame (ms): parse, apply the delta, upload, WebGL draw calls,
    // overlay, GPU wait (only with hooks.syncDraw)
    hooks.stages.push({ seq: f.seq, parse: f.parsed - f.recv,
      apply: applied - arrived, upload: uploaded - applied, gl: glDrawn - uploaded,
      overlay: overlaid - glDrawn, sync: performance.now() - overlaid,
      partial: drawer.stats.partial > partial, triangles: drawer.stats.triangles });
    if (hooks.stages.length > 5000) hooks.stages.shift();
    hooks.frames += 1;
    hooks.lastSeq = f.seq;
    tools.frameDrawn(f.seq, arrived);
    timeline.frameDrawn(f.seq);
    showSelection();
  });
  net.on('error', (m) => {
    hooks.errors.push(m.message);
    ui.status(m.message, true);
    // a refused edit: forget the local drag and redraw from the document
    S.drag = null;
    tools.inflight = null;
    timeline.scrubInflight = null;
    schedule();
  });
  net.on('notice', (m) => {
    hooks.notices.push(m.message);
    ui.status(m.message, m.drag === 'ended');
    if (m.drag === 'ended') {  // another window's edit ended this page's drag
      ui.sticky = m.message;
      S.drag = null;
      S.handle = null;
      tools.inflight = null;
      schedule();
    }
  });
  net.on('ack', () => {});
  // the server asks before a save/export replaces a file this editor did not write
  net.on('confirm', (m) => {
    if ((m.op !== 'save' && m.op !== 'export') || !m.fields || typeof m.fields !== 'object') return;
    if (window.confirm(String(m.message))) net.send(m.op, m.fields);
    else ui.status('not overwritten');
  });
  net.on('done', (m) => {
    hooks.done.push(m);
    // a fit that did not succeed, or whose inputs look wrong, says so as an error
    const warned = m.success === false || (m.warnings && m.warnings.length > 0);
    const extra = m.warnings && m.warnings.length && m.success !== false ? ` (warning: ${m.warnings.join(' ')})` : '';
    ui.status(m.message + extra, warned);
  });
  net.on('closed', () => ui.status('disconnected from the editor server; restart `diffffd edit`', true));

  onChange((what) => {
    if (what === 'mode') redraw();
    else if (what !== 'doc') schedule();
  });

  const showSelection = () => {
    const v = S.selected;
    const j = tagSlot(v);
    if (v < 0 || !hasMesh()) { $('sel-info').textContent = 'none selected'; return; }
    const tag = j >= 0 ? (S.mode === 'pose' ? 'interpolating (pose values)' : 'interpolating (rest values)') : 'not interpolating';
    $('sel-info').textContent = `vertex ${v}: ${tag}`;
    const src = S.mode === 'pose' ? S.doc.pose : null;
    const t = j < 0 ? '' : (src ? src.tension[j] : S.doc.mesh.interpolating[j].tension);
    const n = j < 0 ? '' : (src ? src.normal[j] : S.doc.mesh.interpolating[j].normal);
    if (document.activeElement !== $('tension')) $('tension').value = t === '' ? '' : String(+t.toFixed(6));
    if (document.activeElement !== $('normal')) $('normal').value = n === '' ? '' : String(+n.toFixed(6));
  };
  onChange((what) => { if (what === 'selection' || what === 'mode') showSelection(); });

  // panel
  for (const b of document.querySelectorAll('#tools button')) b.addEventListener('click', () => ui.setTool(b.dataset.tool));
  $('mode-rest').addEventListener('click', () => ui.setMode('rest'));
  $('mode-pose').addEventListener('click', () => ui.setMode('pose'));
  $('undo').addEventListener('click', () => net.send('undo'));
  $('redo').addEventListener('click', () => net.send('redo'));
  $('rest-pose').addEventListener('click', () => net.send('rest_pose'));
  $('auto-mesh').addEventListener('click', () => {
    const n = ui.int('n-points', 60);
    ui.status('meshing ...');
    const msg = { n_points: n, pin_border: ui.checked('pin-border'), whole: $('mesh-what').value, dark: ui.checked('dark') };
    const th = $('threshold').value.trim();
    if (th !== '') msg.threshold = Number(th);
    net.send('auto_mesh', msg);
  });
  $('triangulate').addEventListener('click', () => tools.finish());
  $('apply-tag').addEventListener('click', () => {
    const v = S.selected;
    if (tagSlot(v) < 0) { ui.status('select an interpolating vertex first (Tag tool: T)', true); return; }
    const tension = Number($('tension').value), normal = Number($('normal').value);
    if (!(tension > 0) || !Number.isFinite(normal)) { ui.status('tension must be > 0 and normal a number', true); return; }
    net.send('set_tag', { vertex: v, tension, normal, target: S.mode });
  });
  // the backdrop is the film's background (saved, exported): the document decides it
  $('ov-backdrop').addEventListener('change', () => {
    S.overlays.backdrop = $('ov-backdrop').checked;
    timeline.sendPlayback({ background: S.overlays.backdrop ? 'source' : 'none' });
    redraw();
  });
  for (const name of ['mesh', 'ghosts', 'border', 'folds']) {
    $(`ov-${name}`).addEventListener('change', () => { S.overlays[name] = $(`ov-${name}`).checked; redraw(); });
  }
  $('save').addEventListener('click', () => ui.save());
  $('open').addEventListener('click', () => net.send('open', { path: $('file-path').value.trim() }));
  $('overlay').addEventListener('pointerdown', () => { ui.sticky = ''; }, true);
  $('recover').addEventListener('click', () => net.send('recover'));
  $('discard-recover').addEventListener('click', () => net.send('discard_recovery'));
  $('fit').addEventListener('click', () => {
    $('fit-progress').value = 0;
    net.send('fit', { target: $('fit-target').value.trim(), landmarks: S.landmarks, max_steps: ui.int('fit-steps', 100) });
  });
  $('clear-landmarks').addEventListener('click', () => { S.landmarks = []; S.landmarkHalf = null; schedule(); });
  window.addEventListener('resize', layout);

  ui.setMode('pose');
  ui.setTool('drag');
  layout();
  await net.connect();
  net.send('hello');
  hooks.ready = true;
}

start().catch((err) => {
  const el = document.getElementById('status');
  if (el) { el.textContent = `the editor could not start: ${err.message}`; el.classList.add('error'); }
  hooks.fatal = String(err && err.message);
});
