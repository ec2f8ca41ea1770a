/* Tiny SVG charts for the dashboard: grouped bars, stacked bars and line charts.
   No dependencies; each function replaces the contents of `el` with one <svg>. */
"use strict";

const Charts = (() => {
  const NS = "http://www.w3.org/2000/svg";
  const PALETTE = ["#2563eb", "#ea580c", "#16a34a", "#9333ea", "#dc2626", "#0891b2", "#ca8a04", "#4b5563"];

  function svg(tag, attrs = {}, text) {
    const node = document.createElementNS(NS, tag);
    for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
    if (text !== undefined) node.textContent = text;
    return node;
  }

  function niceMax(v) {
    if (!(v > 0)) return 1;
    const p = Math.pow(10, Math.floor(Math.log10(v)));
    for (const m of [1, 2, 2.5, 5, 10]) if (m * p >= v) return m * p;
    return 10 * p;
  }

  function fmt(v) {
    if (v === 0) return "0";
    const a = Math.abs(v);
    if (a >= 1000) return v.toFixed(0);
    if (a >= 10) return v.toFixed(1).replace(/\.0$/, "");
    if (a >= 0.01) return v.toFixed(2).replace(/0$/, "").replace(/\.$/, "");
    return v.toExponential(1);
  }

  function frame(el, width, height) {
    el.replaceChildren();
    const root = svg("svg", { viewBox: `0 0 ${width} ${height}`, width: "100%", role: "img",
                              preserveAspectRatio: "xMidYMid meet", class: "chart-svg" });
    el.appendChild(root);
    return root;
  }

  function legend(root, names, x, y, colours) {
    let cx = x;
    names.forEach((name, i) => {
      root.appendChild(svg("rect", { x: cx, y: y - 9, width: 10, height: 10, rx: 2, fill: colours[i % colours.length] }));
      const t = svg("text", { x: cx + 14, y, class: "legend" }, name);
      root.appendChild(t);
      cx += 22 + name.length * 6.5;
    });
  }

  function yAxis(root, x0, x1, y0, y1, max, ticks = 4, isPct = false) {
    for (let i = 0; i <= ticks; i++) {
      const v = (max * i) / ticks;
      const y = y1 - ((y1 - y0) * i) / ticks;
      root.appendChild(svg("line", { x1: x0, x2: x1, y1: y, y2: y, class: "grid" }));
      root.appendChild(svg("text", { x: x0 - 4, y: y + 3, class: "tick", "text-anchor": "end" },
                           isPct ? `${Math.round(v * 100)}%` : fmt(v)));
    }
  }

  /* groups: [{label, values: {series: number}}]; series: names in order. */
  function groupedBars(el, groups, series, opts = {}) {
    const W = opts.width || 520, H = opts.height || 230, L = 42, R = 8, T = 26, B = 26;
    const root = frame(el, W, H);
    const max = opts.max || niceMax(Math.max(0, ...groups.flatMap(g => series.map(s => g.values[s] || 0))));
    yAxis(root, L, W - R, T, H - B, max, 4, !!opts.percent);
    const gw = (W - L - R) / Math.max(1, groups.length);
    const bw = Math.min(22, (gw * 0.8) / Math.max(1, series.length));
    groups.forEach((g, gi) => {
      const gx = L + gi * gw + (gw - bw * series.length) / 2;
      series.forEach((s, si) => {
        const v = g.values[s];
        if (v === undefined || v === null) return;
        const h = ((H - T - B) * v) / max;
        const bar = svg("rect", { x: gx + si * bw, y: H - B - h, width: bw - 2, height: Math.max(0, h),
                                  fill: PALETTE[si % PALETTE.length], class: "bar", "data-series": s, "data-group": g.label });
        bar.appendChild(svg("title", {}, `${s} ${g.label}: ${opts.percent ? (v * 100).toFixed(1) + "%" : fmt(v)}`));
        root.appendChild(bar);
      });
      root.appendChild(svg("text", { x: L + gi * gw + gw / 2, y: H - B + 15, class: "tick", "text-anchor": "middle" }, g.label));
    });
    legend(root, series, L, 14, PALETTE);
    return root;
  }

  /* bars: [{label, parts: {series: number}}] stacked in series order. */
  function stackedBars(el, bars, series, opts = {}) {
    const W = opts.width || 520, H = opts.height || 220, L = 38, R = 8, T = 26, B = 30;
    const root = frame(el, W, H);
    const totals = bars.map(b => series.reduce((a, s) => a + (b.parts[s] || 0), 0));
    const max = niceMax(Math.max(0, ...totals));
    yAxis(root, L, W - R, T, H - B, max);
    const bw = (W - L - R) / Math.max(1, bars.length);
    const every = Math.ceil(bars.length / 10);
    bars.forEach((b, i) => {
      let y = H - B;
      series.forEach((s, si) => {
        const v = b.parts[s] || 0;
        if (!v) return;
        const h = ((H - T - B) * v) / max;
        y -= h;
        const w = Math.min(bw * 0.8, 56);
        const r = svg("rect", { x: L + i * bw + (bw - w) / 2, y, width: w, height: h, fill: PALETTE[si % PALETTE.length],
                                class: "bar", "data-series": s, "data-group": b.label });
        r.appendChild(svg("title", {}, `${b.label} ${s}: ${v}`));
        root.appendChild(r);
      });
      if (i % every === 0)
        root.appendChild(svg("text", { x: L + i * bw + bw / 2, y: H - B + 14, class: "tick", "text-anchor": "middle" }, b.label));
    });
    legend(root, series, L, 14, PALETTE);
    return root;
  }

  /* points: [[x, y], ...] in x order. One series, a title, x in [xmin, xmax]. */
  function lineChart(el, points, opts = {}) {
    const W = opts.width || 300, H = opts.height || 150, L = 44, R = 8, T = 22, B = 22;
    const root = frame(el, W, H);
    const ys = points.map(p => p[1]).filter(Number.isFinite);
    let lo = Math.min(...ys), hi = Math.max(...ys);
    if (!ys.length) { lo = 0; hi = 1; }
    if (hi - lo < 1e-9) { hi += Math.abs(hi) * 0.1 + 1e-3; lo -= Math.abs(lo) * 0.1 + 1e-3; }
    const pad = (hi - lo) * 0.08, nonNegative = lo >= 0;
    lo -= pad; hi += pad;
    if (nonNegative) lo = Math.max(0, lo); // losses: the axis never shows negative values
    const xmin = opts.xmin ?? Math.min(...points.map(p => p[0])), xmax = opts.xmax ?? Math.max(...points.map(p => p[0]));
    const sx = x => L + ((W - L - R) * (x - xmin)) / Math.max(1e-9, xmax - xmin);
    const sy = y => H - B - ((H - T - B) * (y - lo)) / (hi - lo);
    for (let i = 0; i <= 3; i++) {
      const v = lo + ((hi - lo) * i) / 3, y = sy(v);
      root.appendChild(svg("line", { x1: L, x2: W - R, y1: y, y2: y, class: "grid" }));
      root.appendChild(svg("text", { x: L - 4, y: y + 3, class: "tick", "text-anchor": "end" }, fmt(v)));
    }
    if (opts.xlabel) root.appendChild(svg("text", { x: W - R, y: H - 6, class: "tick", "text-anchor": "end" }, opts.xlabel));
    if (opts.title) root.appendChild(svg("text", { x: L, y: 14, class: "chart-title" }, opts.title));
    for (const m of opts.marks || []) {  // e.g. the start of stage 2
      const x = sx(m.x);
      root.appendChild(svg("line", { x1: x, x2: x, y1: T, y2: H - B, class: "mark" }));
      root.appendChild(svg("text", { x: x + 3, y: T + 9, class: "tick" }, m.label));
    }
    const colour = opts.colour || PALETTE[0];
    const d = points.filter(p => Number.isFinite(p[1])).map(p => `${sx(p[0]).toFixed(1)},${sy(p[1]).toFixed(1)}`).join(" ");
    root.appendChild(svg("polyline", { points: d, fill: "none", stroke: colour, "stroke-width": 1.8, class: "line" }));
    const last = points[points.length - 1];
    if (last && Number.isFinite(last[1])) {
      root.appendChild(svg("circle", { cx: sx(last[0]), cy: sy(last[1]), r: 3, fill: colour }));
      root.appendChild(svg("text", { x: W - R, y: 14, class: "tick", "text-anchor": "end" }, `latest ${fmt(last[1])}`));
    }
    return root;
  }

  return { groupedBars, stackedBars, lineChart, PALETTE, fmt };
})();
