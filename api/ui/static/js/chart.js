// A small SVG step chart of a job's progress over time (from GET /v1/jobs/{id}/history).
import { duration, s } from "./dom.js";

const W = 480;
const H = 150;
const PAD = { l: 40, r: 12, t: 10, b: 24 };

export function progressChart(history, now) {
  const pts = history.points;
  const t0 = history.started_at ?? (pts.length ? pts[0].t : now);
  const last = pts.length ? pts[pts.length - 1] : null;
  const tEnd = Math.max(last && last.fraction >= 1 ? last.t : now, t0 + 1);
  const x = (t) => PAD.l + ((t - t0) / (tEnd - t0)) * (W - PAD.l - PAD.r);
  const y = (f) => H - PAD.b - f * (H - PAD.t - PAD.b);
  const svg = s("svg", { viewBox: `0 0 ${W} ${H}`, class: "chart", role: "img", "aria-label": "progress over time", id: "progress-chart" });
  for (const f of [0, 0.5, 1]) {
    svg.append(s("line", { x1: PAD.l, x2: W - PAD.r, y1: y(f), y2: y(f), class: "grid" }));
    svg.append(s("text", { x: PAD.l - 6, y: y(f) + 4, class: "axis", "text-anchor": "end" }, `${f * 100}%`));
  }
  svg.append(s("text", { x: PAD.l, y: H - 6, class: "axis" }, "0 s"));
  svg.append(s("text", { x: W - PAD.r, y: H - 6, class: "axis", "text-anchor": "end" }, duration(tEnd - t0)));
  if (!pts.length) return svg;
  let d = `M ${x(pts[0].t).toFixed(1)} ${y(pts[0].fraction).toFixed(1)}`;
  let prev = pts[0];
  for (const p of pts.slice(1)) {
    d += ` H ${x(p.t).toFixed(1)} V ${y(p.fraction).toFixed(1)}`;
    prev = p;
  }
  if (prev.fraction < 1) d += ` H ${x(Math.min(now, tEnd)).toFixed(1)}`;
  svg.append(s("path", { d, class: "line" }));
  svg.dataset.points = String(pts.length);
  return svg;
}
