// WebGL2 drawing of the textured finest mesh: positions in output pixels (pixel centre at
// (x, y) = (j, i), y down), texture coordinates the rest limit positions in source pixels.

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
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
  return s;
}

export class Drawer {
  constructor(canvas) {
    this.canvas = canvas;
    const gl = canvas.getContext('webgl2', {
      alpha: false, antialias: false, depth: false, preserveDrawingBuffer: true,
      premultipliedAlpha: false,
    });
    if (!gl) throw new Error('WebGL2 is not available in this browser');
    this.gl = gl;
    const prog = gl.createProgram();
    gl.attachShader(prog, compile(gl, gl.VERTEX_SHADER, VS));
    gl.attachShader(prog, compile(gl, gl.FRAGMENT_SHADER, FS));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
    this.prog = prog;
    this.loc = {
      pos: gl.getAttribLocation(prog, 'pos'), uvpx: gl.getAttribLocation(prog, 'uvpx'),
      outSize: gl.getUniformLocation(prog, 'outSize'), texSize: gl.getUniformLocation(prog, 'texSize'),
      img: gl.getUniformLocation(prog, 'img'),
    };
    this.mesh = this._vao();
    this.quad = this._vao();
    this.count = 0;
    this.tex = gl.createTexture();
    this.texSize = [1, 1];
  }

  _vao() {
    const gl = this.gl;
    const vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    const pos = gl.createBuffer(), uv = gl.createBuffer(), idx = gl.createBuffer();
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

  setImage(img) {
    const gl = this.gl;
    this.texSize = [img.naturalWidth, img.naturalHeight];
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
    }
  }

  setTopology(triangles, rest) {
    const gl = this.gl;
    gl.bindVertexArray(this.mesh.vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.mesh.uv);
    gl.bufferData(gl.ARRAY_BUFFER, rest, gl.STATIC_DRAW);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.mesh.pos);
    gl.bufferData(gl.ARRAY_BUFFER, rest, gl.DYNAMIC_DRAW);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.mesh.idx);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, triangles, gl.STATIC_DRAW);
    gl.bindVertexArray(null);
    this.count = triangles.length;
    this.nVertices = rest.length / 2;
  }

  setPositions(finest) {
    if (!this.count || finest.length !== 2 * this.nVertices) return false;
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.mesh.pos);
    gl.bufferSubData(gl.ARRAY_BUFFER, 0, finest);
    return true;
  }

  // what: 'mesh' (the deformed picture) or 'picture' (the source itself, rest mode);
  // backdrop: draw the source picture behind the deformed one (as render(background=image)).
  draw(what, backdrop = false) {
    const gl = this.gl;
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.clearColor(0, 0, 0, 1);
    gl.clear(gl.COLOR_BUFFER_BIT);
    gl.useProgram(this.prog);
    gl.uniform2f(this.loc.outSize, this.canvas.width, this.canvas.height);
    gl.uniform2f(this.loc.texSize, this.texSize[0], this.texSize[1]);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.tex);
    gl.uniform1i(this.loc.img, 0);
    const useMesh = what === 'mesh' && this.count > 0;
    if (useMesh && backdrop) {
      gl.bindVertexArray(this.quad.vao);
      gl.drawElements(gl.TRIANGLES, 6, gl.UNSIGNED_INT, 0);
    }
    const v = useMesh ? this.mesh : this.quad;
    gl.bindVertexArray(v.vao);
    gl.drawElements(gl.TRIANGLES, useMesh ? this.count : 6, gl.UNSIGNED_INT, 0);
    gl.bindVertexArray(null);
  }

  finish() { this.gl.finish(); }
}
