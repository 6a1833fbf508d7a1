// The live preview: the merger's sRGB PNG, re-encoded in the browser with an exposure
// (EV stops) and a display transfer (sRGB, or a power-law gamma). At EV 0 with sRGB the
// canvas holds exactly the PNG's pixels. The PNG is 8-bit: what it clipped stays clipped.
import { h } from "./dom.js";

function srgbToLinear(c) {
  return c <= 0.04045 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4;
}

function linearToSrgb(x) {
  return x <= 0.0031308 ? 12.92 * x : 1.055 * x ** (1 / 2.4) - 0.055;
}

/** 256-entry table: PNG byte -> displayed byte. */
export function lut(ev, transfer, gamma) {
  const out = new Uint8ClampedArray(256);
  const gain = 2 ** ev;
  for (let v = 0; v < 256; v++) {
    const x = Math.max(0, srgbToLinear(v / 255) * gain);
    const enc = transfer === "srgb" ? linearToSrgb(Math.min(x, 1)) : Math.min(x, 1) ** (1 / gamma);
    out[v] = Math.round(enc * 255);
  }
  return out;
}

export class Preview {
  constructor() {
    this.canvas = h("canvas", { id: "preview", class: "preview", width: 1, height: 1, dataset: { version: "0" } });
    this.placeholder = h("p", { class: "muted", id: "preview-note" }, "No preview yet: the first one comes with the first finished unit.");
    this.src = null;
    this.ev = h("input", { type: "range", id: "exposure", min: -6, max: 6, step: 0.1, value: 0, "aria-label": "Exposure (EV)" });
    this.evText = h("output", { for: "exposure", class: "mono" }, "+0.0 EV");
    this.transfer = h("select", { id: "transfer", "aria-label": "Display transfer" }, h("option", { value: "srgb" }, "sRGB"), h("option", { value: "gamma" }, "gamma"));
    this.gamma = h("input", { type: "range", id: "gamma", min: 1, max: 3, step: 0.05, value: 2.2, disabled: true, "aria-label": "Gamma" });
    this.gammaText = h("output", { for: "gamma", class: "mono" }, "2.20");
    const reset = h("button", { type: "button", class: "small", onclick: () => this.reset() }, "Reset");
    for (const el of [this.ev, this.gamma, this.transfer]) el.addEventListener("input", () => this.apply());
    this.el = h(
      "section",
      { class: "panel preview-panel" },
      h("h2", {}, "Preview"),
      h("div", { class: "preview-frame" }, this.canvas, this.placeholder),
      h(
        "div",
        { class: "controls" },
        h("label", {}, "Exposure ", this.ev, this.evText),
        h("label", {}, "Display ", this.transfer),
        h("label", {}, "Gamma ", this.gamma, this.gammaText),
        reset,
      ),
      h("p", { class: "caption muted", id: "preview-caption" }),
    );
    this.canvas.hidden = true;
  }

  reset() {
    this.ev.value = 0;
    this.transfer.value = "srgb";
    this.gamma.value = 2.2;
    this.apply();
  }

  /** Show a new PNG (a Blob); `etag` identifies it. */
  async show(blob, etag, caption) {
    const bmp = await createImageBitmap(blob);
    const off = document.createElement("canvas");
    off.width = bmp.width;
    off.height = bmp.height;
    const ctx = off.getContext("2d", { willReadFrequently: true });
    ctx.drawImage(bmp, 0, 0);
    bmp.close();
    this.src = ctx.getImageData(0, 0, off.width, off.height);
    this.canvas.width = off.width;
    this.canvas.height = off.height;
    this.canvas.classList.toggle("pixelated", off.width < 480);
    this.canvas.hidden = false;
    this.placeholder.hidden = true;
    this.apply();
    this.canvas.dataset.etag = etag || "";
    this.canvas.dataset.version = String(Number(this.canvas.dataset.version) + 1);
    this.el.querySelector("#preview-caption").textContent = caption;
  }

  apply() {
    const ev = Number(this.ev.value);
    const gamma = Number(this.gamma.value);
    const transfer = this.transfer.value;
    this.gamma.disabled = transfer !== "gamma";
    this.evText.textContent = `${ev >= 0 ? "+" : ""}${ev.toFixed(1)} EV`;
    this.gammaText.textContent = gamma.toFixed(2);
    if (!this.src) return;
    const table = lut(ev, transfer, gamma);
    const out = new ImageData(this.src.width, this.src.height);
    const a = this.src.data;
    const b = out.data;
    for (let i = 0; i < a.length; i += 4) {
      b[i] = table[a[i]];
      b[i + 1] = table[a[i + 1]];
      b[i + 2] = table[a[i + 2]];
      b[i + 3] = 255;
    }
    this.canvas.getContext("2d").putImageData(out, 0, 0);
  }
}
