// svbrdf viewer: relights a LafortuneSVBRDFAPI asset in the browser (plain WebGL2, no library).
//
// The fragment shader evaluates seed eq. 2 per pixel exactly as pipeline/render/asset.py does:
//   f = sum over the 2x2 index texels around st of  sum_b  bilinear_factor * W_b  f_(c, b)
// with c each corner texel's own cluster (nearest lookup, never filtered), W its own weights
// (scene.json / bundle.py: one packed texture), f_(c, b) the Lafortune basis BRDFs of the schema
// attributes, and the shading frame of the interpolated normal. Radiance follows manifest v1:
//   pixel = exposure * f * intensity * max(cos theta_i, 0) * falloff   (falloff 1/d^2 or 1)
// then clipped to [0, 1] and sRGB-encoded for the display. No shadows and no distortion: the
// project's renderer (pipeline/render/renderer.py) casts shadow rays; the page does not.
// Cameras are COLMAP/OpenCV pinholes (+x right, +y down, +z forward; pixel centres at +0.5).
"use strict";

const MAX_BASES = 32;
const MAX_LOBES = 4;

const SHADOW_SIZE = 2048;

// The light's view for the shadow map: a camera at the light looking at the object's bounding
// sphere (perspective for a point light: the light is outside the sphere, so one frustum holds
// the whole object; orthographic along a directional light).
const LIGHT_CLIP = `
uniform mat4 uLightView;            // world -> light camera (COLMAP axes)
uniform bool uLightOrtho;
uniform float uLightScale;          // 1 / tan(half angle), or 1 / half width
uniform vec2 uLightDepth;           // near, far
vec4 lightClip(vec3 world) {
  vec3 p = (uLightView * vec4(world, 1.0)).xyz;
  float n = uLightDepth.x, f = uLightDepth.y;
  if (uLightOrtho) return vec4(p.x * uLightScale, -p.y * uLightScale, 2.0 * (p.z - n) / (f - n) - 1.0, 1.0);
  return vec4(p.x * uLightScale, -p.y * uLightScale, (p.z * (f + n) - 2.0 * f * n) / (f - n), p.z);
}`;

const DEPTH_VERTEX_SHADER = `#version 300 es
precision highp float;
in vec3 aPosition;
${LIGHT_CLIP}
void main() { gl_Position = lightClip(aPosition); }`;

const DEPTH_FRAGMENT_SHADER = `#version 300 es
precision highp float;
void main() {}`;

const VERTEX_SHADER = `#version 300 es
precision highp float;
in vec3 aPosition;
in vec3 aNormal;
in vec2 aSt;
uniform mat4 uWorldToCamera;   // COLMAP world_to_camera (column-major here)
uniform vec4 uIntrinsics;      // fx, fy, cx, cy in pixels
uniform vec2 uViewport;        // width, height in pixels
uniform vec2 uDepthRange;      // near, far (camera z)
out vec3 vPosition;
out vec3 vNormal;
out vec2 vSt;
void main() {
  vec3 p = (uWorldToCamera * vec4(aPosition, 1.0)).xyz;
  float z = p.z;
  // u = fx x / z + cx (pixels from the left edge), v = fy y / z + cy (from the top edge)
  float xClip = 2.0 * (uIntrinsics.x * p.x + uIntrinsics.z * z) / uViewport.x - z;
  float yClip = z - 2.0 * (uIntrinsics.y * p.y + uIntrinsics.w * z) / uViewport.y;
  float n = uDepthRange.x, f = uDepthRange.y;
  float zClip = (z * (f + n) - 2.0 * f * n) / (f - n);
  gl_Position = vec4(xClip, yClip, zClip, z);
  vPosition = aPosition;
  vNormal = aNormal;
  vSt = aSt;
}`;

