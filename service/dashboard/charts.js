/* SVG charts for the dashboard, each one readable on its own: labelled axes, ticks with values, a
   legend, values on bars and their 95% intervals as whiskers. Loss curves share one chart, one
   line per task, on a logarithmic axis when the losses span a decade or more.
   No dependencies but Format (format.js); each function replaces the contents of `el` with one <svg>. */
"use strict";

const Charts = (() => {
  const NS = "http://www.w3.org/2000/svg";
  const PALETTE = ["#2563eb", "#ea580c", "#16a34a", "#9333ea", "#dc2626", "#0891b2", "#ca8a04", "#4b5563"];
  const LOG_RATIO = 10; // a loss axis turns logarithmic when max / min reaches this

  function svg(tag, attrs = {}, text) {
    const node = document.createElementNS(NS, tag);
    for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) node.setAttribute(k, v);
    if (text !== undefined) node.textContent = text;
    return node;
  }

  const clean = x => Number(x.toPrecision(12)); // 0.30000000000000004 -> 0.3

  function niceStep(span, count) {
    const raw = span / Math.max(1, count), p = Math.pow(10, Math.floor(Math.log10(raw)));
    return [1, 2, 2.5, 5, 10].map(m => m * p).find(s => s >= raw);
  }

  /* Round ticks covering [lo, hi]: the first at or below lo, the last at or above hi. */
  function linearTicks(lo, hi, count = 5) {
    if (!(hi - lo > 0)) hi = lo + (Math.abs(lo) || 1);
    const step = niceStep(hi - lo, count);
    const first = Math.floor(lo / step + 1e-9), last = Math.ceil(hi / step - 1e-9);
    const out = [];
    for (let k = first; k <= last; k++) out.push(clean(k * step));
    return out;
  }

  /* Decades covering [lo, hi], with 2 and 5 between them when there are two decades or fewer. */
  function logTicks(lo, hi) {
    const first = Math.floor(Math.log10(lo));
    let last = Math.ceil(Math.log10(hi));
    if (last === first) last += 1;
    const steps = last - first <= 2 ? [1, 2, 5] : [1];
    const out = [];
    for (let e = first; e < last; e++) for (const m of steps) out.push(clean(m * Math.pow(10, e)));
    out.push(clean(Math.pow(10, last)));
    return out;
  }

  /* A value axis onto pixels [p0, p1] (p0 at the first tick), linear or logarithmic. */
  function axis(values, p0, p1, opts = {}) {
    const vs = values.filter(Number.isFinite);
    const all = vs.length ? vs : [0, 1];
    const log = opts.log ?? (vs.length > 0 && vs.every(v => v > 0) && Math.max(...vs) / Math.min(...vs) >= LOG_RATIO);
    const lo = Math.min(...all), hi = Math.max(...all);
    const ticks = opts.ticks || (log ? logTicks(lo, hi) : linearTicks(opts.zero === false ? lo : Math.min(0, lo), hi));
    const t = v => (log ? Math.log10(v) : v);
    const a = t(ticks[0]), b = t(ticks[ticks.length - 1]);
    const scale = v => p0 + ((p1 - p0) * (t(v) - a)) / (b - a);
    return Object.assign(scale, { log, ticks });
  }

  function frame(el, width, height, label, attrs = {}) {
    el.replaceChildren();
    const root = svg("svg", { viewBox: `0 0 ${width} ${height}`, width: "100%", role: "img", "aria-label": label,
                              preserveAspectRatio: "xMidYMid meet", class: "chart-svg", ...attrs });
    root.appendChild(svg("title", {}, label));
    el.appendChild(root);
    return root;
  }

  function yAxis(root, ax, left, right, label, fmt = Format.tick) {
    for (const v of ax.ticks) {
      const y = ax(v);
      root.appendChild(svg("line", { x1: left, x2: right, y1: y, y2: y, class: "grid" }));
      root.appendChild(svg("text", { x: left - 5, y: y + 3.5, class: "tick y-tick", "text-anchor": "end", "data-value": v }, fmt(v)));
    }
    const mid = (ax(ax.ticks[0]) + ax(ax.ticks[ax.ticks.length - 1])) / 2;
    root.appendChild(svg("text", { x: 12, y: mid, class: "axis-label y-label", "text-anchor": "middle",
                                   transform: `rotate(-90 12 ${mid})` }, label));
  }

  function xLabel(root, x, y, label) {
    root.appendChild(svg("text", { x, y, class: "axis-label x-label", "text-anchor": "middle" }, label));
  }

  function legend(root, names, x, y, { line = false, colour: colourOf = i => PALETTE[i % PALETTE.length] } = {}) {
    let cx = x;
    names.forEach((name, i) => {
      const colour = colourOf(i);
      const g = svg("g", { class: "legend-entry", "data-name": name });
      g.appendChild(line ? svg("line", { x1: cx, x2: cx + 16, y1: y - 4, y2: y - 4, stroke: colour, "stroke-width": 3 })
                         : svg("rect", { x: cx, y: y - 9, width: 10, height: 10, rx: 2, fill: colour }));
      g.appendChild(svg("text", { x: cx + (line ? 20 : 14), y, class: "legend" }, name));
      root.appendChild(g);
      cx += (line ? 28 : 22) + name.length * 7;
    });
  }

  /* groups: [{label, values: {series: number}, intervals: {series: [low, high]}}]; series: names in
     order. Each bar carries its value above it (opts.valueText) and, where it has one, its interval. */
  function groupedBars(el, groups, series, opts = {}) {
    const W = opts.width || 560, H = opts.height || 260, L = 52, R = 8, T = 30, B = 42;
    const root = frame(el, W, H, opts.title || opts.ylabel || "bar chart");
    const values = groups.flatMap(g => series.map(s => g.values[s]).concat(series.map(s => ((g.intervals || {})[s] || [])[1])));
    const ys = axis(opts.max ? [0, opts.max] : [0, ...values.filter(Number.isFinite)], H - B, T, { log: false });
    const tickText = opts.percent ? v => `${Math.round(v * 100)}%` : Format.tick;
    const valueText = opts.valueText || (opts.percent ? v => `${Math.round(v * 100)}` : v => Format.sig(v));
    yAxis(root, ys, L, W - R, opts.ylabel || "", tickText);
    const gw = (W - L - R) / Math.max(1, groups.length);
    const bw = Math.min(26, (gw * 0.84) / Math.max(1, series.length));
    groups.forEach((g, gi) => {
      const gx = L + gi * gw + (gw - bw * series.length) / 2;
      series.forEach((s, si) => {
        const v = g.values[s];
        if (!Number.isFinite(v)) return;
        const x = gx + si * bw, top = ys(v), cx = x + bw / 2;
        const iv = (g.intervals || {})[s];
        const hasIv = Array.isArray(iv) && iv.every(Number.isFinite);
        const tip = `${s} ${g.label}: ${opts.percent ? Format.pct(v) : Format.sig(v)}` +
          (hasIv ? ` (95% interval ${opts.percent ? Format.pct(iv[0]) : Format.sig(iv[0])} to ${opts.percent ? Format.pct(iv[1]) : Format.sig(iv[1])})` : "");
        const bar = svg("rect", { x: x + 1, y: top, width: Math.max(1, bw - 2), height: Math.max(0, ys(0) - top),
                                  fill: PALETTE[si % PALETTE.length], class: "bar", "data-series": s, "data-group": g.label, "data-value": v });
        bar.appendChild(svg("title", {}, tip));
        root.appendChild(bar);
        let labelY = top;
        if (hasIv) {
          const lo = ys(iv[0]), hi = ys(iv[1]);
          root.appendChild(svg("path", { class: "errorbar", "data-series": s, "data-group": g.label, "data-low": iv[0], "data-high": iv[1],
                                         d: `M${cx - 3},${lo}H${cx + 3}M${cx},${lo}V${hi}M${cx - 3},${hi}H${cx + 3}` }));
          labelY = Math.min(top, hi);
        }
        root.appendChild(svg("text", { x: cx, y: labelY - 3, class: "value", "text-anchor": "middle", "data-series": s, "data-group": g.label },
                             valueText(v)));
      });
      root.appendChild(svg("text", { x: L + gi * gw + gw / 2, y: H - B + 14, class: "tick x-tick", "text-anchor": "middle" }, g.label));
    });
    root.appendChild(svg("line", { x1: L, x2: W - R, y1: ys(0), y2: ys(0), class: "baseline" }));
    if (opts.xlabel) xLabel(root, (L + W - R) / 2, H - 6, opts.xlabel);
    legend(root, series, L, 14);
    return root;
  }

  /* bars: [{label, parts: {series: number}}] stacked in series order, each with its total above it. */
  function stackedBars(el, bars, series, opts = {}) {
    const W = opts.width || 560, H = opts.height || 250, L = 52, R = 8, T = 30, B = 42;
    const root = frame(el, W, H, opts.title || opts.ylabel || "bar chart");
    const totals = bars.map(b => series.reduce((a, s) => a + (b.parts[s] || 0), 0));
    const ys = axis([0, ...totals], H - B, T, { log: false });
    yAxis(root, ys, L, W - R, opts.ylabel || "");
    const bw = (W - L - R) / Math.max(1, bars.length);
    const every = Math.ceil(bars.length / 8);
    const w = Math.min(bw * 0.8, 56);
    bars.forEach((b, i) => {
      let acc = 0;
      const x = L + i * bw + (bw - w) / 2;
      series.forEach((s, si) => {
        const v = b.parts[s] || 0;
        if (!v) return;
        const y1 = ys(acc), y0 = ys(acc + v);
        acc += v;
        const r = svg("rect", { x, y: y0, width: w, height: y1 - y0, fill: PALETTE[si % PALETTE.length],
                                class: "bar", "data-series": s, "data-group": b.label, "data-value": v });
        r.appendChild(svg("title", {}, `${b.label} ${s}: ${v}`));
        root.appendChild(r);
      });
      if (bw >= 18) root.appendChild(svg("text", { x: x + w / 2, y: ys(totals[i]) - 3, class: "value", "text-anchor": "middle",
                                                    "data-group": b.label }, String(totals[i])));
      if (i % every === 0)
        root.appendChild(svg("text", { x: L + i * bw + bw / 2, y: H - B + 14, class: "tick x-tick", "text-anchor": "middle" }, b.label));
    });
    root.appendChild(svg("line", { x1: L, x2: W - R, y1: ys(0), y2: ys(0), class: "baseline" }));
    if (opts.xlabel) xLabel(root, (L + W - R) / 2, H - 6, opts.xlabel);
    legend(root, series, L, 14);
    return root;
  }

  /* series: {name: [[x, y], ...] in x order}, x in [0, 1] (training progress). One line per name,
     a legend, the y axis logarithmic when the values span a decade (opts.log forces either way). */
  function lossChart(el, series, opts = {}) {
    const W = opts.width || 640, H = opts.height || 290, L = 58, R = 20, T = 32, B = 42;
    const names = Object.keys(series);
    const all = names.flatMap(n => series[n].map(p => p[1])).filter(Number.isFinite);
    const ys = axis(all, H - B, T, { log: opts.log });
    const root = frame(el, W, H, opts.title || "loss per task", { "data-scale": ys.log ? "log" : "linear" });
    const xs = axis([0, 1], L, W - R, { log: false, ticks: [0, 0.25, 0.5, 0.75, 1] });
    yAxis(root, ys, L, W - R, ys.log ? `${opts.ylabel || "loss"} (log scale)` : opts.ylabel || "loss");
    for (const v of xs.ticks)
      root.appendChild(svg("text", { x: xs(v), y: H - B + 14, class: "tick x-tick", "text-anchor": "middle", "data-value": v }, `${Math.round(v * 100)}%`));
    xLabel(root, (L + W - R) / 2, H - 6, opts.xlabel || "training progress");
    root.appendChild(svg("rect", { x: L, y: T, width: W - L - R, height: H - T - B, class: "plot-frame" }));
    for (const m of opts.marks || []) { // e.g. the start of stage 2
      const x = xs(m.x);
      root.appendChild(svg("line", { x1: x, x2: x, y1: T, y2: H - B, class: "mark" }));
      root.appendChild(svg("text", { x: x + 3, y: T + 11, class: "tick mark-label" }, m.label));
    }
    const colourOf = i => (opts.colours || {})[names[i]] || PALETTE[i % PALETTE.length];
    names.forEach((name, i) => {
      const colour = colourOf(i);
      const pts = series[name].filter(p => Number.isFinite(p[1]) && (!ys.log || p[1] > 0));
      const line = svg("polyline", { points: pts.map(p => `${xs(p[0]).toFixed(1)},${ys(p[1]).toFixed(1)}`).join(" "), fill: "none",
                                     stroke: colour, "stroke-width": 1.8, class: "line", "data-task": name, "data-points": pts.length });
      const last = pts[pts.length - 1];
      line.appendChild(svg("title", {}, last ? `${name}: latest loss ${Format.sig(last[1])}` : name));
      root.appendChild(line);
      if (last) root.appendChild(svg("circle", { cx: xs(last[0]), cy: ys(last[1]), r: 2.5, fill: colour }));
    });
    legend(root, names, L, 16, { line: true, colour: colourOf });
    return root;
  }

  return { groupedBars, stackedBars, lossChart, linearTicks, logTicks, PALETTE };
})();
