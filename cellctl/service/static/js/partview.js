// The part picture: top view (x-y) and side view (x-z) of the design points and the measured
// points, the deviation vectors exaggerated by a shown factor, and each feature's tolerance box
// at the same scale. SVG, design frame, mm.

import { h, s } from "./dom.js";

const FACTORS = [20, 50, 100, 200, 500, 1000];
const W = 520;
const PAD = 34;
const STATUS_COLOUR = { ok: "#1e7d32", out: "#b3261e", uncertain: "#8a5a00" };

/** Convex hull (Andrew's monotone chain) of [u, v] points: the outline drawn behind the points. */
function hull(points) {
  const p = [...points].sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  if (p.length < 3) return p;
  const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  const lower = [];
  for (const q of p) {
    while (lower.length >= 2 && cross(lower[lower.length - 2], lower[lower.length - 1], q) <= 0) lower.pop();
    lower.push(q);
  }
  const upper = [];
  for (const q of [...p].reverse()) {
    while (upper.length >= 2 && cross(upper[upper.length - 2], upper[upper.length - 1], q) <= 0) upper.pop();
    upper.push(q);
  }
  return lower.slice(0, -1).concat(upper.slice(0, -1));
}

/** One view. axes: [[feature axis index, screen sign], ...] for the horizontal axis (sign +1:
 *  to the right) and the vertical one (sign +1: up). */
function view(features, axes, factor, title, id, caption) {
  const [[ia, sa], [ib, sb]] = axes;
  const names = ["x", "y", "z"];
  const us = features.map((f) => sa * f.nominal_mm[ia]);
  const vs = features.map((f) => sb * f.nominal_mm[ib]);
  const umin = Math.min(...us), umax = Math.max(...us);
  const vmin = Math.min(...vs), vmax = Math.max(...vs);
  // room around the nominal box for exaggerated deviations of about 0.6 mm
  const margin = Math.min(factor * 0.6, 0.2 * Math.max(umax - umin, 1));
  const uspan = Math.max(umax - umin, 1) + 2 * margin;
  const vspan = Math.max(vmax - vmin, 1) + 2 * margin;
  const scale = (W - 2 * PAD) / uspan;
  const height = Math.max(180, vspan * scale + 2 * PAD);
  const cu = (umin + umax) / 2, cv = (vmin + vmax) / 2;
  const X = (u) => W / 2 + (sa * u - cu) * scale;
  const Y = (v) => height / 2 - (sb * v - cv) * scale; // SVG y points down

  const svg = s("svg", { class: "part", viewBox: `0 0 ${W} ${height.toFixed(0)}`, role: "img",
    "aria-labelledby": `${id}-title`, "data-view": id });
  svg.append(s("title", { id: `${id}-title` }, `${title}: design points (open circles), measured points (filled), deviations x${factor}`));
  const defs = s("defs", {});
  for (const [st, colour] of Object.entries(STATUS_COLOUR)) {
    defs.append(s("marker", { id: `${id}-arrow-${st}`, viewBox: "0 0 10 10", refX: "9", refY: "5",
      markerWidth: "6", markerHeight: "6", orient: "auto-start-reverse" },
    s("path", { d: "M0,0 L10,5 L0,10 z", fill: colour })));
  }
  svg.append(defs);
  const outline = hull(features.map((f) => [X(f.nominal_mm[ia]), Y(f.nominal_mm[ib])]));
  if (outline.length >= 3) {
    svg.append(s("polygon", { points: outline.map((p) => p.map((c) => c.toFixed(1)).join(",")).join(" "),
      fill: "#e9eef4", stroke: "#9fb0c0", "stroke-width": "1.5", "stroke-dasharray": "6 4" }));
  }
  // axes glyph: the design frame's axes as drawn (origin in a corner, arrows inwards)
  const gx = 22, gy = sb > 0 ? height - 22 : 22, hd = sa > 0 ? 1 : -1, vd = sb > 0 ? -1 : 1;
  const ox = hd > 0 ? gx : W - gx;
  svg.append(
    s("line", { x1: ox, y1: gy, x2: ox + 34 * hd, y2: gy, stroke: "#5b6470", "stroke-width": 1.5 }),
    s("line", { x1: ox, y1: gy, x2: ox, y2: gy + 34 * vd, stroke: "#5b6470", "stroke-width": 1.5 }),
    s("text", { x: ox + 40 * hd, y: gy + 5, "font-size": 13, fill: "#5b6470", "text-anchor": hd > 0 ? "start" : "end" },
      `${names[ia]} ${hd > 0 ? "\u2192" : "\u2190"}`),
    s("text", { x: ox, y: gy + 50 * vd + (vd > 0 ? 0 : 6), "font-size": 13, fill: "#5b6470", "text-anchor": "middle" },
      `${names[ib]} ${vd > 0 ? "\u2193" : "\u2191"}`));
  // features that coincide in this view (P3 and P4 seen from the side) share one label
  const RANK = { out: 3, uncertain: 2, ok: 1 };
  const clusters = new Map();
  for (const f of features) {
    const key = `${Math.round(X(f.nominal_mm[ia]) / 12)},${Math.round(Y(f.nominal_mm[ib]) / 12)}`;
    if (!clusters.has(key)) clusters.set(key, []);
    clusters.get(key).push(f);
  }
  const labelOf = new Map();
  for (const group of clusters.values()) {
    const worst = group.reduce((a, b) => ((RANK[b.status] || 0) > (RANK[a.status] || 0) ? b : a));
    labelOf.set(group[0].id, { text: group.map((f) => f.id).join("/"), status: worst.status });
  }
  for (const f of features) {
    const colour = STATUS_COLOUR[f.status] || "#5b6470";
    const x0 = X(f.nominal_mm[ia]), y0 = Y(f.nominal_mm[ib]);
    const du = sa * (f.deviation_mm?.[ia] ?? 0) * factor * scale;
    const dv = sb * (f.deviation_mm?.[ib] ?? 0) * factor * scale;
    const tu = (f.tolerance_mm?.[ia] ?? 0) * factor * scale;
    const tv = (f.tolerance_mm?.[ib] ?? 0) * factor * scale;
    const g = s("g", { "data-feature": f.id, "data-status": f.status });
    if (tu > 0 && tv > 0) {
      g.append(s("rect", { x: (x0 - tu).toFixed(1), y: (y0 - tv).toFixed(1), width: (2 * tu).toFixed(1),
        height: (2 * tv).toFixed(1), fill: "none", stroke: "#7d8a97", "stroke-dasharray": "3 3" }));
    }
    g.append(s("circle", { cx: x0.toFixed(1), cy: y0.toFixed(1), r: 5, fill: "#fff", stroke: "#33414e", "stroke-width": 1.5, class: "design" }));
    if (f.measured_mm) {
      const x1 = x0 + du, y1 = y0 - dv;
      if (Math.hypot(du, dv) > 6) {
        g.append(s("line", { x1: x0.toFixed(1), y1: y0.toFixed(1), x2: x1.toFixed(1), y2: y1.toFixed(1),
          stroke: colour, "stroke-width": 2.5, "marker-end": `url(#${id}-arrow-${f.status in STATUS_COLOUR ? f.status : "ok"})` }));
      }
      g.append(s("circle", { cx: x1.toFixed(1), cy: y1.toFixed(1), r: 4.5, fill: colour, class: "measured" }));
    }
    const dev = f.deviation_mm ? `d${names[ia]} ${f.deviation_mm[ia].toFixed(3)}, d${names[ib]} ${f.deviation_mm[ib].toFixed(3)} mm` : "";
    g.append(s("title", {}, `${f.id} (${f.status}) ${dev}`));
    // label outside the part, away from the centre
    const right = x0 >= W / 2, below = y0 > height / 2;
    const label = labelOf.get(f.id);
    if (label) {
      g.append(s("text", { x: (x0 + (right ? 12 : -12)).toFixed(1), y: (y0 + (below ? 22 : -12)).toFixed(1), "font-size": 16,
        "font-weight": 700, fill: STATUS_COLOUR[label.status] || "#5b6470", "text-anchor": right ? "start" : "end" }, label.text));
    }
    svg.append(g);
  }
  // scale bar: 0.5 mm of deviation at the exaggeration
  const bar = 0.5 * factor * scale;
  if (bar > 4 && bar < W - 2 * PAD) {
    svg.append(
      s("line", { x1: W - 16 - bar, y1: height - 14, x2: W - 16, y2: height - 14, stroke: "#33414e", "stroke-width": 3 }),
      s("text", { x: W - 16, y: height - 22, "font-size": 13, fill: "#33414e", "text-anchor": "end" }, `0.5 mm deviation (x${factor})`));
  }
  return h("figure", {}, svg, h("figcaption", {}, `${title} ${caption}, deviations x${factor}`));
}

