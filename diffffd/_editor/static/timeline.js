// Keys on a timeline: set a key from the current pose, scrub (a preview from the server),
// jump to a key, play, choose the interpolation, export a GIF/MP4 with a progress bar.

import { S, hasMesh, onChange } from './doc.js';

const $ = (id) => document.getElementById(id);

export class Timeline {
  constructor(net, ui) {
    this.net = net;
    this.ui = ui;
    this.playing = false;
    this.scrubInflight = null;
    this.scrubPending = null;
    $('set-key').addEventListener('click', () => this.setKey());
    // the time field only says when the next key goes; it does not move the pose
    $('time').addEventListener('change', () => { const t = Number($('time').value); if (t >= 0) S.time = t; });
    $('scrub').addEventListener('input', () => this.setTime(Number($('scrub').value), false));
    $('scrub').addEventListener('change', () => this.setTime(Number($('scrub').value), true));
    $('method').addEventListener('change', () => this.net.send('set_method', { method: $('method').value }));
    $('play').addEventListener('click', () => this.togglePlay());
    $('export').addEventListener('click', () => this.export());
    net.on('progress', (m) => {
      const bar = m.job === 'export' ? $('export-progress') : $('fit-progress');
      bar.max = Math.max(1, m.total);
      bar.value = m.done;
    });
    onChange((what) => { if (what === 'doc') this.render(); });
  }

  keys() { return (S.doc && S.doc.keys) || []; }

  duration() {
    const k = this.keys();
    return k.length ? k[k.length - 1].time : 0;
  }

  render() {
    const box = $('keys');
    box.replaceChildren();
    for (const k of this.keys()) {
      const b = document.createElement('button');
      b.textContent = `${+k.time.toFixed(3)}`;
      b.title = 'go to this key (shift-click: delete it)';
      b.className = 'key';
      b.addEventListener('click', (e) => {
        if (e.shiftKey) this.net.send('delete_key', { time: k.time });
        else this.setTime(k.time, true);
      });
      box.appendChild(b);
    }
    $('scrub').max = String(Math.max(1, this.duration() + 1));
    if (S.doc) $('method').value = S.doc.method;
    if (!$('export-path').value && S.output) $('export-path').value = S.output.replace(/\.json$/i, '') + '.gif';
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
    const fps = Number($('fps').value);
    if (!path) { this.ui.status('give the export path (.gif, .mp4 or a folder)', true); return; }
    if (!(fps > 0)) { this.ui.status('fps must be positive', true); return; }
    $('export-progress').value = 0;
    this.net.send('export', { path, fps });
  }
}
