// The REST API client: bearer token from sessionStorage, ETag revalidation, API errors.
// The token only ever travels in the Authorization header, never in a URL.

const TOKEN_KEY = "mltfarm.token";

export class ApiError extends Error {
  constructor(status, detail) {
    super(`HTTP ${status}: ${detail}`);
    this.status = status;
    this.detail = detail;
  }
}

export const token = {
  get: () => sessionStorage.getItem(TOKEN_KEY),
  set: (t) => sessionStorage.setItem(TOKEN_KEY, t),
  clear: () => sessionStorage.removeItem(TOKEN_KEY),
};

let unauthorized = () => {};
/** Called with the API's message whenever a request is answered 401. */
export function onUnauthorized(fn) {
  unauthorized = fn;
}

let clockSkew = 0; // server clock minus ours, ms (from the Date header)
/** The server's idea of now, in unix seconds. */
export const serverNow = () => (Date.now() + clockSkew) / 1000;

const seen = new Map(); // path -> {etag, data} for conditional GETs

async function detailOf(resp) {
  const text = await resp.text();
  try {
    const body = JSON.parse(text);
    if (typeof body.detail === "string") return body.detail;
    if (body.detail !== undefined) return JSON.stringify(body.detail);
  } catch {
    /* not JSON */
  }
  return text.trim() || resp.statusText || "request failed";
}

/**
 * Call the API. Returns {data, changed}. With `conditional`, an unchanged resource
 * (304 to our If-None-Match) gives the data we had and changed = false.
 */
export async function call(path, { method = "GET", body, as = "json", conditional = false } = {}) {
  const headers = {};
  const t = token.get();
  if (t) headers.Authorization = `Bearer ${t}`;
  const prev = conditional ? seen.get(path) : undefined;
  if (prev) headers["If-None-Match"] = prev.etag;
  if (body !== undefined && !(body instanceof FormData)) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(body);
  }
  let resp;
  try {
    resp = await fetch(path, { method, headers, body, cache: "no-store", credentials: "omit" });
  } catch (e) {
    throw new ApiError(0, `the API is unreachable (${e.message})`);
  }
  const date = Date.parse(resp.headers.get("date") || "");
  if (Number.isFinite(date) && Math.abs(date - Date.now()) > 2000) clockSkew = date - Date.now();
  if (resp.status === 304 && prev) return { data: prev.data, changed: false };
  if (resp.status === 401) {
    const detail = await detailOf(resp);
    token.clear();
    unauthorized(detail);
    throw new ApiError(401, detail);
  }
  if (!resp.ok) throw new ApiError(resp.status, await detailOf(resp));
  const data = as === "blob" ? await resp.blob() : resp.status === 204 ? null : await resp.json();
  const etag = resp.headers.get("etag");
  if (conditional && etag) seen.set(path, { etag, data });
  return { data, changed: true, etag };
}

export const get = (path, opts = {}) => call(path, { ...opts, conditional: true });
export const post = (path, body) => call(path, { method: "POST", body });

/** Save an authorized download (EXR, PNG) under `name` without putting the token in a URL. */
export async function download(path, name) {
  const { data } = await call(path, { as: "blob" });
  const url = URL.createObjectURL(data);
  const a = document.createElement("a");
  a.href = url;
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 60_000);
}

/** Forget cached ETags under a path prefix (after a change we made ourselves). */
export function forget(prefix) {
  for (const k of [...seen.keys()]) if (k.startsWith(prefix)) seen.delete(k);
}
