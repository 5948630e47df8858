// The parts panel of a puppet (diffffd._editor.puppetdoc): the parts in draw order (top
// first), the active part, show/hide, up/down, parent and clip; an order key at the time
// shown. Over the WebGL canvas (which draws the active part) it shows the composited canvas
// the server renders with diffffd.render_puppet (/api/frame) after each change.

const $ = (id) => document.getElementById(id);

export class Parts {
  constructor(net, token, { onPicture, hooks }) {
    this.net = net;
    this.token = token;
    this.onPicture = onPicture;  // (img) => the active part's picture, for the drawer
    this.hooks = hooks;
    this.picture = null;
    this.stale = false;  // the composite shown is older than the document (or the drag)
    this.busy = false;
    hooks.puppetFrames = 0;
    net.on('doc', (m) => this.doc(m));
    // a pose frame (a drag): the composite follows, one request at a time
    net.on('frame', () => { if (this.parts) { this.stale = true; this.fetchFrame(); } });
  }

  doc(m) {
    if (!m.parts) return;
    document.body.classList.add('puppet');
    $('parts').hidden = false;
    this.parts = m.parts;
    this.list(m.parts);
    if (m.picture !== this.picture) {
      this.picture = m.picture;
      this.loadPicture();
    }
    this.stale = true;
    this.fetchFrame();
  }

  async loadPicture() {
    const res = await fetch(`/api/image?token=${encodeURIComponent(this.token)}&part=${encodeURIComponent(this.picture)}`);
    if (!res.ok) return;
    const img = new Image();
    img.src = URL.createObjectURL(await res.blob());
    await img.decode();
    this.onPicture(img);
  }

  async fetchFrame() {
    if (this.busy || !this.stale) return;
    this.busy = true;
    this.stale = false;
    try {
      const res = await fetch(`/api/frame?token=${encodeURIComponent(this.token)}&n=${this.hooks.puppetFrames}`);
      if (res.ok) {
        const img = new Image();
        img.src = URL.createObjectURL(await res.blob());
        await img.decode();
        const c = $('puppet-frame');
        c.width = img.naturalWidth;
        c.height = img.naturalHeight;
        const g = c.getContext('2d');
        g.clearRect(0, 0, c.width, c.height);
        g.drawImage(img, 0, 0);
        this.hooks.puppetFrames += 1;
        this.hooks.puppetVersion = Number(res.headers.get('X-Diffffd-Version'));
      }
    } finally {
      this.busy = false;
    }
    if (this.stale) this.fetchFrame();
  }

  list(p) {
    const names = p.parts.map((q) => q.name);
    const ul = $('part-list');
    ul.replaceChildren();
    for (const q of [...p.parts].reverse()) {  // the top part first
      const li = document.createElement('li');
      li.dataset.part = q.name;
      li.classList.toggle('active', q.name === p.active);
      const pick = document.createElement('button');
      pick.className = 'part-name';
      pick.textContent = q.name;
      pick.addEventListener('click', () => this.net.send('part_select', { name: q.name }));
      const vis = document.createElement('input');
      vis.type = 'checkbox';
      vis.className = 'part-visible';
      vis.checked = q.visible;
      vis.title = 'shown';
      vis.addEventListener('change', () => this.net.send('part_set', { name: q.name, visible: vis.checked }));
      const up = document.createElement('button');
      up.className = 'part-up';
      up.textContent = '\u2191';
      up.title = 'draw later (up)';
      up.addEventListener('click', () => this.net.send('part_move', { name: q.name, step: 1 }));
      const down = document.createElement('button');
      down.className = 'part-down';
      down.textContent = '\u2193';
      down.title = 'draw earlier (down)';
      down.addEventListener('click', () => this.net.send('part_move', { name: q.name, step: -1 }));
      const choose = (cls, value, field) => {
        const s = document.createElement('select');
        s.className = cls;
        s.title = field;
        for (const n of ['', ...names.filter((x) => x !== q.name)]) {
          const o = document.createElement('option');
          o.value = n;
          o.textContent = n || `(no ${field})`;
          s.appendChild(o);
        }
        s.value = value || '';
        s.addEventListener('change', () => this.net.send('part_set', { name: q.name, [field]: s.value }));
        return s;
      };
      li.append(vis, pick, up, down, choose('part-parent', q.parent, 'parent'), choose('part-clip', q.clip, 'clip'));
      ul.appendChild(li);
    }
    const box = $('order-keys');
    box.replaceChildren();
    if (!p.order_keys.length) box.textContent = 'no order keys';
    for (const k of p.order_keys) {  // each: its time and order (bottom first), and a delete
      const row = document.createElement('div');
      row.className = 'order-key';
      row.textContent = `${k.time} s: ${k.order.join(' < ')} `;
      const del = document.createElement('button');
      del.textContent = '\u00d7';
      del.title = `delete the order key at ${k.time} s`;
      del.addEventListener('click', () => this.net.send('delete_order_key', { time: k.time }));
      row.appendChild(del);
      box.appendChild(row);
    }
  }
}
