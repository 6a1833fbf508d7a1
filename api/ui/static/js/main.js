// The shell: token sign-in, hash routing between the views, the health indicator.
import { ApiError, call, onUnauthorized, token } from "./api.js";
import { fill } from "./dom.js";
import { Poller } from "./poll.js";
import * as jobView from "./job.js";
import * as jobsView from "./jobs.js";
import * as submitView from "./submit.js";
import * as workersView from "./workers.js";

const view = document.getElementById("view");
const tokenDialog = document.getElementById("token-dialog");
const tokenError = document.getElementById("token-error");
const tokenInput = document.getElementById("token-input");
let current = null; // {unmount}

function routeOf(hash) {
  const [path, query = ""] = hash.replace(/^#\/?/, "").split("?");
  const parts = path.split("/").filter(Boolean).map(decodeURIComponent);
  const params = Object.fromEntries(new URLSearchParams(query));
  if (parts[0] === "job" && parts[1]) return { name: "job", mod: jobView, params: { id: parts[1] } };
  if (parts[0] === "workers") return { name: "workers", mod: workersView, params };
  if (parts[0] === "submit") return { name: "submit", mod: submitView, params };
  return { name: "jobs", mod: jobsView, params };
}

function render() {
  if (current) current.unmount();
  current = null;
  if (!token.get()) {
    fill(view);
    askToken("");
    return;
  }
  const r = routeOf(location.hash);
  for (const a of document.querySelectorAll("[data-nav]")) {
    a.classList.toggle("active", a.dataset.nav === (r.name === "job" ? "jobs" : r.name));
  }
  fill(view);
  current = r.mod.mount(view, r.params) || { unmount() {} };
}

function askToken(message) {
  tokenError.textContent = message;
  tokenInput.value = "";
  if (!tokenDialog.open) tokenDialog.showModal();
  tokenInput.focus();
}

onUnauthorized((detail) => {
  if (current) current.unmount();
  current = null;
  fill(view);
  askToken(`The API rejected the token (HTTP 401: ${detail}). Enter the farm's MLTFARM_API_TOKEN.`);
});

tokenDialog.addEventListener("cancel", (e) => e.preventDefault()); // nothing works without it
document.getElementById("token-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const t = tokenInput.value.trim();
  if (!t) return;
  token.set(t);
  try {
    await call("/v1/scenes");
  } catch (err) {
    if (!(err instanceof ApiError) || err.status !== 401) {
      tokenError.textContent = err.message;
      token.clear();
    }
    return; // 401: onUnauthorized has shown the message
  }
  tokenDialog.close();
  render();
});

document.getElementById("signout").addEventListener("click", () => {
  token.clear();
  render();
});

const health = document.getElementById("health");
new Poller(async () => {
  let ok = false;
  let text = "API unreachable";
  try {
    const r = await fetch("/healthz", { cache: "no-store" });
    const b = await r.json();
    ok = b.status === "ok";
    const why = [
      ...Object.entries(b).filter(([, v]) => v === false).map(([k]) => `${k} down`),
      ...(Array.isArray(b.crash_looping) ? b.crash_looping.map((c) => `${c} crash-looping`) : []),
    ];
    text = ok ? "farm ok" : `degraded: ${why.join(", ") || b.status}`;
  } catch {
    /* unreachable */
  }
  health.textContent = text;
  health.className = `health ${ok ? "ok" : "bad"}`;
}, 10_000).start();

window.addEventListener("hashchange", render);
render();
