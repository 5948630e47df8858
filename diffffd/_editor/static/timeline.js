// Keys on a timeline: set a key from the current pose, scrub (a preview from the server),
// jump to a key, play, choose the interpolation (of every key, or of the selected key: the
// segment from it to the next key), the film (fps, frames, antialiasing: the document's
// playback, saved and exported), export a GIF/MP4; progress bars (and Cancel) for the export
// and the fit.

import { S, hasMesh, onChange } from './doc.js';

const $ = (id) => document.getElementById(id);

export class Timeline {
  constructor(net, ui) {
    this.net = net;
    this.ui = ui;
    this.playing = false;
    this.scrubInflight = null;
    this.scrubPending = null;
    this.selectedKey = null;  // time of the selected key (its method is shown in #key-method)
    $('set-key').addEventListener('click', () => this.setKey());
    // the time field only says when the next key goes; it does not move the pose
    // (the slider follows it)
    $('time').addEventListener('change', () => {
      const t = Number($('time').value);
      if (t >= 0) { S.time = t; $('scrub').value = String(t); }
    });
    $('scrub').addEventListener('input', () => this.setTime(Number($('scrub').value), false));
    $('scrub').addEventListener('change', () => this.setTime(Number($('scrub').value), true));
    $('method').addEventListener('change', () => this.net.send('set_method', { method: $('method').value }));
    $('key-method').addEventListener('change', () => {
      if (this.selectedKey === null) { this.ui.status('select a key first (click it)', true); return; }
      this.net.send('set_key_method', { time: this.selectedKey, method: $('key-method').value });
    });
    $('play').addEventListener('click', () => this.togglePlay());
    // the film (saved with the scene): fps, frame count, antialiasing; the backdrop checkbox
    // is its background (main.js)
    for (const id of ['fps', 'frames', 'antialias']) {
      $(id).addEventListener('change', () => this.sendPlayback());
    }
    $('export').addEventListener('click', () => this.export());
    for (const job of ['export', 'fit']) {
      $(`${job}-cancel`).addEventListener('click', () => this.net.send('cancel', { job }));
    }
    net.on('progress', (m) => {
      const bar = $(`${m.job}-progress`);  // export and fit have a bar; auto-mesh, open: status
      if (!bar) { if (m.message) this.ui.status(`${m.job}: ${m.message}`); return; }
      bar.max = Math.max(1, m.total);
      bar.value = m.done;
      bar.title = m.message || '';
      $(`${m.job}-cancel`).hidden = false;
      if (m.message) this.ui.status(`${m.job}: ${m.message}`);
    });
    const ended = (m) => { if (m.job === 'export' || m.job === 'fit') $(`${m.job}-cancel`).hidden = true; };
    net.on('done', ended);
    net.on('error', ended);
    net.on('cancelled', (m) => {
      ended(m);
      if ($(`${m.job}-progress`)) $(`${m.job}-progress`).value = 0;
      this.ui.status(m.message);
    });
    onChange((what) => { if (what === 'doc') this.render(); });
  }

  keys() { return (S.doc && S.doc.keys) || []; }

  orderKeys() { return (S.parts && S.parts.order_keys) || []; }

  duration() {
    const k = this.keys();
    return k.length ? k[k.length - 1].time : 0;
  }

  selectKey(time) {
    this.selectedKey = time;
    this.render();
  }

  render() {
    const box = $('keys');
    box.replaceChildren();
    const keys = this.keys();
    if (!keys.some((k) => k.time === this.selectedKey)) this.selectedKey = null;
    keys.forEach((k, i) => {
      const b = document.createElement('button');
      const last = i === keys.length - 1;
      b.textContent = `${+k.time.toFixed(3)}${last ? '' : (k.method === 'linear' ? ' /' : ' ~')}`;
      b.title = `go to this key and select it (shift-click: delete it); ${last ? 'the last key' : `${k.method} to the next key`}`;
      b.className = `key ${k.method}`;
      b.dataset.time = String(k.time);
      b.classList.toggle('active', k.time === this.selectedKey);
      b.addEventListener('click', (e) => {
        if (e.shiftKey) { this.net.send('delete_key', { time: k.time }); return; }
        this.selectKey(k.time);
        this.setTime(k.time, true);
      });
      box.appendChild(b);
    });
    // a puppet's order keys on the same row, at their times among the pose keys
    for (const k of this.orderKeys()) {
      const b = document.createElement('button');
      b.textContent = `\u21c5 ${+k.time.toFixed(3)}`;
      b.title = `order key: from ${k.time} s the parts are drawn ${k.order.join(' < ')} (bottom first); click: go to it; shift-click: delete it`;
      b.className = 'key order';
      b.dataset.orderTime = String(k.time);
      b.addEventListener('click', (e) => {
        if (e.shiftKey) { this.net.send('delete_order_key', { time: k.time }); return; }
        this.setTime(k.time, true);
      });
      const after = [...box.children].find((c) => Number(c.dataset.time ?? c.dataset.orderTime) > k.time);
      box.insertBefore(b, after || null);
    }
    const sel = keys.find((k) => k.time === this.selectedKey);
    $('key-method').disabled = !sel;
    if (sel) $('key-method').value = sel.method;
    const o = this.orderKeys();  // the slider reaches the last order key too
    $('scrub').max = String(Math.max(1, this.duration() + 1, ...o.map((k) => k.time + 1)));
    if (S.doc) $('method').value = S.doc.method;
    this.showPlayback();
    if (!$('export-path').value && S.output) $('export-path').value = S.output.replace(/\.json$/i, '') + '.gif';
  }

