// WebGL2 drawing of the textured finest mesh: positions in output pixels (pixel centre at
// (x, y) = (j, i), y down), texture coordinates the rest limit positions in source pixels.
//
// Partial redraws: the drawing buffer is preserved between frames, so a pose frame where
// few finest vertices moved (a drag) redraws only the pixels that can change: the scissor
// box around the moved triangles at their old and new positions, cleared and redrawn with
// every triangle whose box meets it, in the same order as a full draw. Each pixel is the
// one a full draw gives (a pixel depends only on the triangles covering its centre and their
// order), at a cost that follows the changed area instead of the whole mesh: software
// WebGL (SwiftShader) spends 0.6-1 us per triangle here, 75-120 ms for 123k finest triangles.
//
// A lost context (GPU reset, driver update, the browser reclaiming resources): no GL call is
// made until the browser restores it (the loss event is default-prevented so it may); the
// picture, triangles and positions kept on the CPU side are uploaded again then by the same
// code that creates the GL state at start-up (_create), and the next draw is a full one.

const VS = `#version 300 es
in vec2 pos;
in vec2 uvpx;
uniform vec2 outSize;
uniform vec2 texSize;
out vec2 uv;
void main() {
  uv = (uvpx + 0.5) / texSize;
  gl_Position = vec4((pos.x + 0.5) / outSize.x * 2.0 - 1.0, 1.0 - (pos.y + 0.5) / outSize.y * 2.0, 0.0, 1.0);
}`;

const FS = `#version 300 es
precision highp float;
in vec2 uv;
uniform sampler2D img;
out vec4 color;
void main() { vec4 c = texture(img, uv); color = vec4(c.rgb * c.a, 1.0); }  // over black`;

function compile(gl, type, src) {
  const s = gl.createShader(type);
  gl.shaderSource(s, src);
  gl.compileShader(s);
  // (a context lost meanwhile answers null: nothing to report, the restore starts over)
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS) && !gl.isContextLost()) throw new Error(gl.getShaderInfoLog(s));
  return s;
}

// The faces around each vertex of a triangle list (3M vertex indices, N vertices), as
// {start, faces}: the faces of vertex v are faces[start[v] .. start[v + 1]). One per list.
const adjacency = new WeakMap();
export function vertexFaces(T, N) {
  let a = adjacency.get(T);
  if (a && a.start.length === N + 1) return a;
  const start = new Uint32Array(N + 1);
  for (let i = 0; i < T.length; i++) start[T[i] + 1] += 1;
  for (let v = 0; v < N; v++) start[v + 1] += start[v];
  const fill = start.slice(0, N), faces = new Uint32Array(T.length);
  for (let i = 0; i < T.length; i++) faces[fill[T[i]]++] = (i / 3) | 0;
  a = { start, faces };
  adjacency.set(T, a);
  return a;
}

// A full draw instead of a partial one when the box to redraw covers more than this share
// of the canvas (selecting the triangles then saves little).
const PARTIAL_MAX_AREA = 0.6;
// Triangles per chunk of the triangle list whose bounding box a partial redraw tests first
// (consecutive finest triangles are mostly neighbours: children of one control face).
const CHUNK = 64;

export class Drawer {
  constructor(canvas) {
    this.canvas = canvas;
    const gl = canvas.getContext('webgl2', {
      alpha: false, antialias: false, depth: false, stencil: false,
      preserveDrawingBuffer: true,  // partial redraws draw over the last frame
      premultipliedAlpha: false,
    });
    if (!gl) throw new Error('WebGL2 is not available in this browser');
    this.gl = gl;
    this.count = 0;
    this.nVertices = 0;
    this.img = null;       // the source picture (kept to upload again after a lost context)
    this.texSize = [1, 1];
    this.topo = 0;         // bumped by setTopology
    this.rest = null;      // the texture coordinates (source pixels) of the finest vertices
    this.P = null;         // the positions in the vertex buffer (a copy)
    this.T = null;         // the triangles (3M vertex indices)
    this.sel = null;       // scratch: the triangles of a partial redraw
    this.chunkBox = null;  // [x0, y0, x1, y1] per CHUNK triangles, at the positions in P
    this.chunkSize = CHUNK;
    this.chunkMark = null; // scratch: chunks whose box is to be recomputed
    this.shown = null;     // what the drawing buffer holds (a key), null: nothing valid
    this.dirty = null;     // [x0, y0, x1, y1] in output pixels that changed since the last draw
    this.stats = { full: 0, partial: 0, skipped: 0, triangles: 0, pixels: 0 };
    this.lost = false;     // between a webglcontextlost event and its restore
    this.restores = 0;     // contexts restored (and everything uploaded again)
    this.onContextLost = () => {};      // the page's hooks: tell the user, redraw
    this.onContextRestored = () => {};
    canvas.addEventListener('webglcontextlost', (e) => {
      e.preventDefault();  // without it the browser never restores the context
      this.lost = true;
      this.shown = null;
      this.dirty = null;
      this.onContextLost();
    });
    canvas.addEventListener('webglcontextrestored', () => {
      this.lost = false;
      if (!this._create()) return;  // lost again already: wait for the next restore
      this.restores += 1;
      this.onContextRestored();
    });
    this._create();
  }

