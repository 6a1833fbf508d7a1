// The job view: live preview, progress, MLT statistics, settings, EXR metadata, tasks.
import { ApiError, download, forget, get, post, serverNow } from "./api.js";
import { progressChart } from "./chart.js";
import { confirmAction } from "./dialogs.js";
import { badge, clock, duration, facts, fill, h, number, percent, progressBar } from "./dom.js";
import { MLT, TERMINAL, elapsedText, etaText, fraction, unitsText, workText } from "./jobinfo.js";
import { Poller } from "./poll.js";
import { Preview } from "./preview.js";

export function mount(root, { id }) {
  const base = `/v1/jobs/${encodeURIComponent(id)}`;
  const title = h("h1", {}, "Job ", h("span", { class: "mono" }, id));
  const actions = h("div", { class: "actions" });
  const error = h("p", { class: "error", role: "alert", id: "job-error" });
  const summary = h("section", { class: "panel summary", id: "job-summary" });
  const preview = new Preview();
  const stats = h("section", { class: "panel", id: "job-stats" });
  const chart = h("section", { class: "panel", id: "job-chart" }, h("h2", {}, "Progress over time"));
  const settings = h("section", { class: "panel", id: "job-settings" });
  const auto = h("section", { class: "panel", id: "job-auto", hidden: true });
  const metadata = h("section", { class: "panel", id: "job-metadata", hidden: true });
  const tasks = h("section", { class: "panel wide", id: "job-tasks" });
  fill(
    root,
    h("div", { class: "toolbar" }, h("a", { href: "#/jobs", class: "back" }, "← Jobs"), title, actions),
    error,
    h("div", { class: "job-grid" }, preview.el, h("div", { class: "side" }, summary, stats, chart)),
    h("div", { class: "job-grid lower" }, settings, h("div", { class: "side" }, auto, metadata)),
    tasks,
  );

  let job = null;
  let fetchedAt = 0;
  let finalFetched = false;
  let taskList = null;
  let hist = null;

  function renderHeader() {
    fill(title, h("span", { class: "scene" }, job.scene), " ", h("span", { class: "mono muted" }, job.id), " ", badge(job.state));
    const btns = [];
    if (!TERMINAL.has(job.state)) {
      btns.push(h("button", { type: "button", class: "danger", id: "cancel-job", onclick: cancel }, "Cancel job"));
    }
    if (job.state === "done") {
      btns.push(h("button", { type: "button", id: "download-exr", onclick: () => save("result.exr", `${job.id}.exr`) }, "Download EXR"));
      btns.push(h("button", { type: "button", id: "download-png", onclick: () => save("result.png", `${job.id}.png`) }, "Download PNG"));
    }
    fill(actions, btns);
  }

  async function save(name, file) {
    try {
      await download(`${base}/${name}`, file);
    } catch (e) {
      error.textContent = e instanceof ApiError ? e.detail : String(e);
    }
  }

  async function cancel() {
    if (!(await confirmAction(`Cancel job ${job.id} (${job.scene})?`, "Cancel job"))) return;
    try {
      await post(`${base}/cancel`);
    } catch (e) {
      error.textContent = e instanceof ApiError ? e.detail : String(e);
    }
    forget("/v1/jobs");
    poller.now();
  }

  function renderSummary() {
    const pairs = [
      ["Progress", progressBar(fraction(job), `${job.progress.tasks_done} / ${job.progress.tasks_total} tasks`)],
      ["Units", unitsText(job)],
      ["Work", workText(job)],
      ["Elapsed", h("span", { class: "elapsed" }, elapsedText(job))],
      ["ETA", h("span", { class: "eta" }, etaText(job, fetchedAt))],
      ["Running tasks", String(job.workers_busy)],
      ["Resolution", `${job.width} × ${job.height}`],
      ["Priority", String(job.priority)],
      ["Submitted", clock(job.created_at)],
      ["Started", clock(job.started_at)],
      ["Finished", clock(job.finished_at)],
    ];
    if (job.merge) {
      const m = job.merge;
      pairs.push(["Merged", h("span", { id: "merge-counts" }, `${m.units_folded} units, ${m.folded_twice} twice, ${m.lost} lost`)]);
    }
    if (job.error) pairs.push(["Error", h("span", { class: "error" }, job.error)]);
    fill(summary, h("h2", {}, "Status"), facts(pairs));
  }

  function renderStats() {
    const st = job.stats;
    const mlt = MLT.has(job.settings.integrator);
    const rate = mlt ? "mutations/s" : "samples/s";
    const pairs = [];
    if (mlt) {
      const b = st.b === null ? "after the bootstrap" : st.b_se ? `${number(st.b, 5)} ± ${number(st.b_se, 2)}` : number(st.b, 5);
      pairs.push(["b (normalization)", h("span", { id: "stat-b" }, b)]);
      pairs.push(["Acceptance", h("span", { id: "stat-acceptance" }, percent(st.acceptance))]);
      if (st.large_step_acceptance !== null) pairs.push(["Large steps accepted", percent(st.large_step_acceptance)]);
    }
    pairs.push([rate, h("span", { id: "stat-rate" }, number(st.work_per_second))]);
    pairs.push([`${rate} per core`, number(st.work_per_cpu_second)]);
    pairs.push(["Rays", number(st.rays)]);
    pairs.push(["Compute", duration(st.cpu_seconds)]);
    pairs.push(["Non-finite rejected", number(st.nonfinite)]);
    const kinds = Object.entries(st.mutations || {});
    const table = kinds.length
      ? h(
          "table",
          { class: "grid compact", id: "mutation-table" },
          h("thead", {}, h("tr", {}, ["Mutation", "Proposed", "Accepted", "Failed", "Acceptance"].map((c) => h("th", {}, c)))),
          h(
            "tbody",
            {},
            kinds.map(([k, m]) => h("tr", {}, h("td", {}, k), h("td", { class: "num" }, number(m.proposed)), h("td", { class: "num" }, number(m.accepted)), h("td", { class: "num" }, number(m.failed)), h("td", { class: "num" }, percent(m.acceptance)))),
          ),
        )
      : null;
    fill(stats, h("h2", {}, mlt ? "Markov chains" : "Throughput"), facts(pairs), table);
  }

  function renderSettings() {
    const rows = [];
    const walk = (obj, prefix) => {
      for (const [k, v] of Object.entries(obj)) {
        if (v && typeof v === "object" && !Array.isArray(v)) walk(v, `${prefix}${k}.`);
        else rows.push([`${prefix}${k}`, v === null ? "default" : typeof v === "string" ? v : JSON.stringify(v)]);
      }
    };
    const { auto: report, ...opts } = job.settings.options || {};
    walk({ ...job.settings, options: opts }, "");
    fill(settings, h("h2", {}, "Settings"), keyValues(rows, "settings-table"));
    renderAuto();
  }

  // integrator auto: what the pilot chose, the candidates' estimated relMSE, what was left out
  function renderAuto() {
    const a = job.auto;
    auto.hidden = !a;
    if (!a) return;
    const ranked = Object.entries(a.candidates || {}).sort((x, y) => x[1].rel_mse - y[1].rel_mse);
    const best = ranked.length ? ranked[0][1].rel_mse : 1;
    const table = h(
      "table",
      { class: "grid compact", id: "auto-table" },
      h("thead", {}, h("tr", {}, ["Candidate", "Estimated relMSE", "× best"].map((c) => h("th", {}, c)))),
      h("tbody", {}, ranked.map(([n, c]) => h("tr", { class: n === a.chosen ? "chosen" : "" }, h("td", {}, n), h("td", { class: "num" }, number(c.rel_mse, 3)), h("td", { class: "num" }, number(c.rel_mse / best, 3))))),
    );
    const left = Object.entries({ ...(a.pruned || {}), ...(a.excluded || {}) }).map(([k, why]) => [k, why]);
    // a sole candidate (the analysis left one) has no estimates: say why instead
    const why = a.sole ? ` (${a.sole})` : "";
    fill(auto, h("h2", {}, "Auto"), h("p", { id: "auto-chosen" }, "Chose ", h("strong", {}, a.chosen), why), ranked.length ? table : null, left.length ? keyValues(left, "auto-pruned") : null);
  }

  function keyValues(rows, tid) {
    return h("table", { class: "grid compact kv", id: tid }, h("tbody", {}, rows.map(([k, v]) => h("tr", {}, h("th", {}, k), h("td", { class: "mono" }, v)))));
  }

  async function loadMetadata() {
    try {
      const r = await get(`${base}/metadata`);
      if (!r.changed) return;
      const a = r.data.attributes;
      const names = Object.keys(a).sort((x, y) => (y.startsWith("mltfarm:") - x.startsWith("mltfarm:")) || x.localeCompare(y));
      const rows = names.map((k) => [k, typeof a[k] === "string" ? a[k] : JSON.stringify(a[k])]);
      rows.unshift(["channels", r.data.channels.join(", ")], ["size", `${r.data.width} × ${r.data.height}`]);
      fill(metadata, h("h2", {}, "EXR metadata"), keyValues(rows, "metadata-table"));
      metadata.hidden = false;
    } catch (e) {
      if (!(e instanceof ApiError && e.status === 401)) error.textContent = e.message;
    }
  }

  function taskDuration(t) {
    if (t.seconds !== null) return duration(t.seconds);
    if (t.state === "running" && t.claimed_at) return `${duration(serverNow() - t.claimed_at)} …`;
    return "–";
  }

  function renderTasks() {
    if (!taskList) return;
    const counts = Object.entries(taskList.by_state).map(([k, v]) => `${v} ${k}`).join(" · ");
    const body = h(
      "tbody",
      {},
      taskList.tasks.map((t) =>
        h(
          "tr",
          { dataset: { id: t.id, state: t.state } },
          h("td", { class: "mono" }, t.id),
          h("td", {}, t.kind),
          h("td", {}, badge(t.state)),
          h("td", { class: "mono worker" }, t.worker || "–"),
          h("td", { class: "num attempts" }, String(t.attempts)),
          h("td", { class: "num" }, String(t.failures)),
          h("td", { class: "num duration" }, taskDuration(t)),
          h("td", { class: "num" }, clock(t.finished_at)),
          h("td", { class: "error-cell", title: t.error || "" }, t.error || ""),
        ),
      ),
    );
    fill(
      tasks,
      h("h2", {}, "Tasks ", h("span", { class: "muted" }, counts)),
      h("table", { class: "grid", id: "tasks-table" }, h("thead", {}, h("tr", {}, ["Task", "Kind", "State", "Worker", "Attempts", "Failures", "Duration", "Finished", "Error"].map((c) => h("th", {}, c)))), body),
    );
  }

  // The merger writes a new preview after it merges results, so a new one can only exist
  // once units_done has moved past the preview we hold (or the job is done: the final image).
  let previewUnits = -1;
  let finalPreview = false;
  const wantPreview = () => (job.state === "done" ? !finalPreview : job.progress.units_done > previewUnits);

  async function loadPreview() {
    if (!wantPreview()) return;
    const units = job.progress.units_done;
    const done = job.state === "done";
    try {
      const r = await get(`${base}/preview.png`, { as: "blob" });
      if (done) finalPreview = true; // 200 or 304: what we hold is the final image
      if (!r.changed) return;
      previewUnits = units;
      const what = job.state === "done" ? "final image" : `${job.progress.units_done} of ${job.progress.units_total} units`;
      await preview.show(r.data, r.etag, `${what}, ${new Date().toLocaleTimeString("en-GB")}`);
    } catch (e) {
      if (!(e instanceof ApiError) || (e.status !== 404 && e.status !== 401)) error.textContent = e.message;
    }
  }

  async function loadDetails() {
    const [t, hh] = await Promise.all([get(`${base}/tasks`), get(`${base}/history`)]);
    if (t.changed) {
      taskList = t.data;
      renderTasks();
    }
    if (hh.changed) hist = hh.data;
    renderChart();
  }

  function renderChart() {
    if (hist) fill(chart, h("h2", {}, "Progress over time"), progressChart(hist, serverNow()));
  }

  const poller = new Poller(async () => {
    try {
      const r = await get(base);
      error.textContent = "";
      if (r.changed) {
        job = r.data;
        fetchedAt = serverNow();
        renderHeader();
        renderSummary();
        renderStats();
        renderSettings();
      }
      const active = !TERMINAL.has(job.state);
      if (active || !finalFetched) {
        // Tasks change only with the job record (claims, results, failures): ask for them
        // when it changed. The preview is written on its own clock: ask every time (304s).
        await Promise.all([r.changed || !finalFetched ? loadDetails() : null, loadPreview()]);
        if (!active) finalFetched = true;
        if (job.state === "done") await loadMetadata();
      }
    } catch (e) {
      if (e instanceof ApiError && e.status === 404) {
        fill(summary, h("p", { class: "error" }, e.detail));
        poller.stop();
      } else if (!(e instanceof ApiError && e.status === 401)) {
        error.textContent = e.message;
      }
    }
  }).start();

  const ticker = setInterval(() => {
    if (!job) return;
    for (const el of summary.querySelectorAll(".elapsed")) el.textContent = elapsedText(job);
    for (const el of summary.querySelectorAll(".eta")) el.textContent = etaText(job, fetchedAt);
    if (!TERMINAL.has(job.state)) {
      renderChart();
      if (taskList) {
        for (const tr of tasks.querySelectorAll("tr[data-state=running]")) {
          const t = taskList.tasks.find((x) => x.id === tr.dataset.id);
          if (t) tr.querySelector(".duration").textContent = taskDuration(t);
        }
      }
    }
  }, 1000);

  return {
    unmount() {
      poller.stop();
      clearInterval(ticker);
    },
  };
}