const FRAGMENT_SHADER = `#version 300 es
precision highp float;
precision highp int;
precision highp usampler2D;
precision highp sampler2DArray;
#define MAX_BASES ${MAX_BASES}
#define MAX_LOBES ${MAX_LOBES}
#define PI 3.141592653589793
in vec3 vPosition;
in vec3 vNormal;
in vec2 vSt;
out vec4 outColor;

uniform usampler2D uIndex;          // R16UI cluster id per texel, row 0 = image top (t = 1)
uniform sampler2DArray uWeights;    // RGBA32F, basis b in layer b / 4, channel b % 4
uniform sampler2D uParams;          // R32F, row c * B + b, column channel * P + parameter
uniform int uClusters, uBases, uLobes;
uniform ivec2 uIndexSize;
uniform vec3 uPalette[16];
uniform int uPaletteSize;

uniform sampler2D uDiffuse, uMetallic, uRoughness, uIor;  // the UsdPreviewSurface fallback
uniform vec4 uPreviewConstant[4];   // per input: (value..., isConstant) packed below
uniform bvec4 uPreviewIsConstant;
uniform bool uHasPreview;

uniform int uLightKind;             // 0 point, 1 directional
uniform vec3 uLightVector;          // point: world position; directional: unit towards the light
uniform vec3 uLightIntensity;
uniform vec3 uEye;                  // camera centre (world)
uniform vec3 uForward;              // camera +z (world)
uniform float uExposure;
uniform int uMode;                  // 0 svbrdf, 1 preview, 2 split, 3 clusters
uniform float uSplit;               // split column (pixels) in mode 2
uniform bool uShadows;
uniform highp sampler2DShadow uShadowMap;
uniform float uShadowTexel;         // world size of a shadow-map texel at unit distance (or flat)
${LIGHT_CLIP}

// 1 where the light reaches the point, 0 in shadow (2 x 2 hardware PCF at the edges). The lookup
// starts 1.5 shadow texels off the geometric face, towards the light (the renderer's shadow rays
// start off the geometric face too).
float lightVisibility(vec3 l) {
  vec3 face = normalize(cross(dFdx(vPosition), dFdy(vPosition)));
  if (dot(face, l) < 0.0) face = -face;
  float texel = uLightOrtho ? uShadowTexel : uShadowTexel * length(uLightVector - vPosition);
  vec4 clip = lightClip(vPosition + face * 1.5 * texel);
  vec3 ndc = clip.xyz / clip.w;
  if (any(greaterThan(abs(ndc), vec3(1.0)))) return 1.0;
  return texture(uShadowMap, ndc * 0.5 + 0.5);
}

float lobePower(float base, float n) {
  // exp(n log base) clamped: float32 overflows above exp(88) (the numba kernel clamps at 300)
  return exp(min(n * log(base), 80.0));
}

vec3 lafortune(int row, float dxy, float dz) {
  int p = 1 + 3 * uLobes;
  vec3 value;
  for (int ch = 0; ch < 3; ++ch) {
    int col = ch * p;
    float v = texelFetch(uParams, ivec2(col, row), 0).r;
    for (int i = 0; i < MAX_LOBES; ++i) {
      if (i >= uLobes) break;
      float cxy = texelFetch(uParams, ivec2(col + 1 + 3 * i, row), 0).r;
      float cz = texelFetch(uParams, ivec2(col + 2 + 3 * i, row), 0).r;
      float n = texelFetch(uParams, ivec2(col + 3 + 3 * i, row), 0).r;
      float b = cxy * dxy + cz * dz;
      if (b > 0.0) v += lobePower(b, n);
    }
    value[ch] = v;
  }
  return value;
}

// Continuous texel coordinates of st: (column, row), texel centres at +0.5 (conventions.st_to_texel).
vec2 texelCoordinates(vec2 st, ivec2 size) {
  return vec2(st.x * float(size.x), (1.0 - st.y) * float(size.y));
}

int clusterAt(ivec2 texel) {
  return int(texelFetch(uIndex, texel, 0).r);
}

int nearestCluster(vec2 st) {
  ivec2 texel = clamp(ivec2(floor(texelCoordinates(st, uIndexSize))), ivec2(0), uIndexSize - 1);
  return clusterAt(texel);
}

vec3 svbrdf(vec2 st, float dxy, float dz) {
  vec2 lattice = texelCoordinates(st, uIndexSize) - 0.5;
  vec2 origin = floor(lattice);
  vec2 fraction = lattice - origin;
  ivec2 lo = clamp(ivec2(origin), ivec2(0), uIndexSize - 1);
  ivec2 hi = clamp(ivec2(origin) + 1, ivec2(0), uIndexSize - 1);
  ivec2 corners[4] = ivec2[4](ivec2(lo.x, lo.y), ivec2(hi.x, lo.y), ivec2(lo.x, hi.y), ivec2(hi.x, hi.y));
  float factors[4] = float[4]((1.0 - fraction.x) * (1.0 - fraction.y), fraction.x * (1.0 - fraction.y),
                              (1.0 - fraction.x) * fraction.y, fraction.x * fraction.y);
  int own = nearestCluster(st);
  vec3 f = vec3(0.0);
  for (int k = 0; k < 4; ++k) {
    int c = clusterAt(corners[k]);
    if (c >= uClusters) c = own;          // a gutter corner reads the point's own cluster
    if (c >= uClusters || factors[k] == 0.0) continue;
    for (int b = 0; b < MAX_BASES; ++b) {
      if (b >= uBases) break;
      float w = texelFetch(uWeights, ivec3(corners[k], b / 4), 0)[b % 4] * factors[k];
      if (w != 0.0) f += w * lafortune(c * uBases + b, dxy, dz);
    }
  }
  return f;
}

// Bilinear lookup between texel centres, clamped at the border (render.asset.lookup_bilinear).
vec4 bilinear(sampler2D tex, vec2 st) {
  ivec2 size = textureSize(tex, 0);
  vec2 lattice = texelCoordinates(st, size) - 0.5;
  vec2 origin = floor(lattice);
  vec2 t = lattice - origin;
  ivec2 lo = clamp(ivec2(origin), ivec2(0), size - 1);
  ivec2 hi = clamp(ivec2(origin) + 1, ivec2(0), size - 1);
  return mix(mix(texelFetch(tex, lo, 0), texelFetch(tex, ivec2(hi.x, lo.y), 0), t.x),
             mix(texelFetch(tex, ivec2(lo.x, hi.y), 0), texelFetch(tex, hi, 0), t.x), t.y);
}

vec4 previewInput(int i, sampler2D tex, vec2 st) {
  return uPreviewIsConstant[i] ? uPreviewConstant[i] : bilinear(tex, st);
}

// Metallic-roughness GGX of the fallback (pipeline/brdf/ggx.py, affine_terms).
vec3 previewBrdf(vec2 st, float nl, float nv, float nh, float vh) {
  if (nl <= 0.0 || nv <= 0.0) return vec3(0.0);
  vec3 base = previewInput(0, uDiffuse, st).rgb;
  float m = previewInput(1, uMetallic, st).r;
  float r = previewInput(2, uRoughness, st).r;
  float ior = previewInput(3, uIor, st).r;
  float f0 = pow((ior - 1.0) / (ior + 1.0), 2.0);
  nl = max(nl, 1e-9);
  nv = max(nv, 1e-9);
  float alpha2 = r * r * r * r;
  float q = nh * nh * (alpha2 - 1.0) + 1.0;
  float d = alpha2 / (PI * q * q);
  float vis = 0.5 / (nl * sqrt(nv * nv * (1.0 - alpha2) + alpha2) + nv * sqrt(nl * nl * (1.0 - alpha2) + alpha2));
  float dv = d * vis;
  float s = pow(1.0 - vh, 5.0);
  float fd = f0 + (1.0 - f0) * s;
  float a = (1.0 - m) * (1.0 - fd) / PI + m * (1.0 - s) * dv;
  float b = ((1.0 - m) * fd + m * s) * dv;
  return base * a + b;
}

vec3 srgbEncode(vec3 linear) {
  vec3 c = clamp(linear, 0.0, 1.0);
  return mix(12.92 * c, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(vec3(0.0031308), c));
}

void main() {
  vec3 n = normalize(vNormal);
  vec3 v = normalize(uEye - vPosition);
  if (uMode == 3) {  // cluster map, lit from the camera (as the report's cluster view)
    int c = nearestCluster(vSt);
    vec3 colour = c < uClusters ? uPalette[c % uPaletteSize] : vec3(40.0 / 255.0);
    outColor = vec4(srgbEncode(colour * max(dot(n, -uForward), 0.0)), 1.0);
    return;
  }
  vec3 l;
  float falloff = 1.0;
  if (uLightKind == 0) {
    vec3 delta = uLightVector - vPosition;
    float d2 = dot(delta, delta);
    l = delta * inversesqrt(d2);
    falloff = 1.0 / d2;
  } else {
    l = uLightVector;
  }
  float nl = dot(n, l);
  float cosine = max(nl, 0.0);
  vec3 radiance = vec3(0.0);
  if (cosine > 0.0 && uShadows) cosine *= lightVisibility(l);
  if (cosine > 0.0) {
    float nv = dot(n, v);
    bool usePreview = uHasPreview && (uMode == 1 || (uMode == 2 && gl_FragCoord.x >= uSplit));
    vec3 f;
    if (usePreview) {
      vec3 h = l + v;
      h /= max(length(h), 1e-12);
      f = previewBrdf(vSt, nl, nv, dot(n, h), clamp(dot(v, h), 0.0, 1.0));
    } else {
      float dz = nl * nv;                 // u_z v_z in the local frame
      f = svbrdf(vSt, dot(l, v) - dz, dz); // u_x v_x + u_y v_y = u.v - u_z v_z (isotropic lobes)
    }
    radiance = f * uLightIntensity * (cosine * falloff);
  }
  vec3 colour = srgbEncode(radiance * uExposure);
  if (uMode == 2 && abs(gl_FragCoord.x - uSplit) < 0.5) colour = vec3(1.0);
  outColor = vec4(colour, 1.0);
}`;

