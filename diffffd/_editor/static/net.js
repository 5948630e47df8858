// The socket to the server: JSON messages out, JSON and binary frames in (see protocol.py).
// Nothing that arrives is trusted: frames are checked against their declared sizes.

export const FRAME_POSE = 1;
export const FRAME_TOPOLOGY = 2;
export const FRAME_DELTA = 3;

export function parseFrame(buf) {
  if (!(buf instanceof ArrayBuffer) || buf.byteLength < 32) return null;
  const h = new Uint32Array(buf, 0, 8);
  const kind = h[0];
  if (kind === FRAME_POSE) {
    const [N, n, g, k] = [h[3], h[4], h[5], h[6]];
    if (buf.byteLength !== 32 + 8 * (N + n + g + k)) return null;
    let o = 32;
    const take = (m) => { const a = new Float32Array(buf, o, 2 * m); o += 8 * m; return a; };
    return { kind, seq: h[1], topology: h[2], finest: take(N), control: take(n),
             ghosts: take(g), bases: take(k) };
  }
  if (kind === FRAME_DELTA) {
    const [m, n, g, k, N] = [h[3], h[4], h[5], h[6], h[7]];
    if (buf.byteLength !== 32 + 4 * m + 8 * (m + n + g + k)) return null;
    const indices = new Uint32Array(buf, 32, m);
    for (let i = 0; i < m; i++) if (indices[i] >= N) return null;
    let o = 32 + 4 * m;
    const take = (c) => { const a = new Float32Array(buf, o, 2 * c); o += 8 * c; return a; };
    return { kind, seq: h[1], topology: h[2], nFinest: N, indices, values: take(m),
             control: take(n), ghosts: take(g), bases: take(k) };
  }
  if (kind === FRAME_TOPOLOGY) {
    const [N, M, L, nl, g] = [h[3], h[4], h[5], h[6], h[7]];
    if (buf.byteLength !== 32 + 4 * (3 * M + 2 * N + nl + L + g)) return null;
    let o = 32;
    const u32 = (m) => { const a = new Uint32Array(buf, o, m); o += 4 * m; return a; };
    const triangles = u32(3 * M);
    const rest = new Float32Array(buf, o, 2 * N); o += 8 * N;
    const lens = u32(nl), verts = u32(L), owner = u32(g);
    for (let i = 0; i < triangles.length; i++) if (triangles[i] >= N) return null;
    for (let i = 0; i < verts.length; i++) if (verts[i] >= N) return null;
    const loops = []; let s = 0;
    for (const len of lens) { if (s + len > L) return null; loops.push(verts.subarray(s, s + len)); s += len; }
    return { kind, seq: h[1], topology: h[2], triangles, rest, loops, ghostOwner: owner };
  }
  return null;
}

export class Net {
  constructor(token) {
    this.token = token;
    this.seq = 1;
    this.listeners = new Map();
    this.ws = null;
  }

  on(type, fn) {
    if (!this.listeners.has(type)) this.listeners.set(type, []);
    this.listeners.get(type).push(fn);
  }

  emit(type, msg) {
    for (const fn of this.listeners.get(type) || []) fn(msg);
  }

  connect() {
    return new Promise((resolve, reject) => {
      const url = `ws://${location.host}/ws?token=${encodeURIComponent(this.token)}`;
      const ws = new WebSocket(url);
      ws.binaryType = 'arraybuffer';
      ws.onopen = () => resolve();
      ws.onerror = () => reject(new Error('the editor server cannot be reached'));
      ws.onclose = () => this.emit('closed', {});
      ws.onmessage = (ev) => {
        if (typeof ev.data === 'string') {
          let msg;
          try { msg = JSON.parse(ev.data); } catch { return; }
          if (msg && typeof msg.type === 'string') this.emit(msg.type, msg);
        } else {
          const recv = performance.now();
          const frame = parseFrame(ev.data);
          if (frame) { frame.recv = recv; frame.parsed = performance.now(); this.emit('frame', frame); }
        }
      };
      this.ws = ws;
    });
  }

  send(op, fields = {}) {
    const seq = this.seq++;
    if (this.ws && this.ws.readyState === WebSocket.OPEN) {
      this.ws.send(JSON.stringify({ op, seq, ...fields }));
    }
    return seq;
  }
}
