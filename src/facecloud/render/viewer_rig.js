  // facecloud viewer, expression rig part: inserted into viewer.html's script for a rig's
  // page (facecloud.render.viewer.rig_viewer_html), in the scope of its other code.
  // ---- an expression rig: X(w) = X0 + sum_k w_k D_k (facecloud.rig.Rig.blend), per slider ----
  const rig = (function () {
    const K = R.names.length, n = R.n;
    function arr(Type, blob) { const u8 = decode(data.blobs[blob]); return new Type(u8.buffer, 0, u8.byteLength / Type.BYTES_PER_ELEMENT); }
    const xyz0 = arr(Float32Array, R.xyz0), nrm0 = arr(Int8Array, R.nrm0), col0 = arr(Uint8Array, R.col0);
    const dX = R.d_xyz.map(function (b) { return arr(Int16Array, b); });
    const dN = R.d_nrm.map(function (b) { return arr(Int8Array, b); });
    const dC = R.d_col ? R.d_col.map(function (b) { return arr(Int8Array, b); }) : null;
    const S0 = R.shown0.map(function (b) { return arr(Float32Array, b); }), dS = R.d_shown.map(function (b) { return arr(Float32Array, b); });
    const r0 = arr(Float32Array, R.rad), G0 = R.grow0.map(function (b) { return arr(Float32Array, b); }), dG = R.d_grow.map(function (b) { return arr(Float32Array, b); });
    const P = new Float32Array(3 * n), N = new Float32Array(3 * n), C = new Float32Array(3 * n), A = new Float32Array(n);
    const Rf = new Float32Array(n), Rb = new Uint8Array(n);
    const buf = { pos: gl.createBuffer(), nrm: gl.createBuffer(), col: gl.createBuffer(), alpha: gl.createBuffer(), rad: gl.createBuffer() };
    const weights = new Array(K).fill(0);
    function blend() {
      P.set(xyz0);
      for (let i = 0; i < 3 * n; i++) { N[i] = nrm0[i] / 127; C[i] = col0[i] / 255; }
      for (let k = 0; k < K; k++) {
        const w = weights[k];
        if (w === 0) continue;
        const s = w * R.d_xyz_scale[k] / 32767, sn = w * 2 / 127, sc = w / 127, dx = dX[k], dn = dN[k], dc = dC ? dC[k] : null;
        for (let i = 0; i < 3 * n; i++) { P[i] += s * dx[i]; N[i] += sn * dn[i]; }
        if (dc) for (let i = 0; i < 3 * n; i++) C[i] += sc * dc[i];
      }
      for (let i = 0; i < n; i++) {
        const a = 3 * i, len = Math.hypot(N[a], N[a + 1], N[a + 2]) || 1;
        N[a] /= len; N[a + 1] /= len; N[a + 2] /= len;
        let o = 1;  // the smallest of the expressions' ramps (facecloud.rig.Rig.opacity)
        let r = r0[i];  // and the splat radius, each expression's positive growth added (Rig.radii)
        for (let k = 0; k < K; k++) {
          o = Math.min(o, S0[k][i] + weights[k] * dS[k][i]);
          r += Math.max(G0[k][i] + weights[k] * dG[k][i], 0);
        }
        o = Math.max(o, 0);
        A[i] = o < 1 / 512 ? 0 : o;
        Rf[i] = r;
        Rb[i] = Math.min(Math.max(Math.round(r / data.radius_max * 255), 1), 255);
      }
      for (let i = 0; i < 3 * n; i++) C[i] = Math.min(Math.max(C[i], 0), 1);
      [[buf.pos, P], [buf.nrm, N], [buf.col, C], [buf.alpha, A], [buf.rad, Rb]].forEach(function (e) {
        gl.bindBuffer(gl.ARRAY_BUFFER, e[0]);
        gl.bufferData(gl.ARRAY_BUFFER, e[1], gl.DYNAMIC_DRAW);
      });
    }
    return { K: K, n: n, weights: weights, blend: blend, buf: buf, P: P, A: A, R: Rf, dirty: true };
  })();
  function rigControls() {  // one slider per expression instead of the time line
    [playBtn, time, tlabel].forEach(function (e) { e.style.display = "none"; });
    const panel = document.getElementById("rig");
    panel.style.display = "flex";
    const sliders = R.names.map(function (name, k) {
      const label = document.createElement("label"), input = document.createElement("input"), value = document.createElement("span");
      input.type = "range"; input.min = String(-R.limit); input.max = String(R.limit); input.step = "0.01"; input.value = "0";
      input.setAttribute("aria-label", name); input.dataset.k = String(k);
      value.textContent = "0.00";
      label.append(name, input, value);
      panel.appendChild(label);
      input.addEventListener("input", function () {
        rig.weights[k] = Number(input.value); value.textContent = rig.weights[k].toFixed(2);
        rig.dirty = true; dirty = true;
      });
      return [input, value];
    });
    api.names = R.names.slice();
    api.weights = function () { return rig.weights.slice(); };
    api.setWeights = function (w) {
      w.forEach(function (v, k) { rig.weights[k] = Number(v); sliders[k][0].value = String(v); sliders[k][1].textContent = Number(v).toFixed(2); });
      rig.dirty = true; draw();
    };
    api.positions = function () { return Array.from(rig.P); };
    api.opacity = function () { return Array.from(rig.A); };
    api.radii = function () { return Array.from(rig.R); };
    msg.textContent = rig.K + " expression" + (rig.K > 1 ? "s" : "") + ", " + rig.n +
      " points - sliders: weights, drag: orbit, wheel: zoom, double-click: reset";
  }