// --------------------------------------------------------------------------- small math
const vec = {
  sub: (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]],
  add: (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]],
  scale: (a, s) => [a[0] * s, a[1] * s, a[2] * s],
  dot: (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2],
  cross: (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]],
  norm: (a) => Math.hypot(a[0], a[1], a[2]),
  unit: (a) => vec.scale(a, 1 / vec.norm(a)),
};

// COLMAP world_to_camera (rows right, down, forward) of a camera at eye looking at target
// (pipeline.conventions.look_at).
function lookAt(eye, target, up) {
  const forward = vec.unit(vec.sub(target, eye));
  if (Math.abs(vec.dot(forward, up)) > 0.999) up = Math.abs(forward[1]) < 0.9 ? [0, 1, 0] : [1, 0, 0];
  const right = vec.unit(vec.cross(forward, up));
  const down = vec.cross(forward, right);
  const rows = [right, down, forward];
  return rows.map((r) => [r[0], r[1], r[2], -vec.dot(r, eye)]).concat([[0, 0, 0, 1]]);
}

function cameraCentre(w2c) {
  const t = [w2c[0][3], w2c[1][3], w2c[2][3]];
  return [0, 1, 2].map((j) => -(w2c[0][j] * t[0] + w2c[1][j] * t[1] + w2c[2][j] * t[2]));
}

