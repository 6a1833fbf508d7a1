// The submit form: a built-in scene or an uploaded one (Mitsuba XML, native JSON, or a zip
// / tar with its meshes), integrator, resolution, spp or mpp, time budget, seed, priority.
// An API error is shown next to the field it is about, word for word.
import { ApiError, call, get } from "./api.js";
import { fill, h } from "./dom.js";
import { MLT } from "./jobinfo.js";

const INTEGRATORS = ["auto", "pt", "bdpt", "pssmlt", "mmlt", "mlt"];
const FIELDS = ["scene", "upload", "integrator", "width", "height", "spp", "mpp", "time_budget", "seed", "priority", "chains", "bootstrap"];

function field(name, label, input, hint) {
  input.id = `f-${name}`;
  input.name = name;
  return h(
    "div",
    { class: "field", dataset: { field: name } },
    h("label", { for: input.id }, label),
    input,
    hint ? h("small", { class: "muted" }, hint) : null,
    h("p", { class: "field-error", id: `err-${name}`, role: "alert" }),
  );
}

const num = (attrs) => h("input", { type: "number", inputmode: "numeric", ...attrs });

export function mount(root) {
  const source = h(
    "div",
    { class: "segmented", role: "radiogroup", "aria-label": "Scene source" },
    h("label", {}, h("input", { type: "radio", name: "source", value: "builtin", checked: true, id: "src-builtin" }), " Built-in scene"),
    h("label", {}, h("input", { type: "radio", name: "source", value: "upload", id: "src-upload" }), " Upload a scene"),
  );
  const scene = h("select", {});
  const upload = h("input", { type: "file", accept: ".xml,.json,.zip,.tar,.tgz,.gz" });
  const sceneFile = h("input", { type: "text", placeholder: "only for bundles with several scenes", maxlength: 255 });
  const integrator = h("select", {}, INTEGRATORS.map((i) => h("option", { value: i }, i)));
  integrator.value = "auto";
  const inputs = {
    width: num({ min: 1, max: 65536, placeholder: "scene's" }),
    height: num({ min: 1, max: 65536, placeholder: "scene's" }),
    spp: num({ min: 1, value: 16 }),
    mpp: num({ min: 0.01, step: "any", value: 16 }),
    time_budget: num({ min: 1, step: "any", placeholder: "none" }),
    seed: num({ min: 0, value: 0 }),
    priority: num({ min: 0, max: 9, value: 5 }),
    chains: num({ min: 1, placeholder: "default" }),
    bootstrap: num({ min: 1, placeholder: "100000" }),
  };
  const general = h("p", { class: "error", id: "submit-error", role: "alert" });
  const button = h("button", { type: "submit", class: "primary", id: "submit-job" }, "Submit job");
  const builtinBox = h("div", { class: "group" }, field("scene", "Scene", scene));
  const uploadBox = h(
    "div",
    { class: "group", hidden: true },
    field("upload", "Scene file or bundle", upload, "Mitsuba 3 .xml or native .json; a .zip / .tar.gz holds the scene with its meshes"),
    field("scene_file", "Scene file inside the bundle", sceneFile),
  );
  const mltOnly = [field("mpp", "Mutations per pixel", inputs.mpp), field("chains", "Chains", inputs.chains), field("bootstrap", "Bootstrap samples", inputs.bootstrap)];
  const sppOnly = [field("spp", "Samples per pixel", inputs.spp)];
  const form = h(
    "form",
    { class: "submit-form", id: "submit-form", novalidate: true },
    h("fieldset", {}, h("legend", {}, "Scene"), source, builtinBox, uploadBox),
    h(
      "fieldset",
      {},
      h("legend", {}, "Render"),
      h("div", { class: "row" }, field("integrator", "Integrator", integrator), field("width", "Width", inputs.width), field("height", "Height", inputs.height)),
      h("div", { class: "row" }, ...sppOnly, ...mltOnly),
      h("div", { class: "row" }, field("time_budget", "Time budget (s)", inputs.time_budget), field("seed", "Seed", inputs.seed), field("priority", "Priority (9 = most urgent)", inputs.priority)),
    ),
    general,
    h("div", { class: "actions" }, button),
  );
  fill(root, h("div", { class: "toolbar" }, h("h1", {}, "Submit a job")), form);

  function sync() {
    const mlt = MLT.has(integrator.value);
    for (const f of mltOnly) f.hidden = !mlt;
    for (const f of sppOnly) f.hidden = mlt;
    const up = form.querySelector("#src-upload").checked;
    uploadBox.hidden = !up;
    builtinBox.hidden = up;
  }
  integrator.addEventListener("change", sync);
  source.addEventListener("change", sync);
  sync();

  get("/v1/scenes")
    .then(({ data }) => {
      fill(scene, data.scenes.map((n) => h("option", { value: n }, n)));
      if (data.scenes.includes("cornell")) scene.value = "cornell";
    })
    .catch((e) => showError(e, false));

  function settings() {
    const mlt = MLT.has(integrator.value);
    const out = { integrator: integrator.value };
    for (const [k, el] of Object.entries(inputs)) {
      if (el.value === "" || el.closest(".field").hidden) continue;
      out[k] = Number(el.value);
    }
    if (!mlt) delete out.mpp;
    return out;
  }

  function clearErrors() {
    general.textContent = "";
    for (const p of form.querySelectorAll(".field-error")) p.textContent = "";
    for (const f of form.querySelectorAll(".field.invalid")) f.classList.remove("invalid");
  }

  // The API's messages name a field ("width: ...") or say what is wrong in words.
  const WORDS = [
    [/^resolution /, "width"],
    [/mutations per pixel|mutations is over/, "mpp"],
    [/samples per pixel/, "spp"],
    [/ chains is over/, "chains"],
    [/^bootstrap /, "bootstrap"],
    [/^time budget/, "time_budget"],
    [/^priority/, "priority"],
  ];

  function targetOf(detail, uploading, status) {
    const m = /^([a-z_]+)(?:[.:]| )/.exec(detail);
    let target = m && FIELDS.includes(m[1]) ? m[1] : null;
    for (const [rx, name] of WORDS) if (!target && rx.test(detail)) target = name;
    if (uploading && status !== 401 && (target === null || target === "scene")) return "upload";
    return target || (/scene/i.test(detail) ? "scene" : null);
  }

  function showError(e, uploading) {
    const detail = e instanceof ApiError ? e.detail : String(e);
    const target = targetOf(detail, uploading, e instanceof ApiError ? e.status : 0);
    const p = target && form.querySelector(`#err-${target}`);
    if (p && !p.closest(".field").hidden && !p.closest(".group")?.hidden) {
      p.textContent = detail;
      p.closest(".field").classList.add("invalid");
    } else {
      general.textContent = detail;
    }
  }

  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    clearErrors();
    const uploading = form.querySelector("#src-upload").checked;
    let body;
    if (uploading) {
      const file = upload.files[0];
      if (!file) {
        showError("upload: choose a scene file or bundle", true);
        return;
      }
      body = new FormData();
      body.append("job", JSON.stringify(settings()));
      const bundle = /\.(zip|tar|tgz|tar\.gz)$/i.test(file.name);
      body.append(bundle ? "bundle" : "scene", file, file.name);
      if (bundle && sceneFile.value.trim()) body.append("scene_file", sceneFile.value.trim());
    } else {
      body = { ...settings(), scene: scene.value };
    }
    button.disabled = true;
    button.textContent = "Submitting…";
    try {
      const { data } = await call("/v1/jobs", { method: "POST", body });
      location.hash = `#/job/${encodeURIComponent(data.id)}`;
    } catch (e) {
      showError(e, uploading);
    } finally {
      button.disabled = false;
      button.textContent = "Submit job";
    }
  });
  return { unmount() {} };
}
