// paintlight web viewer: relight a published painting in the browser with WebGL 2.
//
// Reads window.PAINTLIGHT_MANIFEST (manifest.js) and the tiles tiles/<level>/<row>_<col>.js
// (each calls paintlightTile(key, dataUrl) with a PNG whose vertically stacked RGB layers hold the
// byte planes; see catalog/bundle.py). No third-party code, no request outside the bundle folder.
//
// The fragment shader evaluates the same forward model as paintlight.models <model>.evaluate plus
// the residual term of paintlight.render.relight:
//     I = clip(model(params, L, V) + sum_k w_k(L) (mean[k] + sum_m c_m basis[m, k]), 0, 1)
// in linear light, then encodes for display (sRGB for srgb assets). The interpolation weights w_k
// depend on the light only, so they are computed here on the CPU (basisWeights, a port of
// paintlight.render.basis_weights) and the interpolated mean (C values) and basis (M x C) are
// passed as uniforms.
//
// Light-basis assets (family "light", paintlight.lightbasis) have no reflectance model: their
// display value is y(L) = b(L)^T (c0 + V q), q the dequantised planes, so per light the CPU
// evaluates the basis b(L) at the light's nominal direction (lightBasisValues, a port of
// paintlight.lightbasis.LightBasis.values), then mean(L) = b(L)^T c0 and comp_m(L) = b(L)^T V_m
// (uniforms), and the shader computes lin = decode(clamp(mean(L) + sum_m q_m comp_m(L), 0, 1)),
// as paintlight.lightbasis.LightBasisModel.evaluate does.
//
// Test hooks: window.paintlightViewer.{setLight, getLight, setMode, setView, setCanvasSize, ready,
// stats}.

