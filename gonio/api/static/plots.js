// The dashboard's two plots, drawn without any library: the held-out error estimate as inline SVG,
// and the coverage of the (theta_h, theta_d) plane on a <canvas>.
//
// Neither relies on colour alone: the two error series differ by marker shape and line dash, and
// unreachable bins are hatched.

const SVG_NS = "http://www.w3.org/2000/svg";

function svg(name, attrs = {}, text) {
  const node = document.createElementNS(SVG_NS, name);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, String(value));
  if (text !== undefined) node.textContent = text;
  return node;
}

/** About `count` round tick values covering [lo, hi]. */
export function niceTicks(lo, hi, count = 5) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / count;
  const power = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * power).find((s) => s >= raw) ?? 10 * power;
  const ticks = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) ticks.push(+v.toFixed(10));
  return ticks;
}

function compact(n) {
  if (Math.abs(n) >= 1000) return `${+(n / 1000).toFixed(1)}k`;
  return String(+n.toFixed(2));
}

/**
 * The held-out error estimate against readings, as an <svg>.
 * `estimates`: the history records ({readings, psnr, reference: {render_psnr}}); `planned`: the plan's
 * entries (the x axis's end); `final`: the final reconstruction's record, whose render PSNR against
 * the reference (when there is one) ends the true series.
 */
export function historyPlot(estimates, planned, final = null) {
  const W = 560, H = 250, L = 50, R = 14, T = 12, B = 42;
  // the predicted render PSNR against the truth where the record has one, else the held-out PSNR
  const value = (e) => e.estimated_render_psnr ?? e.psnr;
  const heldOut = estimates.filter((e) => Number.isFinite(value(e))).map((e) => [e.readings, value(e)]);
  if (Number.isFinite(final?.estimated_render_psnr)) heldOut.push([final.readings, final.estimated_render_psnr]);
  const truth = estimates.filter((e) => Number.isFinite(e.reference?.render_psnr))
    .map((e) => [e.readings, e.reference.render_psnr]);
  if (Number.isFinite(final?.metrics?.render_psnr)) truth.push([final.readings, final.metrics.render_psnr]);
  const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, role: "img", class: "history-svg" });
  const title = heldOut.length
    ? `Estimated render PSNR over ${heldOut.length} estimate${heldOut.length > 1 ? "s" : ""}, latest `
      + `${heldOut.at(-1)[1].toFixed(1)} dB at ${heldOut.at(-1)[0]} readings`
    : "No estimate yet";
  root.append(svg("title", {}, title));
  if (!heldOut.length && !truth.length) {
    root.append(svg("text", { x: W / 2, y: H / 2, "text-anchor": "middle", class: "plot-empty" },
                    "No estimate yet: the first comes after a fifth of the plan's readings"));
    return root;
  }
  const all = [...heldOut, ...truth];
  const xMax = Math.max(planned || 0, ...all.map((p) => p[0]), 1);
  let yLo = Math.min(...all.map((p) => p[1])), yHi = Math.max(...all.map((p) => p[1]));
  const pad = Math.max(1, (yHi - yLo) * 0.15);
  yLo = Math.floor(yLo - pad); yHi = Math.ceil(yHi + pad);
  const x = (v) => L + (v / xMax) * (W - L - R);
  const y = (v) => T + (1 - (v - yLo) / (yHi - yLo)) * (H - T - B);

  const grid = svg("g", { class: "grid" });
  for (const t of niceTicks(yLo, yHi, 5)) {
    grid.append(svg("line", { x1: L, x2: W - R, y1: y(t), y2: y(t) }));
    grid.append(svg("text", { x: L - 6, y: y(t) + 4, "text-anchor": "end" }, compact(t)));
  }
  for (const t of niceTicks(0, xMax, 5)) {
    grid.append(svg("line", { x1: x(t), x2: x(t), y1: T, y2: H - B, class: "minor" }));
    grid.append(svg("text", { x: x(t), y: H - B + 16, "text-anchor": "middle" }, compact(t)));
  }
  root.append(grid);
  root.append(svg("text", { x: (L + W - R) / 2, y: H - 6, "text-anchor": "middle", class: "axis-label" },
                  "readings measured (time →)"));
  root.append(svg("text", { x: 12, y: (T + H - B) / 2, "text-anchor": "middle", class: "axis-label",
                            transform: `rotate(-90 12 ${(T + H - B) / 2})` }, "PSNR (dB)"));

  const series = (points, cls, marker) => {
    const g = svg("g", { class: cls });
    if (points.length > 1) {
      g.append(svg("polyline", { points: points.map(([a, b]) => `${x(a)},${y(b)}`).join(" "), fill: "none" }));
    }
    for (const [a, b] of points) {
      g.append(marker(x(a), y(b)));
    }
    return g;
  };
  root.append(series(heldOut, "series heldout", (cx, cy) => svg("circle", { cx, cy, r: 4 })));
  root.append(series(truth, "series truth", (cx, cy) => svg("rect", { x: cx - 4, y: cy - 4, width: 8, height: 8 })));

  const legend = svg("g", { class: "legend-svg", transform: `translate(${L + 10} ${T + 8})` });
  legend.append(svg("circle", { cx: 6, cy: 0, r: 4, class: "heldout-marker" }));
  legend.append(svg("text", { x: 16, y: 4 }, "estimated render PSNR, no truth used (circles, solid)"));
  if (truth.length) {
    legend.append(svg("rect", { x: 2, y: 12, width: 8, height: 8, class: "truth-marker" }));
    legend.append(svg("text", { x: 16, y: 20 }, "render PSNR against the reference (squares, dashed)"));
  }
  root.append(legend);
  return root;
}

