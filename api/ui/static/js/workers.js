// The workers view: host, slots, current tasks, heartbeat age, failures; lost workers stand out.
import { ApiError, get, serverNow } from "./api.js";
import { badge, clock, duration, fill, h } from "./dom.js";
import { jobHref } from "./jobinfo.js";
import { Poller } from "./poll.js";

export function mount(root) {
  const error = h("p", { class: "error", role: "alert" });
  const count = h("span", { class: "muted", id: "worker-count" });
  const body = h("tbody");
  const table = h(
    "table",
    { class: "grid", id: "workers-table" },
    h("thead", {}, h("tr", {}, ["Worker", "Host", "State", "Slots", "Current tasks", "Last heartbeat", "Tasks done", "Failures"].map((c) => h("th", {}, c)))),
    body,
  );
  const empty = h("p", { class: "empty", hidden: true }, "No worker has reported in the last day. Start one with ", h("code", {}, "mltfarm worker --redis URL"), ".");
  // Farm components (GET /v1/components, where the API has it: supervised processes of
  // `farm up` and the services' heartbeats). An API without it answers 404: not shown.
  const compBody = h("tbody");
  const components = h(
    "section",
    { class: "components", id: "components", hidden: true },
    h("h2", {}, "Farm components"),
    h("table", { class: "grid", id: "components-table" }, h("thead", {}, h("tr", {}, ["Component", "Host", "State", "PID", "Restarts", "Last exit", "Updated"].map((c) => h("th", {}, c)))), compBody),
  );
  fill(root, h("div", { class: "toolbar" }, h("h1", {}, "Workers"), count), error, table, empty, components);
  let workers = [];
  let haveComponents = true;

  async function loadComponents() {
    if (!haveComponents) return;
    try {
      const r = await get("/v1/components");
      if (!r.changed) return;
      const rows = (r.data || []).map((c) => {
        const name = [c.supervisor || c.instance, c.name].filter(Boolean).join(" / ");
        const exit = c.last_exit === null || c.last_exit === undefined ? "–" : `${c.last_exit}${c.last_exit_at ? ` at ${clock(c.last_exit_at)}` : ""}`;
        const restarts = c.restarts_last_window ? `${c.restarts} (${c.restarts_last_window} recently)` : String(c.restarts ?? 0);
        return h(
          "tr",
          { dataset: { id: name, state: c.state }, class: ["lost", "crash-looping"].includes(c.state) ? "lost" : "" },
          h("td", { class: "mono" }, name),
          h("td", {}, c.host || "–"),
          h("td", {}, badge(c.state)),
          h("td", { class: "num" }, c.pid ?? "–"),
          h("td", { class: "num" }, restarts),
          h("td", { class: "num" }, exit),
          h("td", { class: "num" }, clock(c.updated_at)),
        );
      });
      fill(compBody, rows);
      components.hidden = rows.length === 0;
    } catch (e) {
      if (e instanceof ApiError && e.status === 404) haveComponents = false;
      else throw e;
    }
  }

  function current(w) {
    if (!w.current_tasks.length) return "–";
    return w.current_tasks.map((t) => {
      const m = /^([^/]+)\/([bnu]\d+)(?:#(\d+))?$/.exec(String(t)); // job/tid#attempt
      if (!m) return h("span", { class: "mono" }, t);
      const label = `${m[1]} ${m[2]}${m[3] ? ` (attempt ${m[3]})` : ""}`;
      return h("a", { href: jobHref(m[1]), class: "mono task" }, label);
    });
  }

  function age(w) {
    return w.last_heartbeat ? `${duration(serverNow() - w.last_heartbeat)} ago` : "never";
  }

  function row(w) {
    return h(
      "tr",
      { dataset: { id: w.id, state: w.state }, class: w.state === "lost" ? "lost" : "" },
      h("td", { class: "mono" }, w.id),
      h("td", {}, w.host || "–"),
      h("td", {}, badge(w.state)),
      h("td", { class: "num" }, String(w.procs)),
      h("td", { class: "tasks" }, current(w)),
      h("td", { class: "num heartbeat", title: clock(w.last_heartbeat) }, age(w)),
      h("td", { class: "num" }, String(w.tasks_done)),
      h("td", { class: `num${w.tasks_failed ? " warn" : ""}` }, String(w.tasks_failed)),
    );
  }

  const poller = new Poller(async () => {
    try {
      await loadComponents();
      const r = await get("/v1/workers");
      error.textContent = "";
      if (!r.changed) return;
      workers = r.data;
      fill(body, workers.map(row));
      const lost = workers.filter((w) => w.state === "lost").length;
      const live = workers.filter((w) => !["lost", "stopped"].includes(w.state)).length;
      count.textContent = `${live} live${lost ? `, ${lost} lost` : ""}`;
      table.hidden = workers.length === 0;
      empty.hidden = workers.length > 0;
    } catch (e) {
      if (!(e instanceof ApiError && e.status === 401)) error.textContent = e.message;
    }
  }).start();
  const ticker = setInterval(() => {
    for (const tr of body.children) {
      const w = workers.find((x) => x.id === tr.dataset.id);
      if (w) tr.querySelector(".heartbeat").textContent = age(w);
    }
  }, 1000);
  return {
    unmount() {
      poller.stop();
      clearInterval(ticker);
    },
  };
}
