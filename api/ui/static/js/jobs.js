// The jobs view: every job newest first, filter by state, cancel from the row.
import { ApiError, forget, get, post, serverNow } from "./api.js";
import { confirmAction } from "./dialogs.js";
import { badge, clock, fill, h, progressBar } from "./dom.js";
import { TERMINAL, elapsedText, etaText, fraction, jobHref, unitsText, workText } from "./jobinfo.js";
import { Poller } from "./poll.js";

const STATES = ["queued", "piloting", "bootstrapping", "rendering", "merging", "done", "failed", "canceled"];

export function mount(root, params) {
  const state = STATES.includes(params.state) ? params.state : "";
  const filter = h(
    "select",
    { id: "state-filter", "aria-label": "Filter by state" },
    h("option", { value: "" }, "all states"),
    STATES.map((s) => h("option", { value: s }, s)),
  );
  filter.value = state;
  filter.addEventListener("change", () => {
    location.hash = filter.value ? `#/jobs?state=${filter.value}` : "#/jobs";
  });
  const count = h("span", { class: "muted", id: "job-count" });
  const error = h("p", { class: "error", role: "alert" });
  const body = h("tbody");
  const table = h(
    "table",
    { class: "grid jobs", id: "jobs-table" },
    h(
      "thead",
      {},
      h("tr", {}, ["Job", "Scene", "Integrator", "State", "Progress", "Units", "Work", "Elapsed", "ETA", "Submitted", ""].map((c) => h("th", {}, c))),
    ),
    body,
  );
  const empty = h("p", { class: "empty", hidden: true }, "No jobs yet. ", h("a", { href: "#/submit" }, "Submit one."));
  fill(
    root,
    h("div", { class: "toolbar" }, h("h1", {}, "Jobs"), filter, count, h("a", { class: "button primary", href: "#/submit" }, "New job")),
    error,
    table,
    empty,
  );

  let jobs = [];
  let fetchedAt = serverNow();
  const path = `/v1/jobs?limit=200${state ? `&state=${state}` : ""}`;

  function timeCells() {
    for (const tr of body.children) {
      const j = jobs.find((x) => x.id === tr.dataset.id);
      if (!j) continue;
      tr.querySelector(".elapsed").textContent = elapsedText(j);
      tr.querySelector(".eta").textContent = etaText(j, fetchedAt);
    }
  }

  async function cancel(job) {
    const ok = await confirmAction(`Cancel job ${job.id} (${job.scene})? Running units are stopped and the job cannot be resumed.`, "Cancel job");
    if (!ok) return;
    try {
      await post(`/v1/jobs/${encodeURIComponent(job.id)}/cancel`);
      error.textContent = "";
    } catch (e) {
      error.textContent = e instanceof ApiError ? e.detail : String(e);
    }
    forget("/v1/jobs");
    poller.now();
  }

  function row(j) {
    const actions = TERMINAL.has(j.state)
      ? h("td", {})
      : h("td", {}, h("button", { type: "button", class: "small danger cancel", onclick: () => cancel(j) }, "Cancel"));
    return h(
      "tr",
      { dataset: { id: j.id, state: j.state } },
      h("td", { class: "mono" }, h("a", { href: jobHref(j.id) }, j.id)),
      h("td", { class: "scene" }, j.scene),
      h("td", {}, j.settings.integrator || "–"),
      h("td", {}, badge(j.state)),
      h("td", { class: "progress" }, progressBar(fraction(j), `${j.progress.tasks_done} / ${j.progress.tasks_total} tasks`)),
      h("td", { class: "num" }, unitsText(j)),
      h("td", { class: "num" }, workText(j)),
      h("td", { class: "num elapsed" }, elapsedText(j)),
      h("td", { class: "num eta" }, etaText(j, fetchedAt)),
      h("td", { class: "num" }, clock(j.created_at)),
      actions,
    );
  }

  const poller = new Poller(async () => {
    try {
      const r = await get(path);
      error.textContent = "";
      if (!r.changed) return;
      jobs = r.data.jobs;
      fetchedAt = serverNow();
      fill(body, jobs.map(row));
      count.textContent = `${jobs.length} job${jobs.length === 1 ? "" : "s"}`;
      empty.hidden = jobs.length > 0;
      table.hidden = jobs.length === 0;
    } catch (e) {
      if (!(e instanceof ApiError && e.status === 401)) error.textContent = e.message;
    }
  }).start();
  const ticker = setInterval(timeCells, 1000);
  return {
    unmount() {
      poller.stop();
      clearInterval(ticker);
    },
  };
}