/** theta_h in degrees -> the MERL bin (square-root spacing). */
const thetaHBin = (deg) => 90 * Math.sqrt(deg / 90);

/**
 * Draw the coverage answer (GET /runs/{id}/coverage) on `canvas`: theta_h across, theta_d up.
 * While the rig's reach is being computed (`valid` and `unreachable` null), only the plan's bins are drawn.
 */
export function drawCoverage(canvas, coverage) {
  const bin = 4, L = 46, R = 8, T = 8, B = 40;
  const [nh, nd] = coverage.shape;
  const W = L + nh * bin + R, H = T + nd * bin + B;
  const ratio = window.devicePixelRatio || 1;
  canvas.width = W * ratio; canvas.height = H * ratio;
  canvas.style.aspectRatio = `${W} / ${H}`;
  canvas.style.maxWidth = `${W * 1.5}px`;
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  ctx.clearRect(0, 0, W, H);
  const css = getComputedStyle(canvas);
  const colour = (name, fallback) => css.getPropertyValue(name).trim() || fallback;
  const cValid = colour("--cov-valid", "#e8e8e8"), cPlanned = colour("--cov-planned", "#a9c4dd");
  const cMeasuredLo = [120, 150, 190], cMeasuredHi = [10, 40, 90];
  const ink = colour("--ink", "#222");

  const px = (i) => L + i * bin, py = (j) => T + (nd - 1 - j) * bin;
  const hatch = new Path2D();
  let hatched = 0;
  for (let i = 0; i < nh; i++) {
    for (let j = 0; j < nd; j++) {
      const planned = coverage.planned[i][j], measured = coverage.measured[i][j];
      const valid = coverage.valid ? coverage.valid[i][j] : planned;
      if (!valid) continue;
      if (measured > 0) {
        const share = Math.min(1, measured / Math.max(planned, 1));
        const mix = cMeasuredLo.map((lo, k) => Math.round(lo + (cMeasuredHi[k] - lo) * share));
        ctx.fillStyle = `rgb(${mix.join(",")})`;
      } else {
        ctx.fillStyle = planned > 0 ? cPlanned : cValid;
      }
      ctx.fillRect(px(i), py(j), bin, bin);
      if (coverage.unreachable && coverage.unreachable[i][j] * 2 >= valid) {
        hatch.rect(px(i), py(j), bin, bin);
        hatched++;
      }
    }
  }
  if (hatched) {
    ctx.save();
    ctx.clip(hatch);
    ctx.strokeStyle = ink; ctx.lineWidth = 1;
    ctx.beginPath();
    for (let d = -nd * bin; d < nh * bin; d += 5) {
      ctx.moveTo(L + d, T + nd * bin);
      ctx.lineTo(L + d + nd * bin, T);
    }
    ctx.stroke();
    ctx.restore();
  }
  ctx.strokeStyle = ink; ctx.lineWidth = 1;
  ctx.strokeRect(L - 0.5, T - 0.5, nh * bin + 1, nd * bin + 1);
  ctx.fillStyle = ink; ctx.font = "11px system-ui, sans-serif";
  ctx.textAlign = "center"; ctx.textBaseline = "top";
  for (const deg of [0, 5, 20, 45, 90]) {
    const xx = L + thetaHBin(deg) * bin;
    ctx.fillRect(xx, T + nd * bin, 1, 4);
    ctx.fillText(`${deg}°`, xx, T + nd * bin + 6);
  }
  ctx.fillText("θh (half vector from the normal)", L + (nh * bin) / 2, T + nd * bin + 22);
  ctx.textAlign = "right"; ctx.textBaseline = "middle";
  for (const deg of [0, 30, 60, 90]) {
    const yy = T + (nd - deg) * bin;
    ctx.fillRect(L - 4, yy, 4, 1);
    ctx.fillText(`${deg}°`, L - 6, yy);
  }
  ctx.save();
  ctx.translate(12, T + (nd * bin) / 2); ctx.rotate(-Math.PI / 2); ctx.textAlign = "center";
  ctx.fillText("θd", 0, 0);
  ctx.restore();
}