/** Both views with a factor selector. */
export function partPicture(features, { factor = 200 } = {}) {
  const usable = features.filter((f) => Array.isArray(f.nominal_mm));
  const views = h("div", { class: "views" });
  const select = h("select", { "aria-label": "Deviation exaggeration factor" },
    FACTORS.map((f) => h("option", { value: String(f), selected: f === factor }, `x${f}`)));
  const draw = () => {
    const k = Number(select.value);
    // top view seen from +z (y to the right, x down), side view seen from -y (x right, z up)
    views.replaceChildren(
      view(usable, [[1, 1], [0, -1]], k, "Top view", "top", "(x-y, seen from above)"),
      view(usable, [[0, 1], [2, 1]], k, "Side view", "side", "(x-z, seen from -y)"));
  };
  select.addEventListener("change", draw);
  draw();
  return h("div", { class: "part-picture" },
    h("div", { class: "legend" },
      h("label", { class: "inline" }, "Exaggeration ", select),
      h("span", {}, h("span", { class: "swatch", style: "border:1.5px solid #33414e;background:#fff" }), "design point"),
      h("span", {}, h("span", { class: "swatch", style: "background:#1e7d32" }), "measured ok"),
      h("span", {}, h("span", { class: "swatch", style: "background:#8a5a00" }), "uncertain"),
      h("span", {}, h("span", { class: "swatch", style: "background:#b3261e" }), "out"),
      h("span", {}, "dashed box: tolerance at the same scale")),
    views);
}