  playback() { return (S.doc && S.doc.playback) || null; }

  showPlayback() {
    const pb = this.playback();
    if (!pb) return;
    const show = (id, v) => { if (document.activeElement !== $(id)) $(id).value = v; };
    show('fps', String(pb.fps));
    show('frames', pb.frames === null ? '' : String(pb.frames));
    $('frames').placeholder = pb.n_frames === null ? 'to last key' : `${pb.n_frames} (to last key)`;
    show('antialias', String(pb.antialias));
    $('film-note').textContent = pb.note ? '!' : '';
    $('film-note').title = pb.note || '';
    $('film-note').classList.toggle('error', !!pb.note);
  }

  // the film fields that differ from the document's playback, as a set_playback message
  playbackChanges() {
    const pb = this.playback();
    if (!pb) return {};
    const out = {};
    const fps = Number($('fps').value);
    if (Number.isFinite(fps) && fps > 0 && fps !== pb.fps) out.fps = fps;
    const text = $('frames').value.trim();
    const frames = text === '' ? 0 : Math.round(Number(text));
    if (Number.isFinite(frames) && frames >= 0 && frames !== (pb.frames || 0)) out.frames = frames;
    const aa = Math.round(Number($('antialias').value));
    if (Number.isFinite(aa) && aa >= 1 && aa !== pb.antialias) out.antialias = aa;
    return out;
  }

  sendPlayback(extra = {}) {
    const changes = { ...this.playbackChanges(), ...extra };
    if (Object.keys(changes).length) this.net.send('set_playback', changes);
  }

  // show the time the document says (no message to the server)
  showTime(t) {
    if (!Number.isFinite(t)) return;
    S.time = t;
    if (document.activeElement !== $('time')) $('time').value = String(+t.toFixed(4));
    $('scrub').value = String(t);
  }

  setTime(t, commit) {
    if (!Number.isFinite(t) || t < 0) return;
    S.time = t;
    $('time').value = String(+t.toFixed(4));
    $('scrub').value = String(t);
    if (!this.keys().length) return;
    if (commit) { this.net.send('go_to', { time: t }); return; }
    this.scrub(t);
  }

  scrub(t) {
    if (this.scrubInflight !== null) { this.scrubPending = t; return; }
    this.scrubInflight = this.net.send('scrub', { time: t });
  }

  frameDrawn(seq) {
    if (this.scrubInflight !== null && seq >= this.scrubInflight) {
      this.scrubInflight = null;
      if (this.scrubPending !== null) { const t = this.scrubPending; this.scrubPending = null; this.scrub(t); }
    }
  }

  setKey() {
    if (!hasMesh()) { this.ui.status('make a net first', true); return; }
    const t = Number($('time').value);
    if (!Number.isFinite(t) || t < 0) { this.ui.status('the key time must be a number >= 0', true); return; }
    this.selectedKey = t;  // shown once the document with the key arrives
    this.net.send('set_key', { time: t });
  }

  togglePlay() {
    if (this.playing) { this.stop(); return; }
    if (this.keys().length < 2) { this.ui.status('set at least two keys to play', true); return; }
    this.playing = true;
    $('play').textContent = 'Stop';
    const t0 = performance.now(), start = this.keys()[0].time, dur = this.duration() - start;
    const step = () => {
      if (!this.playing) return;
      const t = start + (((performance.now() - t0) / 1000) % Math.max(dur, 1e-6));
      this.setTime(t, false);
      requestAnimationFrame(step);
    };
    requestAnimationFrame(step);
  }

  stop() {
    this.playing = false;
    $('play').textContent = 'Play';
    this.setTime(S.time, true);
  }

  export() {
    const path = $('export-path').value.trim();
    if (!path) { this.ui.status('give the export path (.gif, .mp4, .glb or a folder)', true); return; }
    if (!(Number($('fps').value) > 0)) { this.ui.status('fps must be positive', true); return; }
    $('export-progress').value = 0;
    $('export-cancel').hidden = false;
    this.sendPlayback();  // fields typed but not yet sent (the socket keeps the order)
    this.net.send('export', { path });  // the document's playback: what Save writes
  }
}