  // GL calls may be made: the context is not lost (its event may not have come yet).
  _live() { return !this.lost && !this.gl.isContextLost(); }

  // Create all GL state from scratch (program, vertex arrays, buffers, texture) and upload
  // what is kept on the CPU side (picture, triangles, positions): at start-up and after a
  // lost context is restored. The drawing buffer holds nothing then: the next draw is full.
  // False when the context is lost (again).
  _create() {
    const gl = this.gl;
    this.shown = null;
    this.dirty = null;
    if (gl.isContextLost()) return false;
    const prog = gl.createProgram();
    gl.attachShader(prog, compile(gl, gl.VERTEX_SHADER, VS));
    gl.attachShader(prog, compile(gl, gl.FRAGMENT_SHADER, FS));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS) && !gl.isContextLost()) throw new Error(gl.getProgramInfoLog(prog));
    this.prog = prog;
    this.loc = {
      pos: gl.getAttribLocation(prog, 'pos'), uvpx: gl.getAttribLocation(prog, 'uvpx'),
      outSize: gl.getUniformLocation(prog, 'outSize'), texSize: gl.getUniformLocation(prog, 'texSize'),
      img: gl.getUniformLocation(prog, 'img'),
    };
    this.mesh = this._vao();
    this.quad = this._vao();
    this.part = this._vao(this.mesh);  // the mesh's vertices, the triangles of a partial redraw
    this.tex = gl.createTexture();
    if (this.img) this._uploadImage();
    if (this.T) this._uploadTopology();
    return !gl.isContextLost();
  }

  _vao(share = null) {
    const gl = this.gl;
    const vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    const pos = share ? share.pos : gl.createBuffer();
    const uv = share ? share.uv : gl.createBuffer();
    const idx = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, pos);
    gl.enableVertexAttribArray(this.loc.pos);
    gl.vertexAttribPointer(this.loc.pos, 2, gl.FLOAT, false, 0, 0);
    gl.bindBuffer(gl.ARRAY_BUFFER, uv);
    gl.enableVertexAttribArray(this.loc.uvpx);
    gl.vertexAttribPointer(this.loc.uvpx, 2, gl.FLOAT, false, 0, 0);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, idx);
    gl.bindVertexArray(null);
    return { vao, pos, uv, idx };
  }

  setImage(img, size = null) {  // size: the picture's own (img may be a smaller copy)
    this.img = img;
    this.texSize = size || [img.naturalWidth, img.naturalHeight];
    if (this._live()) this._uploadImage();
    this.shown = null;
  }

  // The texture and the rest-mode quad from this.img.
  _uploadImage() {
    const gl = this.gl, img = this.img;
    gl.bindTexture(gl.TEXTURE_2D, this.tex);
    gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
    gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, false);
    gl.pixelStorei(gl.UNPACK_COLORSPACE_CONVERSION_WEBGL, gl.NONE);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, img);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    // The rest-mode quad: the picture itself.
    const [w, h] = this.texSize;
    const corners = new Float32Array([-0.5, -0.5, w - 0.5, -0.5, w - 0.5, h - 0.5, -0.5, h - 0.5]);
    gl.bindVertexArray(this.quad.vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.quad.pos);
    gl.bufferData(gl.ARRAY_BUFFER, corners, gl.STATIC_DRAW);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.quad.uv);
    gl.bufferData(gl.ARRAY_BUFFER, corners, gl.STATIC_DRAW);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.quad.idx);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, new Uint32Array([0, 1, 2, 0, 2, 3]), gl.STATIC_DRAW);
    gl.bindVertexArray(null);
  }

  setSize(w, h) {
    if (this.canvas.width !== w || this.canvas.height !== h) {
      this.canvas.width = w;
      this.canvas.height = h;
      this.shown = null;  // resizing clears the drawing buffer
    }
  }

  setTopology(triangles, rest) {
    this.count = triangles.length;
    this.nVertices = rest.length / 2;
    this.rest = rest;
    this.P = new Float32Array(rest);
    this.T = triangles;
    if (this._live()) this._uploadTopology();
    this.sel = new Uint32Array(triangles.length);
    const nChunks = Math.ceil(triangles.length / (3 * CHUNK));
    this.chunkBox = new Float32Array(4 * nChunks);
    this.chunkMark = new Uint8Array(nChunks);
    for (let c = 0; c < nChunks; c++) this._chunk(c);
    this.topo += 1;
    this.shown = null;
    this.dirty = null;
  }

  // The mesh's buffers from this.rest, this.P and this.T.
  _uploadTopology() {
    const gl = this.gl;
    gl.bindVertexArray(this.mesh.vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.mesh.uv);
    gl.bufferData(gl.ARRAY_BUFFER, this.rest, gl.STATIC_DRAW);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.mesh.pos);
    gl.bufferData(gl.ARRAY_BUFFER, this.P, gl.DYNAMIC_DRAW);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.mesh.idx);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, this.T, gl.STATIC_DRAW);
    gl.bindVertexArray(null);
  }

  // The bounding box of chunk c's triangles at the positions in P.
  _chunk(c) {
    const P = this.P, T = this.T, B = this.chunkBox;
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const end = Math.min(T.length, 3 * CHUNK * (c + 1));
    for (let i = 3 * CHUNK * c; i < end; i++) {
      const x = P[2 * T[i]], y = P[2 * T[i] + 1];
      if (x < x0) x0 = x;
      if (x > x1) x1 = x;
      if (y < y0) y0 = y;
      if (y > y1) y1 = y;
    }
    B[4 * c] = x0; B[4 * c + 1] = y0; B[4 * c + 2] = x1; B[4 * c + 3] = y1;
  }

  // Upload the finest positions: only the range of vertices that moved (``moved``: their
  // indices where known, e.g. from a delta frame; else found by comparison), and note the
  // box of output pixels their triangles covered before or cover now (what a partial redraw
  // redraws).
  setPositions(finest, moved = null) {
    if (!this.count || finest.length !== 2 * this.nVertices) return false;
    const P = this.P, F = finest, N = this.nVertices;
    let list = moved;
    if (!list) {
      const found = [];
      for (let i = 0; i < N; i++) if (P[2 * i] !== F[2 * i] || P[2 * i + 1] !== F[2 * i + 1]) found.push(i);
      list = found;
    }
    let lo = N, hi = -1;
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const box = (Q, v) => {
      const x = Q[2 * v], y = Q[2 * v + 1];
      if (x < x0) x0 = x;
      if (x > x1) x1 = x;
      if (y < y0) y0 = y;
      if (y > y1) y1 = y;
    };
    const { start, faces } = vertexFaces(this.T, N);
    const T = this.T, mark = this.chunkMark, chunks = [];
    for (let j = 0; j < list.length; j++) {
      const v = list[j];
      if (P[2 * v] === F[2 * v] && P[2 * v + 1] === F[2 * v + 1]) continue;
      if (v < lo) lo = v;
      if (v > hi) hi = v;
      for (let q = start[v]; q < start[v + 1]; q++) {  // its triangles, before and after
        const k = 3 * faces[q];
        for (let c = 0; c < 3; c++) { box(P, T[k + c]); box(F, T[k + c]); }
        const c = (faces[q] / CHUNK) | 0;
        if (!mark[c]) { mark[c] = 1; chunks.push(c); }
      }
    }
    if (hi < 0) return true;  // nothing moved: the buffer already holds these positions
    for (let j = 0; j < list.length; j++) { const v = list[j]; P[2 * v] = F[2 * v]; P[2 * v + 1] = F[2 * v + 1]; }
    for (const c of chunks) { mark[c] = 0; this._chunk(c); }
    if (this._live()) {  // (else P goes up whole when the context is restored)
      const gl = this.gl;
      gl.bindBuffer(gl.ARRAY_BUFFER, this.mesh.pos);
      gl.bufferSubData(gl.ARRAY_BUFFER, 8 * lo, P, 2 * lo, 2 * (hi - lo + 1));
    }
    const d = this.dirty;
    // NaN positions (never sent, but) make the box unusable: redraw all
    const ok = Number.isFinite(x0 + y0 + x1 + y1);
    this.dirty = !ok ? [-Infinity, -Infinity, Infinity, Infinity]
      : d ? [Math.min(d[0], x0), Math.min(d[1], y0), Math.max(d[2], x1), Math.max(d[3], y1)]
        : [x0, y0, x1, y1];
    return true;
  }

  // The pixel box [c0, r0, c1, r1] (inclusive, rows from the top) to redraw, or null for all.
  _partialBox() {
    const d = this.dirty, W = this.canvas.width, H = this.canvas.height;
    // a triangle covers the pixels whose centres (j, i) it contains; one pixel of margin
    const c0 = Math.max(0, Math.floor(d[0]) - 1), r0 = Math.max(0, Math.floor(d[1]) - 1);
    const c1 = Math.min(W - 1, Math.ceil(d[2]) + 1), r1 = Math.min(H - 1, Math.ceil(d[3]) + 1);
    if (!(c1 >= c0 && r1 >= r0)) return [0, 0, -1, -1];  // off the canvas: nothing to redraw
    if ((c1 - c0 + 1) * (r1 - r0 + 1) > PARTIAL_MAX_AREA * W * H) return null;
    return [c0, r0, c1, r1];
  }

  // The triangles (in draw order) whose bounding box meets the pixel box; their count.
  _select(box) {
    const [c0, r0, c1, r1] = box;
    const x0 = c0 - 1, y0 = r0 - 1, x1 = c1 + 1, y1 = r1 + 1;
    const P = this.P, T = this.T, S = this.sel, M = T.length, B = this.chunkBox;
    let n = 0;
    for (let ch = 0; 4 * ch < B.length; ch++) {
      // (NaN boxes never skip)
      if (B[4 * ch] > x1 || B[4 * ch + 2] < x0 || B[4 * ch + 1] > y1 || B[4 * ch + 3] < y0) continue;
      const end = Math.min(M, 3 * CHUNK * (ch + 1));
      for (let k = 3 * CHUNK * ch; k < end; k += 3) {
        const a = 2 * T[k], b = 2 * T[k + 1], c = 2 * T[k + 2];
        const xa = P[a], xb = P[b], xc = P[c];
        if ((xa < x0 && xb < x0 && xc < x0) || (xa > x1 && xb > x1 && xc > x1)) continue;
        const ya = P[a + 1], yb = P[b + 1], yc = P[c + 1];
        if ((ya < y0 && yb < y0 && yc < y0) || (ya > y1 && yb > y1 && yc > y1)) continue;
        S[n] = T[k]; S[n + 1] = T[k + 1]; S[n + 2] = T[k + 2];
        n += 3;
      }
    }
    return n;
  }

  // what: 'mesh' (the deformed picture) or 'picture' (the source itself, rest mode);
  // backdrop: draw the source picture behind the deformed one (as render(background=image)).
  // full: redraw every pixel even where nothing changed (benchmarks).
  // Nothing while the context is lost (the restore draws in full).
  draw(what, backdrop = false, full = false) {
    if (!this._live()) { this.shown = null; return; }
    const gl = this.gl;
    const W = this.canvas.width, H = this.canvas.height;
    const useMesh = what === 'mesh' && this.count > 0;
    const key = `${useMesh ? `mesh${this.topo}` : 'picture'} ${!!(useMesh && backdrop)} ${W}x${H}`;
    let box = null;
    if (!full && this.shown === key) {
      if (!useMesh || !this.dirty) { this.stats.skipped += 1; return; }  // the buffer holds it
      box = this._partialBox();
    }
    this.dirty = null;
    gl.viewport(0, 0, W, H);
    gl.clearColor(0, 0, 0, 1);
    gl.useProgram(this.prog);
    gl.uniform2f(this.loc.outSize, W, H);
    gl.uniform2f(this.loc.texSize, this.texSize[0], this.texSize[1]);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.tex);
    gl.uniform1i(this.loc.img, 0);
    let v = useMesh ? this.mesh : this.quad, n = useMesh ? this.count : 6;
    if (box) {
      const [c0, r0, c1, r1] = box;
      if (c1 < c0) { this.stats.skipped += 1; return; }
      n = this._select(box);
      v = this.part;
      gl.bindVertexArray(v.vao);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, this.sel.subarray(0, n), gl.STREAM_DRAW);
      gl.enable(gl.SCISSOR_TEST);
      gl.scissor(c0, H - 1 - r1, c1 - c0 + 1, r1 - r0 + 1);  // window rows from the bottom
      this.stats.partial += 1;
      this.stats.pixels = (c1 - c0 + 1) * (r1 - r0 + 1);
    } else {
      this.stats.full += 1;
      this.stats.pixels = W * H;
    }
    this.stats.triangles = n / 3;
    gl.clear(gl.COLOR_BUFFER_BIT);
    if (useMesh && backdrop) {
      gl.bindVertexArray(this.quad.vao);
      gl.drawElements(gl.TRIANGLES, 6, gl.UNSIGNED_INT, 0);
    }
    gl.bindVertexArray(v.vao);
    if (n) gl.drawElements(gl.TRIANGLES, n, gl.UNSIGNED_INT, 0);
    gl.bindVertexArray(null);
    gl.disable(gl.SCISSOR_TEST);
    this.shown = key;
  }

  // Wait until the GPU has drawn (profiling): a one-pixel read back.
  sync() {
    if (!this._live()) return;
    const gl = this.gl;
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, this._px || (this._px = new Uint8Array(4)));
  }
}