(function () {
  "use strict";

  const man = window.PAINTLIGHT_MANIFEST;
  const $ = (id) => document.getElementById(id);
  const errorBox = $("error");

  function fail(msg) {
    errorBox.style.display = "block";
    errorBox.textContent = msg;
    console.error("paintlight viewer: " + msg);
  }
  if (!man || man.format !== "paintlight-bundle") {
    fail("manifest.js is missing or is not a paintlight bundle manifest");
    return;
  }

  // ------------------------------------------------------------------------------------------
  // Small vector helpers (float64 on the CPU; the shader works in float32)

  const norm3 = (v) => {
    const n = Math.hypot(v[0], v[1], v[2]);
    return [v[0] / n, v[1] / n, v[2] / n];
  };
  const dot3 = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  // The manifest writes float32 values as their shortest decimal; Math.fround gives back the
  // exact float32 (a double read of "0.1" is not float32(0.1)), so the CPU side here works on
  // the same numbers as paintlight.render.
  for (const key of ["light_dirs", "light_positions_mm", "camera_mm", "residual_mean", "residual_basis"]) {
    if (Array.isArray(man[key])) man[key] = man[key].map(Math.fround);
  }
  if (man.light) {
    for (const key of ["mean", "components", "scale", "bias"]) man.light[key] = man.light[key].map(Math.fround);
    // the basis description stays float64, as LightBasis.from_dict reads it
  }
  const K = man.n_lights, C = man.channels, M = man.n_components;
  const lightDirs = [];
  for (let k = 0; k < K; k++) lightDirs.push(man.light_dirs.slice(3 * k, 3 * k + 3));

  // Principal xy axis of the captured lights (paintlight.geometry.arc_axis): the arc's plane.
  function arcAxis(dirs) {
    let sxx = 0, sxy = 0, syy = 0;
    for (const d of dirs) { sxx += d[0] * d[0]; sxy += d[0] * d[1]; syy += d[1] * d[1]; }
    // largest eigenvector of [[sxx, sxy], [sxy, syy]]
    const tr = sxx + syy, det = sxx * syy - sxy * sxy;
    const lam = tr / 2 + Math.sqrt(Math.max(0, tr * tr / 4 - det));
    let u = Math.abs(sxy) > 1e-15 ? [lam - syy, sxy] : (sxx >= syy ? [1, 0] : [0, 1]);
    const n = Math.hypot(u[0], u[1]);
    u = [u[0] / n, u[1] / n];
    if (u[0] < -1e-12 || (Math.abs(u[0]) <= 1e-12 && u[1] < 0)) u = [-u[0], -u[1]];
    if (!isFinite(u[0]) || !isFinite(u[1])) u = [1, 0];
    return u;
  }
  const axis = arcAxis(lightDirs);

  // ------------------------------------------------------------------------------------------
  // Residual basis interpolation: port of paintlight.render.basis_weights.
  // BASIS_WEIGHTS_BEGIN (a port of paintlight/render.py; man.interp holds the light-set part,
  // computed in Python by catalog.bundle.interpolation_data; tests/test_web.py compares the two)
  const SNAP_RAD = 1e-6;
  function smoothFade(delta, fadeRad) {
    if (fadeRad <= 0) return delta <= 1e-12 ? 1 : 0;
    const t = Math.min(Math.max(delta / fadeRad, 0), 1);
    return 1 - t * t * (3 - 2 * t);
  }
  const clamp1 = (x) => Math.min(1, Math.max(-1, x));
  function arcWeights(l, ip) {
    const e1 = [ip.axis[0], ip.axis[1], 0];
    const theta = Math.atan2(dot3(l, e1), l[2]);
    const nodes = ip.nodes, G = nodes.length;
    const tc = Math.min(Math.max(theta, nodes[0]), nodes[G - 1]);
    const p = [Math.sin(tc) * e1[0], Math.sin(tc) * e1[1], Math.cos(tc)];
    const delta = Math.acos(clamp1(dot3(l, p)));
    const wg = new Float64Array(G);
    if (G === 1) wg[0] = 1;
    else {
      // searchsorted(nodes, tc, side="right") - 1, clipped to 0 .. G - 2
      let i = 0;
      while (i < G && nodes[i] <= tc) i++;
      i = Math.min(Math.max(i - 1, 0), G - 2);
      const t = (tc - nodes[i]) / (nodes[i + 1] - nodes[i]);
      wg[i] = 1 - t;
      wg[i + 1] += t;
    }
    const w = new Float64Array(ip.inverse.length);
    for (let k = 0; k < w.length; k++) w[k] = wg[ip.inverse[k]] / ip.counts[ip.inverse[k]];
    return [w, delta];
  }
  function equidistant(d) {
    const r = Math.hypot(d[0], d[1]);
    const polar = Math.atan2(r, d[2]);
    const s = r > 1e-12 ? polar / r : 1;
    return [d[0] * s, d[1] * s];
  }
  function unproject(q) {
    const polar = Math.hypot(q[0], q[1]);
    const s = polar > 1e-12 ? Math.sin(polar) / polar : 1;
    return [q[0] * s, q[1] * s, Math.cos(polar)];
  }
  function domeWeights(l, dirs, ip) {
    const qk = dirs.map(equidistant);
    const q = equidistant(l);
    const w = new Float64Array(dirs.length);
    // barycentric coordinates in the triangle that holds q (scipy's find_simplex + transform)
    for (const [i0, i1, i2] of ip.triangles) {
      const a = qk[i0], b = qk[i1], c = qk[i2];
      const m00 = a[0] - c[0], m01 = b[0] - c[0], m10 = a[1] - c[1], m11 = b[1] - c[1];
      const det = m00 * m11 - m01 * m10;
      const dx = q[0] - c[0], dy = q[1] - c[1];
      const b0 = (m11 * dx - m01 * dy) / det, b1 = (-m10 * dx + m00 * dy) / det, b2 = 1 - b0 - b1;
      const eps = 1e-12;
      if (b0 >= -eps && b1 >= -eps && b2 >= -eps) {
        w[i0] += b0; w[i1] += b1; w[i2] += b2;
        return [w, 0];
      }
    }
    // outside the hull: the weights of the nearest hull point, faded by the angle to it
    let best = Infinity, be = 0, bt = 0, bf = null;
    ip.hull.forEach(([ia, ib], e) => {
      const a = qk[ia], b = qk[ib];
      const ab = [b[0] - a[0], b[1] - a[1]];
      let t = ((q[0] - a[0]) * ab[0] + (q[1] - a[1]) * ab[1]) / Math.max(ab[0] * ab[0] + ab[1] * ab[1], 1e-300);
      t = Math.min(Math.max(t, 0), 1);
      const f = [a[0] + t * ab[0], a[1] + t * ab[1]];
      const d2 = (q[0] - f[0]) ** 2 + (q[1] - f[1]) ** 2;
      if (d2 < best) { best = d2; be = e; bt = t; bf = f; }
    });
    const [ia, ib] = ip.hull[be];
    w[ia] += 1 - bt;
    w[ib] += bt;
    return [w, Math.acos(clamp1(dot3(l, unproject(bf))))];
  }
  function basisWeights(light, dirs, ip) {
    const l = norm3(light);
    const dn = dirs.map(norm3);
    const [w, delta] = ip.kind === "dome" ? domeWeights(l, dn, ip) : arcWeights(l, ip);
    const s = smoothFade(delta, ip.fade_deg * Math.PI / 180);
    for (let k = 0; k < w.length; k++) w[k] *= s;
    // a light within SNAP_RAD of a captured light is that light: exactly one-hot
    let bestK = 0, bestC = -Infinity;
    for (let k = 0; k < dn.length; k++) {
      const c = clamp1(dot3(l, dn[k]));
      if (c > bestC) { bestC = c; bestK = k; }
    }
    if (Math.acos(bestC) < SNAP_RAD) { w.fill(0); w[bestK] = 1; }
    return w;
  }
  // BASIS_WEIGHTS_END

  // ------------------------------------------------------------------------------------------
  // Light bases: port of paintlight.lightbasis.LightBasis.values (one function per kind).
  // LIGHT_BASIS_BEGIN (tests/test_web_light.py compares every kind with Python)

  // paintlight.models.linear.ptm_basis
  function ptmValues(l) {
    const u = l[0], v = l[1];
    return [u * u, v * v, u * v, u, v, 1];
  }
  // paintlight.models.linear.hsh_basis: orders 2 and 3 in the RTI tools' order and normalisation
  function hshRtiValues(l, order) {
    const t = Math.min(Math.max(l[2], 0), 1);
    const phi = Math.atan2(l[1], l[0]);
    const w = Math.sqrt(Math.max(t - t * t, 0));
    const cp = Math.cos(phi), sp = Math.sin(phi);
    const b = [
      1 / Math.sqrt(2 * Math.PI),
      Math.sqrt(6 / Math.PI) * cp * w,
      Math.sqrt(3 / (2 * Math.PI)) * (2 * t - 1),
      Math.sqrt(6 / Math.PI) * sp * w,
    ];
    if (order >= 3) {
      b.push(
        Math.sqrt(30 / Math.PI) * Math.cos(2 * phi) * (t * t - t),
        Math.sqrt(30 / Math.PI) * cp * (2 * t - 1) * w,
        Math.sqrt(5 / (2 * Math.PI)) * (1 - 6 * t + 6 * t * t),
        Math.sqrt(30 / Math.PI) * sp * (2 * t - 1) * w,
        Math.sqrt(30 / Math.PI) * Math.sin(2 * phi) * (t * t - t),
      );
    }
    return b;
  }
  // paintlight.lightbasis._hsh_legendre: P[l][m], l < order, no Condon-Shortley phase
  function hshLegendre(x, order) {
    const s = Math.sqrt(Math.max(1 - x * x, 0));
    const P = [];
    for (let l = 0; l < order; l++) P.push(new Array(order).fill(0));
    P[0][0] = 1;
    for (let m = 0; m < order; m++) {
      if (m > 0) P[m][m] = (2 * m - 1) * s * P[m - 1][m - 1];
      if (m + 1 < order) P[m + 1][m] = (2 * m + 1) * x * P[m][m];
      for (let l = m + 2; l < order; l++) {
        P[l][m] = ((2 * l - 1) * x * P[l - 1][m] - (l + m - 1) * P[l - 2][m]) / (l - m);
      }
    }
    return P;
  }
  function factorial(n) { let f = 1; for (let i = 2; i <= n; i++) f *= i; return f; }
  // paintlight.lightbasis.hsh_values: degree l then m from -l to l
  function hshValues(l, order) {
    if (order === 2 || order === 3) return hshRtiValues(l, order);
    const t = Math.min(Math.max(l[2], 0), 1);
    const x = 2 * t - 1;
    const phi = Math.atan2(l[1], l[0]);
    const P = hshLegendre(x, order);
    const out = [];
    for (let d = 0; d < order; d++) {
      for (let m = -d; m <= d; m++) {
        const a = Math.abs(m);
        const Kn = Math.sqrt((2 * d + 1) / (2 * Math.PI) * (factorial(d - a) / factorial(d + a)));
        if (m === 0) out.push(Kn * P[d][0]);
        else if (m > 0) out.push(Math.SQRT2 * Kn * Math.cos(m * phi) * P[d][m]);
        else out.push(Math.SQRT2 * Kn * Math.sin(a * phi) * P[d][a]);
      }
    }
    return out;
  }
  function squaredDistances(l, centres) {
    return centres.map((c) => (l[0] - c[0]) ** 2 + (l[1] - c[1]) ** 2 + (l[2] - c[2]) ** 2);
  }
  // LightBasis.values, kind "kernel": Gaussians exp(-|l - l_j|^2 / (2 sigma^2))
  function kernelValues(l, basis) {
    const s2 = basis.sigma * basis.sigma;
    return squaredDistances(l, basis.centres).map((d2) => Math.exp(-d2 / (2 * s2)));
  }
  // LightBasis.values, kind "nrbf": relight's normalised weights, shifted by the nearest centre
  function nrbfValues(l, basis) {
    const s2 = basis.sigma * basis.sigma;
    const d2 = squaredDistances(l, basis.centres);
    const lo = Math.min(...d2);
    const e = d2.map((d) => Math.exp(-(d - lo) / s2));
    const sum = e.reduce((a, b) => a + b, 0);
    return e.map((v) => v / sum);
  }
  function lightBasisValues(basis, l) {
    if (basis.kind === "ptm") return ptmValues(l);
    if (basis.kind === "hsh") return hshValues(l, basis.order);
    if (basis.kind === "kernel") return kernelValues(l, basis);
    if (basis.kind === "nrbf") return nrbfValues(l, basis);
    throw new Error("unknown light basis " + basis.kind);
  }
  // Representation.at: mean(L) (C) and comp_m(L) (M x C), float64 sums of the float32 tables
  function lightTablesAt(lt, l) {
    const b = lightBasisValues(lt.basis, l);
    const nb = lt.n_basis, Mq = lt.n_planes;
    const mean = new Float64Array(C), comps = new Float64Array(Mq * C);
    for (let j = 0; j < nb; j++) {
      for (let c = 0; c < C; c++) mean[c] += b[j] * lt.mean[j * C + c];
      for (let m = 0; m < Mq; m++) {
        for (let c = 0; c < C; c++) comps[m * C + c] += b[j] * lt.components[(m * nb + j) * C + c];
      }
    }
    return [b, mean, comps];
  }
  // LIGHT_BASIS_END

  // ------------------------------------------------------------------------------------------
  // WebGL setup

  const canvas = $("view");
  const gl = canvas.getContext("webgl2", {
    antialias: false, alpha: false, premultipliedAlpha: false, preserveDrawingBuffer: true,
  });
  if (!gl) { fail("this browser has no WebGL 2"); return; }

  const nLayers = man.n_layers;
  const planes = man.planes;
  const family = man.family;

  function glslFloat(x) {
    let s = Number(x).toPrecision(9);
    if (!/[.eE]/.test(s)) s += ".0";
    return s;
  }

  // GLSL that decodes every scalar channel into a float named by channelVar().
  function channelVar(p) { return "ch_" + p.name.replace(/[^A-Za-z0-9]/g, "_"); }
  function decodeGLSL() {
    const out = [];
    for (let l = 0; l < nLayers; l++) {
      out.push(`  vec3 lay${l} = floor(texelFetch(uTex, ivec3(ip, ${l}), 0).rgb * 255.0 + 0.5);`);
    }
    const byteRef = (b) => `lay${Math.floor(b / 3)}.${"rgb"[b % 3]}`;
    for (const p of planes) {
      let t;
      if (p.bits === 8) t = `${byteRef(p.bytes[0])} / 255.0`;
      else t = `(${byteRef(p.bytes[0])} * 256.0 + ${byteRef(p.bytes[1])}) / 65535.0`;
      if (p.transfer === "log") {
        out.push(`  float ${channelVar(p)} = ${glslFloat(p.bias)} * (exp(${glslFloat(p.scale)} * (${t})) - 1.0);`);
        continue;
      }
      if (p.transfer === "srgb") t = `srgbToLinear(${t})`;
      out.push(`  float ${channelVar(p)} = ${glslFloat(p.bias)} + ${glslFloat(p.scale)} * (${t});`);
    }
    return out.join("\n");
  }
  const ch = (name) => channelVar({ name });
  const vecC = (param) => {
    const parts = [];
    for (let c = 0; c < C; c++) parts.push(ch(`${param}[${c}]`));
    return C === 3 ? `vec3(${parts.join(", ")})` : `vec3(${parts[0]})`;
  };

  // The forward model, in GLSL, per family. MODEL_GLSL_BEGIN (mirrors paintlight.models)
  function modelGLSL() {
    if (family === "paper") {
      return `
  vec3 kd = ${vecC("kd")};
  vec3 ks = ${vecC("ks")};
  vec3 N = vec3(${ch("normal[0]")}, ${ch("normal[1]")}, 0.0);
  N.z = sqrt(max(0.0, 1.0 - N.x * N.x - N.y * N.y));
  N = normalize(N);
  float shin = max(${ch("shininess")}, 1e-3);
  int lobe = int(${ch("lobe")} + 0.5);   // 0 none, 1 half vector (Blinn), 2 N.L (paper eq. 2)
  float ndl = max(dot(N, L), 0.0);
  vec3 diffuse = kd * ndl;
  vec3 specular = vec3(0.0);
  if (lobe != 0) {
    vec3 X = L;
    if (lobe == 1) {
      vec3 Hv = L + V;
      float hn = length(Hv);
      X = hn > 1e-6 ? Hv / max(hn, 1e-6) : vec3(0.0, 0.0, 1.0);
    }
    float h = max(dot(N, X), 0.0);
    specular = h > 0.0 ? ks * exp(shin * log(max(h, TINY))) : vec3(0.0);
  }
  vec3 model = diffuse + specular;
  vec3 albedo = kd;
  vec3 normalVis = N * 0.5 + 0.5;`;
    }
    if (family === "light") {
      // paintlight.lightbasis.LightBasisModel.evaluate: decode(clip(b(L)^T (c0 + V q), 0, 1))
      const lines = ["  vec3 disp = uLightMean;"];
      for (let m = 0; m < man.light.n_planes; m++) lines.push(`  disp += ${ch(`q[${m}]`)} * uLightComp[${m}];`);
      return `
${lines.join("\n")}
  disp = clamp(disp, 0.0, 1.0);
  vec3 model = uSrgb == 1 ? vec3(srgbToLinear(disp.r), srgbToLinear(disp.g), srgbToLinear(disp.b)) : disp;
  vec3 diffuse = model;
  vec3 specular = vec3(0.0);
  vec3 albedo = model;
  vec3 normalVis = vec3(0.5, 0.5, 1.0);`;
    }
    if (family === "ptm") {
      const terms = ["L.x * L.x", "L.y * L.y", "L.x * L.y", "L.x", "L.y", "1.0"];
      const sum = [];
      for (let j = 0; j < 6; j++) {
        const parts = [];
        for (let c = 0; c < C; c++) parts.push(ch(`coef[${j},${c}]`));
        sum.push(`(${terms[j]}) * ${C === 3 ? `vec3(${parts.join(", ")})` : `vec3(${parts[0]})`}`);
      }
      const cj = (j) => ch(`coef[${j},${C === 3 ? 1 : 0}]`); // green (or grey) for the normal view
      return `
  vec3 model = ${sum.join(" + ")};
  vec3 diffuse = model;
  vec3 specular = vec3(0.0);
  vec3 albedo = ${sum[5]};
  // PTM normal estimate: the maximum of the biquadratic (Malzbender et al. 2001, eq. 16-17)
  float a0 = ${cj(0)}, a1 = ${cj(1)}, a2 = ${cj(2)}, a3 = ${cj(3)}, a4 = ${cj(4)};
  float den = 4.0 * a0 * a1 - a2 * a2;
  vec2 luv = abs(den) > 1e-12 ? vec2((a2 * a4 - 2.0 * a1 * a3) / den, (a2 * a3 - 2.0 * a0 * a4) / den) : vec2(0.0);
  if (dot(luv, luv) > 1.0) luv = normalize(luv);
  vec3 normalVis = vec3(luv, sqrt(max(0.0, 1.0 - dot(luv, luv)))) * 0.5 + 0.5;`;
    }
    // hsh: hemispherical harmonics in (theta, phi) of the light
    const order = man.hsh_order;
    const nb = order * order;
    const basis = hshBasisGLSL(order);
    const sum = [];
    for (let j = 0; j < nb; j++) {
      const parts = [];
      for (let c = 0; c < C; c++) parts.push(ch(`coef[${j},${c}]`));
      sum.push(`hb[${j}] * ${C === 3 ? `vec3(${parts.join(", ")})` : `vec3(${parts[0]})`}`);
    }
    return `
  float hb[${nb}];
${basis}
  vec3 model = ${sum.join(" + ")};
  vec3 diffuse = model;
  vec3 specular = vec3(0.0);
  vec3 albedo = model;
  vec3 normalVis = vec3(0.5, 0.5, 1.0);`;
  }

  function hshBasisGLSL(order) {
    // paintlight.models.linear.hsh_basis: t = clip(L.z, 0, 1), phi = atan2(L.y, L.x), w = sqrt(t - t^2)
    const lines = [
      "  float phi = atan(L.y, L.x);",
      "  float ct = clamp(L.z, 0.0, 1.0);",
      "  float cp = cos(phi), sp = sin(phi), c2p = cos(2.0 * phi), s2p = sin(2.0 * phi);",
      "  float r = sqrt(max(0.0, ct - ct * ct));",
      "  hb[0] = 1.0 / sqrt(2.0 * 3.141592653589793);",
      "  hb[1] = sqrt(6.0 / 3.141592653589793) * cp * r;",
      "  hb[2] = sqrt(3.0 / (2.0 * 3.141592653589793)) * (-1.0 + 2.0 * ct);",
      "  hb[3] = sqrt(6.0 / 3.141592653589793) * r * sp;",
    ];
    if (order >= 3) {
      lines.push(
        "  hb[4] = sqrt(30.0 / 3.141592653589793) * c2p * (-ct + ct * ct);",
        "  hb[5] = sqrt(30.0 / 3.141592653589793) * cp * (-1.0 + 2.0 * ct) * r;",
        "  hb[6] = sqrt(5.0 / (2.0 * 3.141592653589793)) * (1.0 - 6.0 * ct + 6.0 * ct * ct);",
        "  hb[7] = sqrt(30.0 / 3.141592653589793) * sp * (-1.0 + 2.0 * ct) * r;",
        "  hb[8] = sqrt(30.0 / 3.141592653589793) * (-ct + ct * ct) * s2p;",
      );
    }
    return lines.join("\n");
  }
  // MODEL_GLSL_END

  function residualGLSL() {
    if (M === 0) return "  vec3 res = vec3(0.0);";
    const lines = ["  vec3 res = uResMean;"];
    for (let m = 0; m < M; m++) lines.push(`  res += ${ch(`res[${m}]`)} * uBasis[${m}];`);
    return lines.join("\n");
  }

  const vsSource = `#version 300 es
in vec2 aCorner;            // (0,0) .. (1,1) over the tile
uniform vec2 uTileOrigin;   // tile's top-left in level pixels
uniform vec2 uTileSize;     // tile's size in level pixels
uniform vec2 uLevelToImage; // level pixel -> level-0 pixel scale
uniform vec2 uCentre;       // level-0 pixel at the canvas centre
uniform float uZoom;        // canvas pixels per level-0 pixel
uniform vec2 uCanvas;       // canvas size in pixels
out vec2 vTex;              // position within the tile, in level pixels
out vec2 vImage;            // position in level-0 pixels
void main() {
  vTex = aCorner * uTileSize;
  vec2 img = (uTileOrigin + vTex) * uLevelToImage;
  vImage = img;
  vec2 s = (img - uCentre) * uZoom + 0.5 * uCanvas;
  gl_Position = vec4(s.x / uCanvas.x * 2.0 - 1.0, 1.0 - s.y / uCanvas.y * 2.0, 0.0, 1.0);
}`;

  const fsSource = `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2DArray;
uniform sampler2DArray uTex;
uniform vec2 uTileOrigin;
uniform vec2 uTileSize;
uniform vec2 uLevelToImage;
uniform vec2 uImageSize;     // level-0 W, H
uniform vec2 uSizeMm;        // painting width_mm, height_mm (0 when unknown)
uniform vec3 uLight;         // unit direction, or position in mm when uLightIsPos
uniform int uLightIsPos;
uniform vec3 uCamera;
uniform int uHasCamera;
uniform int uMode;           // 0 relit, 1 diffuse colour, 2 normals, 3 specular only
uniform int uSrgb;
uniform vec3 uResMean;
uniform vec3 uBasis[${Math.max(M, 1)}];
uniform vec3 uLightMean;     // light family: b(L)^T c0
uniform vec3 uLightComp[${Math.max(man.light ? man.light.n_planes : 0, 1)}]; // light family: b(L)^T V_m
in vec2 vTex;
in vec2 vImage;
out vec4 outColor;
const float TINY = 1e-30;

float srgbToLinear(float v) {
  return v <= 0.04045 ? v / 12.92 : pow((v + 0.055) / 1.055, 2.4);
}
vec3 linearToSrgb(vec3 v) {
  v = clamp(v, 0.0, 1.0);
  vec3 lo = v * 12.92;
  vec3 hi = 1.055 * pow(max(v, vec3(0.0031308)), vec3(1.0 / 2.4)) - 0.055;
  return mix(hi, lo, vec3(lessThanEqual(v, vec3(0.0031308))));
}

void main() {
  ivec2 ip = clamp(ivec2(floor(vTex)), ivec2(0), ivec2(uTileSize) - 1);
  // pixel centre on the painting plane, mm (paintlight.geometry.pixel_positions_mm), y up
  vec2 centre = (uTileOrigin + vec2(ip) + 0.5) * uLevelToImage;
  vec3 P = vec3((centre.x / uImageSize.x - 0.5) * uSizeMm.x, (0.5 - centre.y / uImageSize.y) * uSizeMm.y, 0.0);
  vec3 L = uLightIsPos == 1 ? normalize(uLight - P) : normalize(uLight);
  vec3 V = uHasCamera == 1 ? normalize(uCamera - P) : vec3(0.0, 0.0, 1.0);
${decodeGLSL()}
${modelGLSL()}
${residualGLSL()}
  vec3 lin;
  if (uMode == 0) lin = clamp(model + res, 0.0, 1.0);
  else if (uMode == 1) lin = clamp(albedo, 0.0, 1.0);
  else if (uMode == 3) lin = clamp(specular, 0.0, 1.0);
  else { outColor = vec4(normalVis, 1.0); return; }
  outColor = vec4(uSrgb == 1 ? linearToSrgb(lin) : lin, 1.0);
}`;

  function compile(type, src) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) {
      throw new Error("shader: " + gl.getShaderInfoLog(s) + "\n" + src);
    }
    return s;
  }
  let prog;
  try {
    prog = gl.createProgram();
    gl.attachShader(prog, compile(gl.VERTEX_SHADER, vsSource));
    gl.attachShader(prog, compile(gl.FRAGMENT_SHADER, fsSource));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error("link: " + gl.getProgramInfoLog(prog));
  } catch (e) {
    fail(String(e.message || e));
    return;
  }
  gl.useProgram(prog);
  const U = {};
  for (const n of ["uTex", "uTileOrigin", "uTileSize", "uLevelToImage", "uCentre", "uZoom", "uCanvas",
    "uImageSize", "uSizeMm", "uLight", "uLightIsPos", "uCamera", "uHasCamera", "uMode", "uSrgb",
    "uResMean", "uBasis", "uLightMean", "uLightComp"]) {
    U[n] = gl.getUniformLocation(prog, n);
  }
  const vao = gl.createVertexArray();
  gl.bindVertexArray(vao);
  const vbo = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, vbo);
  gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([0, 0, 1, 0, 0, 1, 1, 1]), gl.STATIC_DRAW);
  const aCorner = gl.getAttribLocation(prog, "aCorner");
  gl.enableVertexAttribArray(aCorner);
  gl.vertexAttribPointer(aCorner, 2, gl.FLOAT, false, 0, 0);
  gl.uniform1i(U.uTex, 0);
  gl.uniform2f(U.uImageSize, man.width, man.height);
  gl.uniform2f(U.uSizeMm, man.width_mm || 0, man.height_mm || 0);
  gl.uniform1i(U.uLightIsPos, man.light_kind === "positions" ? 1 : 0);
  gl.uniform1i(U.uHasCamera, man.camera_mm ? 1 : 0);
  if (man.camera_mm) gl.uniform3fv(U.uCamera, man.camera_mm);
  gl.uniform1i(U.uSrgb, man.colorspace === "srgb" ? 1 : 0);
  gl.pixelStorei(gl.UNPACK_COLORSPACE_CONVERSION_WEBGL, gl.NONE);
  gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, false);
  gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);

  // ------------------------------------------------------------------------------------------
  // State: light, view, mode

  const positions = man.light_kind === "positions";
  // distance at which the light control places a positional light: the rig's mean radius
  let rigRadius = 1;
  if (positions && man.light_positions_mm) {
    let s = 0;
    for (let k = 0; k < K; k++) s += Math.hypot(...man.light_positions_mm.slice(3 * k, 3 * k + 3));
    rigRadius = s / K;
  }
  const state = {
    light: positions ? [0, 0, rigRadius] : [0, 0, 1], // capture's convention
    zoom: 1, cx: man.width / 2, cy: man.height / 2,
    mode: 0,
  };
  const MODES = { relit: 0, diffuse: 1, normals: 2, specular: 3 };

  function lightDirection() {
    return norm3(state.light);
  }

  // the light's nominal direction as paintlight.render passes it to a nominal-light model (float32)
  const nominalDirection = () => norm3(state.light).map(Math.fround);

  function updateLightUniforms() {
    gl.uniform3fv(U.uLight, state.light);
    if (family === "light") {
      const Mq = man.light.n_planes;
      const [, mean, comps] = lightTablesAt(man.light, nominalDirection());
      const m3 = new Float32Array(3), c3 = new Float32Array(3 * Math.max(Mq, 1));
      for (let c = 0; c < 3; c++) {
        const cc = C === 1 ? 0 : c;
        m3[c] = mean[cc];
        for (let m = 0; m < Mq; m++) c3[3 * m + c] = comps[m * C + cc];
      }
      gl.uniform3fv(U.uLightMean, m3);
      gl.uniform3fv(U.uLightComp, c3);
    }
    if (M > 0) {
      const w = basisWeights(lightDirection(), lightDirs, man.interp);
      const mean = new Float32Array(3), basis = new Float32Array(3 * M);
      for (let k = 0; k < K; k++) {
        if (w[k] === 0) continue;
        for (let c = 0; c < C; c++) mean[c] += w[k] * man.residual_mean[k * C + c];
        for (let m = 0; m < M; m++) {
          for (let c = 0; c < C; c++) basis[3 * m + c] += w[k] * man.residual_basis[(m * K + k) * C + c];
        }
      }
      if (C === 1) {
        mean[1] = mean[2] = mean[0];
        for (let m = 0; m < M; m++) basis[3 * m + 1] = basis[3 * m + 2] = basis[3 * m];
      }
      gl.uniform3fv(U.uResMean, mean);
      gl.uniform3fv(U.uBasis, basis);
    }
  }

  // ------------------------------------------------------------------------------------------
  // Tiles: a pyramid, loaded on demand through script tags (works from file:// and http)

  const levels = man.levels;
  const top = levels.length - 1;
  const tiles = new Map(); // key -> {level,row,col,w,h,state,tex,used}
  const queue = [];
  let inFlight = 0;
  const MAX_IN_FLIGHT = 4;
  const MAX_TILES = 192; // textures kept; least recently drawn ones are dropped beyond this
  // firstTileMs: page time when the first tile (the coarsest level) could be drawn
  const stats = { requested: [], loaded: 0, errors: 0, firstTileMs: null };
  const waiting = new Map(); // key -> resolve(dataUrl)
  let frame = 0;

  window.paintlightTile = function (key, dataUrl) {
    const r = waiting.get(key);
    if (r) { waiting.delete(key); r(dataUrl); }
  };

  function tileKey(l, r, c) { return `${l}/${r}_${c}`; }
  function tileInfo(l, r, c, peek) {
    const key = tileKey(l, r, c);
    let t = tiles.get(key);
    if (!t && peek) return null;
    if (!t) {
      const lv = levels[l], T = man.tile;
      t = { key, level: l, row: r, col: c, w: Math.min(T, lv.width - c * T), h: Math.min(T, lv.height - r * T),
        state: "new", tex: null, used: 0, wanted: 0 };
      tiles.set(key, t);
    }
    return t;
  }

  function request(t) {
    if (t.state !== "new") return;
    t.state = "queued";
    queue.push(t);
    pump();
  }

  function pump() {
    while (inFlight < MAX_IN_FLIGHT && queue.length) {
      const t = queue.shift();
      // the view moved on before this tile's turn came: forget it (asked again if needed)
      if (t.wanted < frame - 1 && t.level !== top) { t.state = "new"; tiles.delete(t.key); continue; }
      inFlight++;
      load(t).then(() => {
        t.state = "ready"; stats.loaded++;
        if (stats.firstTileMs === null) stats.firstTileMs = performance.now();
      },
        (e) => { t.state = "failed"; stats.errors++; console.error("paintlight viewer: tile " + t.key + ": " + e); })
        .finally(() => { inFlight--; pump(); schedule(); });
    }
  }

  function load(t) {
    return new Promise((resolve, reject) => {
      const src = man.tile_path.replace("{level}", t.level).replace("{row}", t.row).replace("{col}", t.col);
      stats.requested.push(t.key);
      waiting.set(t.key, (dataUrl) => {
        const img = new Image();
        img.onload = () => {
          try {
            if (img.naturalWidth !== t.w || img.naturalHeight !== t.h * nLayers) {
              throw new Error(`image is ${img.naturalWidth}x${img.naturalHeight}, expected ${t.w}x${t.h * nLayers}`);
            }
            const tex = gl.createTexture();
            gl.bindTexture(gl.TEXTURE_2D_ARRAY, tex);
            gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
            gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
            gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
            gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
            // the PNG's layers are stacked vertically: texImage3D slices it into nLayers images
            gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, gl.RGB8, t.w, t.h, nLayers, 0, gl.RGB, gl.UNSIGNED_BYTE, img);
            t.tex = tex;
            resolve();
          } catch (e) { reject(e); }
        };
        img.onerror = () => reject(new Error("PNG did not decode"));
        img.src = dataUrl;
      });
      const s = document.createElement("script");
      s.src = src;
      s.onload = () => { s.remove(); if (waiting.has(t.key)) { waiting.delete(t.key); reject(new Error("no tile data")); } };
      s.onerror = () => { s.remove(); waiting.delete(t.key); reject(new Error("could not load " + src)); };
      document.head.appendChild(s);
    });
  }

  function evict() {
    if (tiles.size <= MAX_TILES) return;
    const ready = [...tiles.values()].filter((t) => t.state === "ready" && t.level !== top && t.used < frame);
    ready.sort((a, b) => a.used - b.used);
    for (const t of ready.slice(0, tiles.size - MAX_TILES)) {
      gl.deleteTexture(t.tex);
      tiles.delete(t.key);
    }
  }

  // ------------------------------------------------------------------------------------------
  // Drawing

  function desiredLevel() {
    // the finest level whose texels are at least one canvas pixel wide, i.e. zoom * 2^l <= 1
    const l = Math.floor(Math.log2(1 / state.zoom) + 1e-6);
    return Math.max(0, Math.min(top, l));
  }

  function visibleTiles(l, peek) {
    const lv = levels[l], T = man.tile;
    const sx = man.width / lv.width, sy = man.height / lv.height;
    const halfW = canvas.width / 2 / state.zoom, halfH = canvas.height / 2 / state.zoom;
    const x0 = (state.cx - halfW) / sx, x1 = (state.cx + halfW) / sx;
    const y0 = (state.cy - halfH) / sy, y1 = (state.cy + halfH) / sy;
    const c0 = Math.max(0, Math.floor(x0 / T)), c1 = Math.min(lv.cols - 1, Math.floor(x1 / T));
    const r0 = Math.max(0, Math.floor(y0 / T)), r1 = Math.min(lv.rows - 1, Math.floor(y1 / T));
    const out = [];
    for (let r = r0; r <= r1; r++) {
      for (let c = c0; c <= c1; c++) {
        const t = tileInfo(l, r, c, peek);
        if (t) out.push(t);
      }
    }
    // nearest to the centre first
    const mx = state.cx / sx / T, my = state.cy / sy / T;
    out.sort((a, b) => Math.hypot(a.col + 0.5 - mx, a.row + 0.5 - my) - Math.hypot(b.col + 0.5 - mx, b.row + 0.5 - my));
    return out;
  }

  let scheduled = false;
  function schedule() {
    if (scheduled) return;
    scheduled = true;
    requestAnimationFrame(() => { scheduled = false; draw(); });
  }

  function draw() {
    frame++;
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(0.106, 0.106, 0.106, 1);
    gl.clear(gl.COLOR_BUFFER_BIT);
    gl.useProgram(prog);
    gl.bindVertexArray(vao);
    gl.uniform2f(U.uCentre, state.cx, state.cy);
    gl.uniform1f(U.uZoom, state.zoom);
    gl.uniform2f(U.uCanvas, canvas.width, canvas.height);
    gl.uniform1i(U.uMode, state.mode);
    gl.activeTexture(gl.TEXTURE0);
    const want = desiredLevel();
    request(tileInfo(top, 0, 0));
    const wanted = visibleTiles(want);
    for (const t of wanted) { t.wanted = frame; request(t); }
    let complete = wanted.every((t) => t.state === "ready" || t.state === "failed");
    // coarse levels first, finer ones over them: the view is never empty while tiles load
    for (let l = top; l >= want; l--) {
      const lv = levels[l];
      gl.uniform2f(U.uLevelToImage, man.width / lv.width, man.height / lv.height);
      for (const t of (l === want ? wanted : visibleTiles(l, true))) {
        if (t.state !== "ready") continue;
        t.used = frame;
        gl.bindTexture(gl.TEXTURE_2D_ARRAY, t.tex);
        gl.uniform2f(U.uTileOrigin, t.col * man.tile, t.row * man.tile);
        gl.uniform2f(U.uTileSize, t.w, t.h);
        gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
      }
    }
    evict();
    $("status").textContent = `level ${want} of ${top}, zoom ${state.zoom.toFixed(3)}, ` +
      `${stats.loaded} tiles loaded` + (complete ? "" : ", loading...");
    if (complete) for (const r of readyWaiters.splice(0)) r();
  }

  const readyWaiters = [];

  // ------------------------------------------------------------------------------------------
  // View control: fit, 1:1, pan (drag), zoom (wheel, about the cursor)

  let fixedSize = null;
  function resize() {
    const dpr = window.devicePixelRatio || 1;
    if (fixedSize) {
      canvas.classList.add("fixed");
      canvas.style.width = fixedSize[0] / dpr + "px";
      canvas.style.height = fixedSize[1] / dpr + "px";
      canvas.width = fixedSize[0];
      canvas.height = fixedSize[1];
    } else {
      canvas.classList.remove("fixed");
      canvas.width = Math.max(1, Math.round(canvas.clientWidth * dpr));
      canvas.height = Math.max(1, Math.round(canvas.clientHeight * dpr));
    }
    schedule();
  }
  function fit() {
    state.zoom = Math.min(canvas.width / man.width, canvas.height / man.height);
    state.cx = man.width / 2;
    state.cy = man.height / 2;
    schedule();
  }
  new ResizeObserver(resize).observe(canvas);
  resize();
  fit();

  let drag = null;
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY };
    canvas.setPointerCapture(e.pointerId);
    $("stage").classList.add("dragging");
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dpr = window.devicePixelRatio || 1;
    state.cx -= (e.clientX - drag.x) * dpr / state.zoom;
    state.cy -= (e.clientY - drag.y) * dpr / state.zoom;
    drag = { x: e.clientX, y: e.clientY };
    schedule();
  });
  const endDrag = () => { drag = null; $("stage").classList.remove("dragging"); };
  canvas.addEventListener("pointerup", endDrag);
  canvas.addEventListener("pointercancel", endDrag);
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const dpr = window.devicePixelRatio || 1;
    const rect = canvas.getBoundingClientRect();
    const sx = (e.clientX - rect.left) * dpr, sy = (e.clientY - rect.top) * dpr;
    // image point under the cursor stays put
    const ix = (sx - canvas.width / 2) / state.zoom + state.cx;
    const iy = (sy - canvas.height / 2) / state.zoom + state.cy;
    const f = Math.exp(-e.deltaY * 0.0015);
    const minZoom = 0.5 * Math.min(canvas.width / man.width, canvas.height / man.height);
    state.zoom = Math.max(minZoom, Math.min(32, state.zoom * f));
    state.cx = ix - (sx - canvas.width / 2) / state.zoom;
    state.cy = iy - (sy - canvas.height / 2) / state.zoom;
    schedule();
  }, { passive: false });
  $("fit").addEventListener("click", fit);
  $("one").addEventListener("click", () => { state.zoom = 1; schedule(); });

  // ------------------------------------------------------------------------------------------
  // Light control: drag on the hemisphere (seen from above), or along the arc for arc rigs

  const lc = $("light");
  const lctx = lc.getContext("2d");
  const MAX_R = Math.sin(85 * Math.PI / 180); // keep the light above the painting's plane
  function drawLightControl() {
    const w = lc.width, R = w / 2 - 8, cx = w / 2, cy = w / 2;
    lctx.clearRect(0, 0, w, w);
    lctx.fillStyle = "#222";
    lctx.beginPath(); lctx.arc(cx, cy, R, 0, 2 * Math.PI); lctx.fill();
    lctx.strokeStyle = "#444";
    lctx.beginPath(); lctx.arc(cx, cy, R * Math.sin(Math.PI / 4), 0, 2 * Math.PI); lctx.stroke();
    if (man.rig === "arc") {
      lctx.strokeStyle = "#666";
      lctx.beginPath();
      lctx.moveTo(cx - axis[0] * R * MAX_R, cy + axis[1] * R * MAX_R);
      lctx.lineTo(cx + axis[0] * R * MAX_R, cy - axis[1] * R * MAX_R);
      lctx.stroke();
    }
    lctx.fillStyle = "#777";
    for (const d of lightDirs) { lctx.fillRect(cx + d[0] * R - 1.5, cy - d[1] * R - 1.5, 3, 3); }
    const l = lightDirection();
    lctx.fillStyle = "#ffd24a";
    lctx.beginPath(); lctx.arc(cx + l[0] * R, cy - l[1] * R, 6, 0, 2 * Math.PI); lctx.fill();
    const shown = state.light.map((v) => (positions ? v.toFixed(1) : v.toFixed(3)));
    $("lightval").textContent = (positions ? "position mm " : "direction ") + shown.join(", ");
  }
  function lightFromControl(e) {
    const rect = lc.getBoundingClientRect();
    const w = rect.width, R = w / 2 - 8 * (w / lc.width);
    let x = (e.clientX - rect.left - w / 2) / R, y = -(e.clientY - rect.top - w / 2) / R;
    if (man.rig === "arc") {
      const t = x * axis[0] + y * axis[1];
      x = t * axis[0]; y = t * axis[1];
    }
    const r = Math.hypot(x, y);
    if (r > MAX_R) { x *= MAX_R / r; y *= MAX_R / r; }
    const z = Math.sqrt(Math.max(0, 1 - x * x - y * y));
    setLightDirection([x, y, z]);
  }
  let lightDrag = false;
  lc.addEventListener("pointerdown", (e) => { lightDrag = true; lc.setPointerCapture(e.pointerId); lightFromControl(e); });
  lc.addEventListener("pointermove", (e) => { if (lightDrag) lightFromControl(e); });
  lc.addEventListener("pointerup", () => { lightDrag = false; });
  lc.addEventListener("pointercancel", () => { lightDrag = false; });

  function setLightDirection(d) {
    state.light = positions ? d.map((v) => v * rigRadius) : d;
    updateLightUniforms();
    drawLightControl();
    schedule();
  }

  // view toggles; models without a diffuse/specular split offer only what they have
  for (const input of document.querySelectorAll("#modes input")) {
    if (family !== "paper" && (input.value === "specular" || input.value === "diffuse")) {
      input.disabled = true;
      input.parentElement.classList.add("disabled");
    }
    if ((family === "hsh" || family === "light") && input.value === "normals") {
      input.disabled = true;
      input.parentElement.classList.add("disabled");
    }
    input.addEventListener("change", () => { if (input.checked) api.setMode(input.value); });
  }

  // ------------------------------------------------------------------------------------------
  // Page text and the test hooks

  $("title").textContent = man.title || man.id;
  const md = man.metadata || {};
  $("meta").textContent = [md.artist, md.year, md.medium, `${man.width} x ${man.height} px`,
    `model ${man.model}`, M ? `${M} residual components` : "",
    man.light ? `${man.light.basis.kind}${man.light.basis.order || ""} basis, ${man.light.n_planes} planes` : ""].filter(Boolean).join(" \u00b7 ");
  document.title = (man.title || man.id) + " \u2014 paintlight";

  const api = {
    manifest: man,
    stats,
    /** Light in the capture's convention (direction, or position in mm), as `catalog render --light`. */
    setLight(x, y, z) {
      if (positions) state.light = [x, y, z];
      else state.light = norm3([x, y, z]);
      updateLightUniforms(); drawLightControl(); schedule();
    },
    getLight() { return state.light.slice(); },
    setMode(name) {
      if (!(name in MODES)) throw new Error("unknown view " + name);
      state.mode = MODES[name];
      const input = document.querySelector(`#modes input[value="${name}"]`);
      if (input) input.checked = true;
      schedule();
    },
    /** zoom = canvas pixels per image pixel; (cx, cy) = image pixel coordinate at the canvas centre. */
    setView(zoom, cx, cy) {
      state.zoom = zoom;
      if (cx !== undefined) state.cx = cx;
      if (cy !== undefined) state.cy = cy;
      schedule();
    },
    getView() { return { zoom: state.zoom, cx: state.cx, cy: state.cy, level: desiredLevel() }; },
    /** Fix the canvas to w x h device pixels (null: fill the page). */
    setCanvasSize(w, h) { fixedSize = w ? [w, h] : null; resize(); },
    fit,
    /** Resolves once every tile the current view needs is loaded and drawn. */
    ready() {
      return new Promise((resolve) => { readyWaiters.push(resolve); schedule(); });
    },
    basisWeights: (l) => Array.from(basisWeights(norm3(l), lightDirs, man.interp)),
    /** Light family: [b(l), mean(l), comp(l)] for a unit direction l (float64, for the tests). */
    lightTables: (l) => (man.light ? lightTablesAt(man.light, l).map((a) => Array.from(a)) : null),
    /** Any basis description (LightBasis.to_dict) at unit directions: for the tests of the ports. */
    lightBasisValues: (basis, dirs) => dirs.map((l) => lightBasisValues(basis, l)),
  };
  window.paintlightViewer = api;
  updateLightUniforms();
  drawLightControl();
  schedule();
})();
