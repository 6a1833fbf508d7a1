// What the views say about a job: progress fraction, elapsed time, ETA, work done.
import { duration, number } from "./dom.js";
import { serverNow } from "./api.js";

export const TERMINAL = new Set(["done", "failed", "canceled"]);
export const MLT = new Set(["pssmlt", "mmlt", "mlt"]);

/** 0..1; 1 only once the job is done (merging the last unit is not done). */
export function fraction(job) {
  if (job.state === "done") return 1;
  const p = job.progress;
  return p.tasks_total ? Math.min(0.99, p.tasks_done / p.tasks_total) : 0;
}

export function elapsed(job) {
  if (!job.started_at) return null;
  return (job.finished_at ?? serverNow()) - job.started_at;
}

export function elapsedText(job) {
  if (job.started_at) return duration(elapsed(job));
  if (TERMINAL.has(job.state)) return "–";
  return `waiting ${duration(serverNow() - job.created_at)}`;
}

/** The server's ETA counted down since `fetchedAt` (server seconds when it was computed). */
export function etaText(job, fetchedAt) {
  if (job.state === "done") return "done";
  if (TERMINAL.has(job.state)) return "–";
  const eta = job.progress.eta_seconds;
  if (eta === null || eta === undefined) return "–";
  return duration(Math.max(0, eta - (serverNow() - fetchedAt)));
}

export function workText(job) {
  const p = job.progress;
  return `${number(p.work_done)} / ${number(p.work_total)} ${p.work_unit}`;
}

export const unitsText = (job) => `${job.progress.units_done} / ${job.progress.units_total} units`;

export const jobHref = (id) => `#/job/${encodeURIComponent(id)}`;