function columnMajor(m) {
  const out = new Float32Array(16);
  for (let r = 0; r < 4; ++r) for (let c = 0; c < 4; ++c) out[c * 4 + r] = m[r][c];
  return out;
}

const DEG = Math.PI / 180;

// Spherical coordinates about the object's centre in the stage's up-axis frame.
class Sphere {
  constructor(upAxis) {
    this.up = upAxis === "Y" ? [0, 1, 0] : [0, 0, 1];
    this.a = [1, 0, 0];
    this.b = vec.cross(this.up, this.a);
  }
  direction(azimuth, elevation) {
    const ca = Math.cos(azimuth * DEG), sa = Math.sin(azimuth * DEG), ce = Math.cos(elevation * DEG);
    return vec.add(vec.add(vec.scale(this.a, ce * ca), vec.scale(this.b, ce * sa)), vec.scale(this.up, Math.sin(elevation * DEG)));
  }
  angles(direction) {
    const d = vec.unit(direction);
    return { azimuth: Math.atan2(vec.dot(d, this.b), vec.dot(d, this.a)) / DEG,
             elevation: Math.asin(Math.max(-1, Math.min(1, vec.dot(d, this.up)))) / DEG };
  }
}

// --------------------------------------------------------------------------- the viewer
class Viewer {
  constructor(canvas, scene, buffers) {
    this.canvas = canvas;
    this.scene = scene;
    this.frames = 0;
    this.sphere = new Sphere(scene.up_axis);
    this.centre = scene.bounds.centre;
    this.radius = scene.bounds.radius;
    const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true, premultipliedAlpha: false });
    if (!gl) throw new Error("this browser has no WebGL2");
    this.gl = gl;
    [this.program, this.uniforms] = this.buildProgram(VERTEX_SHADER, FRAGMENT_SHADER);
    [this.depthProgram, this.depthUniforms] = this.buildProgram(DEPTH_VERTEX_SHADER, DEPTH_FRAGMENT_SHADER);
    this.uploadMesh(buffers.mesh);
    this.uploadTextures(buffers);
    this.createShadowMap();
    const intensity = scene.shots.length ? scene.shots[0].light.intensity : [1, 1, 1];
    this.state = {
      mode: "svbrdf",
      exposureStops: 0,
      light: { kind: "point", position: vec.add(this.centre, vec.scale(this.sphere.direction(30, 45), 4 * this.radius)),
               direction: this.sphere.direction(30, 45), intensity: intensity, powerStops: 0 },
      camera: null,
      shot: -1,
      shadows: true,
    };
    this.setOrbit(35, 25, 4 * this.radius, 768, 768);
  }

  // A linked program and its uniform locations; attributes at fixed locations so that both
  // programs draw from the one vertex array.
  buildProgram(vertexSource, fragmentSource) {
    const gl = this.gl;
    const compile = (type, source) => {
      const shader = gl.createShader(type);
      gl.shaderSource(shader, source);
      gl.compileShader(shader);
      if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(shader));
      return shader;
    };
    const program = gl.createProgram();
    gl.attachShader(program, compile(gl.VERTEX_SHADER, vertexSource));
    gl.attachShader(program, compile(gl.FRAGMENT_SHADER, fragmentSource));
    ["aPosition", "aNormal", "aSt"].forEach((name, location) => gl.bindAttribLocation(program, location, name));
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(program));
    const uniforms = {};
    const count = gl.getProgramParameter(program, gl.ACTIVE_UNIFORMS);
    for (let i = 0; i < count; ++i) {
      const name = gl.getActiveUniform(program, i).name.replace(/\[0\]$/, "");
      uniforms[name] = gl.getUniformLocation(program, name);
    }
    return [program, uniforms];
  }

  uploadMesh(mesh) {
    const gl = this.gl;
    const corners = this.scene.mesh.triangles * 3;
    this.corners = corners;
    this.vao = gl.createVertexArray();
    gl.bindVertexArray(this.vao);
    const buffer = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
    gl.bufferData(gl.ARRAY_BUFFER, mesh, gl.STATIC_DRAW);
    const attribute = (location, size, offset) => {
      gl.enableVertexAttribArray(location);
      gl.vertexAttribPointer(location, size, gl.FLOAT, false, 0, offset);
    };
    attribute(0, 3, 0);                 // aPosition
    attribute(1, 3, corners * 3 * 4);   // aNormal
    attribute(2, 2, corners * 6 * 4);   // aSt
  }

  createShadowMap() {
    const gl = this.gl;
    this.shadowMap = this.texture(7, gl.TEXTURE_2D);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_COMPARE_MODE, gl.COMPARE_REF_TO_TEXTURE);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_COMPARE_FUNC, gl.LEQUAL);
    // 24-bit fixed point: filterable with the comparison (2 x 2 PCF); 32-bit float depth is not
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.DEPTH_COMPONENT24, SHADOW_SIZE, SHADOW_SIZE, 0, gl.DEPTH_COMPONENT, gl.UNSIGNED_INT, null);
    this.shadowFramebuffer = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.shadowFramebuffer);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.TEXTURE_2D, this.shadowMap, 0);
    gl.drawBuffers([gl.NONE]);
    gl.readBuffer(gl.NONE);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.useProgram(this.program);
    gl.uniform1i(this.uniforms.uShadowMap, 7);
  }

  // The light's camera (see LIGHT_CLIP) for the current light. A point light inside the bounding
  // sphere (a shot's light close to a large object) gets a 160-degree frustum towards the centre:
  // what lies outside it is lit (the page has no cube shadow map).
  lightView() {
    const light = this.state.light, r = 1.02 * this.radius;
    if (light.kind === "point") {
      const d = Math.max(vec.norm(vec.sub(light.position, this.centre)), 1e-6 * r);
      const half = d > r / Math.sin(80 * DEG) ? Math.asin(r / d) : 80 * DEG;
      return { view: lookAt(light.position, this.centre, this.sphere.up), ortho: false,
               scale: 1 / Math.tan(half), depth: [Math.max(d - r, 1e-3 * r), d + r],
               texel: 2 * Math.tan(half) / SHADOW_SIZE };
    }
    const eye = vec.add(this.centre, vec.scale(vec.unit(light.direction), 2 * r));
    return { view: lookAt(eye, this.centre, this.sphere.up), ortho: true, scale: 1 / r, depth: [r, 3 * r],
             texel: 2 * r / SHADOW_SIZE };
  }

  setLightUniforms(uniforms, view) {
    const gl = this.gl;
    gl.uniformMatrix4fv(uniforms.uLightView, false, columnMajor(view.view));
    gl.uniform1i(uniforms.uLightOrtho, view.ortho ? 1 : 0);
    gl.uniform1f(uniforms.uLightScale, view.scale);
    gl.uniform2f(uniforms.uLightDepth, view.depth[0], view.depth[1]);
  }

  drawShadowMap(view) {
    const gl = this.gl;
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.shadowFramebuffer);
    gl.viewport(0, 0, SHADOW_SIZE, SHADOW_SIZE);
    gl.enable(gl.DEPTH_TEST);
    gl.clear(gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.POLYGON_OFFSET_FILL);
    gl.polygonOffset(2.0, 4.0);
    gl.useProgram(this.depthProgram);
    this.setLightUniforms(this.depthUniforms, view);
    gl.bindVertexArray(this.vao);
    gl.drawArrays(gl.TRIANGLES, 0, this.corners);
    gl.disable(gl.POLYGON_OFFSET_FILL);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  texture(unit, target) {
    const gl = this.gl;
    const tex = gl.createTexture();
    gl.activeTexture(gl.TEXTURE0 + unit);
    gl.bindTexture(target, tex);
    gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texParameteri(target, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(target, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    return tex;
  }

  uploadTextures(buffers) {
    const gl = this.gl, s = this.scene.svbrdf;
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.useProgram(this.program);
    this.texture(0, gl.TEXTURE_2D);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.R16UI, s.index.width, s.index.height, 0, gl.RED_INTEGER, gl.UNSIGNED_SHORT, buffers.index);
    this.texture(1, gl.TEXTURE_2D_ARRAY);
    gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, gl.RGBA32F, s.index.width, s.index.height, s.weights.layers, 0, gl.RGBA, gl.FLOAT, buffers.weights);
    this.texture(2, gl.TEXTURE_2D);
    const p = 1 + 3 * s.lobes;
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.R32F, 3 * p, s.clusters * s.bases, 0, gl.RED, gl.FLOAT, new Float32Array(s.params));
    const u = this.uniforms;
    gl.uniform1i(u.uIndex, 0);
    gl.uniform1i(u.uWeights, 1);
    gl.uniform1i(u.uParams, 2);
    gl.uniform1i(u.uClusters, s.clusters);
    gl.uniform1i(u.uBases, s.bases);
    gl.uniform1i(u.uLobes, s.lobes);
    gl.uniform2i(u.uIndexSize, s.index.width, s.index.height);
    const palette = this.scene.palette.slice(0, 16);
    gl.uniform3fv(u.uPalette, new Float32Array(palette.flat()));
    gl.uniform1i(u.uPaletteSize, palette.length);
    // the fallback: four inputs, each a texture or a constant
    const names = ["diffuseColor", "metallic", "roughness", "ior"];
    const samplers = ["uDiffuse", "uMetallic", "uRoughness", "uIor"];
    const constants = new Float32Array(16), isConstant = [true, true, true, true];
    const preview = this.scene.preview;
    names.forEach((name, i) => {
      this.texture(3 + i, gl.TEXTURE_2D);
      gl.uniform1i(u[samplers[i]], 3 + i);
      const input = preview && preview[name];
      if (input && input.file) {
        const format = input.channels === 1 ? [gl.R32F, gl.RED] : input.channels === 3 ? [gl.RGB32F, gl.RGB] : [gl.RGBA32F, gl.RGBA];
        gl.texImage2D(gl.TEXTURE_2D, 0, format[0], input.width, input.height, 0, format[1], gl.FLOAT, buffers.preview[name]);
        isConstant[i] = false;
      } else {
        gl.texImage2D(gl.TEXTURE_2D, 0, gl.R32F, 1, 1, 0, gl.RED, gl.FLOAT, new Float32Array([0]));
        const value = input ? input.value : [0];
        for (let k = 0; k < 4; ++k) constants[4 * i + k] = value[Math.min(k, value.length - 1)];
      }
    });
    gl.uniform4fv(u.uPreviewConstant, constants);
    gl.uniform4i(u.uPreviewIsConstant, ...isConstant.map(Number));
    gl.uniform1i(u.uHasPreview, preview ? 1 : 0);
  }

  // ------------------------------------------------------------------ state
  setOrbit(azimuth, elevation, distance, width, height) {
    const eye = vec.add(this.centre, vec.scale(this.sphere.direction(azimuth, elevation), distance));
    const w = width || (this.state.camera ? this.state.camera.width : 768);
    const h = height || (this.state.camera ? this.state.camera.height : 768);
    const previous = this.state.camera;
    const fy = previous && !width ? previous.fy : h / (2 * Math.tan(15 * DEG));
    const fx = previous && !width ? previous.fx : fy;
    this.orbit = { azimuth, elevation, distance };
    this.state.camera = { width: w, height: h, fx, fy, cx: w / 2, cy: h / 2,
                          world_to_camera: lookAt(eye, this.centre, this.sphere.up) };
    if (previous && !width) { this.state.camera.cx = previous.cx; this.state.camera.cy = previous.cy; }
    this.resize();
    this.changed();
  }

  useShot(index) {
    const shot = this.scene.shots[index];
    this.state.shot = index;
    this.state.camera = JSON.parse(JSON.stringify(shot.camera));
    const eye = cameraCentre(shot.camera.world_to_camera);
    const rel = vec.sub(eye, this.centre);
    this.orbit = Object.assign(this.sphere.angles(rel), { distance: vec.norm(rel) });
    const light = shot.light;
    this.state.light = { kind: light.kind, intensity: light.intensity.slice(), powerStops: 0,
                         position: light.position ? light.position.slice() : vec.add(this.centre, vec.scale(light.direction, 4 * this.radius)),
                         direction: light.direction ? light.direction.slice() : vec.unit(vec.sub(light.position, this.centre)) };
    this.state.exposureStops = Math.log2(shot.exposure || 1);
    this.resize();
    this.changed();
  }

  // The light from spherical coordinates (degrees; distance in object radii).
  setLightAngles(azimuth, elevation, distanceRadii) {
    const light = this.state.light, d = this.sphere.direction(azimuth, elevation);
    light.direction = d;
    const distance = distanceRadii !== undefined ? distanceRadii * this.radius : vec.norm(vec.sub(light.position, this.centre));
    light.position = vec.add(this.centre, vec.scale(d, distance));
    this.changed();
  }

  // Switch between a point and a directional light keeping the irradiance at the object's centre
  // (a point light's intensity I at distance d gives I / d^2 there).
  setLightKind(kind) {
    const light = this.state.light;
    if (kind === light.kind) return;
    const d2 = Math.pow(vec.norm(vec.sub(light.position, this.centre)), 2);
    light.intensity = light.intensity.map((x) => (kind === "point" ? x * d2 : x / d2));
    if (kind === "directional") light.direction = vec.unit(vec.sub(light.position, this.centre));
    light.kind = kind;
    this.changed();
  }

  lightAngles() {
    const light = this.state.light;
    const rel = light.kind === "point" ? vec.sub(light.position, this.centre) : light.direction;
    return Object.assign(this.sphere.angles(rel), { distance: vec.norm(vec.sub(light.position, this.centre)) / this.radius });
  }

  resize() {
    const camera = this.state.camera;
    this.canvas.width = camera.width;
    this.canvas.height = camera.height;
    const area = this.canvas.parentElement.getBoundingClientRect();
    const shrink = Math.max(1, camera.width / Math.max(area.width, 1), camera.height / Math.max(area.height, 1));
    this.canvas.style.width = `${camera.width / shrink}px`;
    this.canvas.style.height = `${camera.height / shrink}px`;
  }

  changed() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => { this.pending = false; this.draw(); });
  }

  draw() {
    const gl = this.gl, u = this.uniforms, state = this.state, camera = state.camera;
    const view = this.lightView();
    if (state.shadows) this.drawShadowMap(view);
    gl.viewport(0, 0, camera.width, camera.height);
    gl.clearColor(0, 0, 0, 1);
    gl.enable(gl.DEPTH_TEST);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.useProgram(this.program);
    const w2c = camera.world_to_camera;
    const eye = cameraCentre(w2c);
    const distance = vec.norm(vec.sub(eye, this.centre));
    const near = Math.max(distance - 1.1 * this.radius, 1e-3 * this.radius), far = distance + 1.1 * this.radius;
    gl.uniformMatrix4fv(u.uWorldToCamera, false, columnMajor(w2c));
    gl.uniform4f(u.uIntrinsics, camera.fx, camera.fy, camera.cx, camera.cy);
    gl.uniform2f(u.uViewport, camera.width, camera.height);
    gl.uniform2f(u.uDepthRange, near, far);
    gl.uniform3fv(u.uEye, eye);
    gl.uniform3fv(u.uForward, w2c[2].slice(0, 3));
    const light = state.light, power = Math.pow(2, light.powerStops);
    gl.uniform1i(u.uLightKind, light.kind === "point" ? 0 : 1);
    gl.uniform3fv(u.uLightVector, light.kind === "point" ? light.position : vec.unit(light.direction));
    gl.uniform3fv(u.uLightIntensity, light.intensity.map((x) => x * power));
    gl.uniform1f(u.uExposure, Math.pow(2, state.exposureStops));
    gl.uniform1i(u.uMode, { svbrdf: 0, preview: 1, split: 2, clusters: 3 }[state.mode]);
    gl.uniform1f(u.uSplit, Math.floor(camera.width / 2));
    gl.uniform1i(u.uShadows, state.shadows ? 1 : 0);
    this.setLightUniforms(u, view);
    gl.uniform1f(u.uShadowTexel, view.texel);
    gl.bindVertexArray(this.vao);
    gl.drawArrays(gl.TRIANGLES, 0, this.corners);
    gl.finish();
    this.frames += 1;
    document.body.dataset.frames = String(this.frames);
    if (this.onDraw) this.onDraw();
  }
}

// --------------------------------------------------------------------------- loading and controls
async function fetchArray(name, type) {
  const response = await fetch(name);
  if (!response.ok) throw new Error(`${name}: HTTP ${response.status}`);
  return new type(await response.arrayBuffer());
}

async function load() {
  const response = await fetch("scene.json");
  if (!response.ok) throw new Error(`scene.json: HTTP ${response.status} (open the page through svbrdf view or a web server)`);
  const scene = await response.json();
  const buffers = { mesh: await fetchArray(scene.mesh.file, Float32Array),
                    index: await fetchArray(scene.svbrdf.index.file, Uint16Array),
                    weights: await fetchArray(scene.svbrdf.weights.file, Float32Array), preview: {} };
  for (const [name, input] of Object.entries(scene.preview || {})) {
    if (input.file) buffers.preview[name] = await fetchArray(input.file, Float32Array);
  }
  return [scene, buffers];
}

function bindControls(viewer) {
  const $ = (id) => document.getElementById(id);
  const scene = viewer.scene;
  const cameraSelect = $("camera");
  scene.shots.forEach((shot, i) => {
    const option = document.createElement("option");
    option.value = String(i);
    option.textContent = shot.label + (shot.light.kind === "point" ? " (point light)" : " (directional light)");
    cameraSelect.appendChild(option);
  });
  const sliders = ["light-azimuth", "light-elevation", "light-distance", "light-power", "exposure"];
  const show = () => {
    const angles = viewer.lightAngles(), state = viewer.state;
    const values = { "light-azimuth": angles.azimuth, "light-elevation": angles.elevation,
                     "light-distance": angles.distance, "light-power": state.light.powerStops, "exposure": state.exposureStops };
    for (const id of sliders) {
      if (document.activeElement !== $(id)) $(id).value = String(values[id]);
      $(`${id}-value`).textContent = values[id].toFixed(2);
    }
    $("light-distance").disabled = state.light.kind !== "point";
    $("light-kind").value = state.light.kind;
    $("shadows").checked = state.shadows;
    cameraSelect.value = state.shot >= 0 ? String(state.shot) : "orbit";
    for (const radio of document.querySelectorAll("input[name=mode]")) radio.checked = radio.value === state.mode;
  };
  viewer.onDraw = show;
  cameraSelect.addEventListener("change", () => {
    if (cameraSelect.value === "orbit") { viewer.state.shot = -1; viewer.setOrbit(35, 25, 4 * viewer.radius, 768, 768); }
    else viewer.useShot(Number(cameraSelect.value));
  });
  $("shadows").addEventListener("change", () => { viewer.state.shadows = $("shadows").checked; viewer.changed(); });
  $("light-kind").addEventListener("change", () => viewer.setLightKind($("light-kind").value));
  const onLightSlider = () => viewer.setLightAngles(Number($("light-azimuth").value), Number($("light-elevation").value),
                                                    Number($("light-distance").value));
  for (const id of ["light-azimuth", "light-elevation", "light-distance"]) $(id).addEventListener("input", onLightSlider);
  $("light-power").addEventListener("input", () => { viewer.state.light.powerStops = Number($("light-power").value); viewer.changed(); });
  $("exposure").addEventListener("input", () => { viewer.state.exposureStops = Number($("exposure").value); viewer.changed(); });
  for (const radio of document.querySelectorAll("input[name=mode]")) {
    radio.addEventListener("change", () => { viewer.state.mode = radio.value; viewer.changed(); });
  }
  if (!scene.preview) {
    for (const id of ["mode-preview", "mode-split"]) $(id).disabled = true;
  }
  // drag: orbit; shift-drag or right-drag: the light
  let drag = null;
  const canvas = viewer.canvas;
  canvas.addEventListener("contextmenu", (event) => event.preventDefault());
  canvas.addEventListener("pointerdown", (event) => {
    drag = { x: event.clientX, y: event.clientY, light: event.shiftKey || event.button === 2 };
    canvas.setPointerCapture(event.pointerId);
  });
  canvas.addEventListener("pointermove", (event) => {
    if (!drag) return;
    const dx = event.clientX - drag.x, dy = event.clientY - drag.y;
    drag.x = event.clientX; drag.y = event.clientY;
    if (drag.light) {
      const a = viewer.lightAngles();
      viewer.setLightAngles(a.azimuth - 0.4 * dx, Math.max(-89.9, Math.min(89.9, a.elevation + 0.4 * dy)));
    } else {
      const o = viewer.orbit;
      viewer.state.shot = -1;
      viewer.setOrbit(o.azimuth - 0.4 * dx, Math.max(-89, Math.min(89, o.elevation + 0.4 * dy)), o.distance);
    }
  });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("wheel", (event) => {
    event.preventDefault();
    const o = viewer.orbit;
    viewer.state.shot = -1;
    viewer.setOrbit(o.azimuth, o.elevation, Math.max(1.05 * viewer.radius, o.distance * Math.exp(0.001 * event.deltaY)));
  }, { passive: false });
  window.addEventListener("resize", () => { viewer.resize(); viewer.changed(); });
  const s = scene.svbrdf;
  $("title").textContent = scene.material || "svbrdf viewer";
  $("info").textContent = `${scene.mesh.triangles.toLocaleString()} triangles · ${s.clusters} clusters × ${s.bases} bases × ${s.lobes} lobes
index ${s.index.width} × ${s.index.height}` + (scene.preview ? "" : "\nno UsdPreviewSurface fallback in this asset")
    + (s.weights.ambiguous_texels ? `\n${s.weights.ambiguous_texels} gutter texels shared by two clusters' weights (approximated)` : "");
  show();
}

// URL options: ?shot=N (a shot of scene.json), exposure=STOPS, mode=svbrdf|preview|split|clusters,
// shadows=0|1
function applyUrl(viewer) {
  const params = new URLSearchParams(window.location.search);
  if (params.has("shot")) {
    const shot = Number(params.get("shot"));
    if (!(shot >= 0 && shot < viewer.scene.shots.length)) throw new Error(`?shot=${params.get("shot")}: the bundle has ${viewer.scene.shots.length} shots`);
    viewer.useShot(shot);
  }
  if (params.has("exposure")) viewer.state.exposureStops = Number(params.get("exposure"));
  if (params.has("mode")) viewer.state.mode = params.get("mode");
  if (params.has("shadows")) viewer.state.shadows = params.get("shadows") !== "0";
  viewer.changed();
}

load().then(([scene, buffers]) => {
  const viewer = new Viewer(document.getElementById("view"), scene, buffers);
  window.svbrdfViewer = viewer;
  bindControls(viewer);
  applyUrl(viewer);
}).catch((error) => {
  document.getElementById("error").textContent = String(error.message || error);
  document.body.dataset.error = String(error.message || error);
  console.error(error);
});
