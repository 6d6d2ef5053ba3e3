// The HTTP API as the console uses it: one fetch wrapper that sends the bearer token and turns every
// refusal into an ApiError whose message a person at the bedside can act on.

const TOKEN_KEY = "uspilot.token";
const ROBOT_KEY = "uspilot.robot";

export class ApiError extends Error {
  constructor(status, detail, path) {
    super(explain(status, detail, path));
    this.status = status;
    this.detail = detail;
    this.path = path;
  }
}

/** A plain-words message for a status code and the server's `detail`. */
export function explain(status, detail, path) {
  const text = typeof detail === "string" ? detail : Array.isArray(detail)
    ? detail.map((d) => `${(d.loc || []).slice(1).join(".")}: ${d.msg}`).join("; ") : JSON.stringify(detail);
  if (status === 0) return `The server cannot be reached (${path}): is it running?`;
  if (status === 401) return `Not logged in or the token is not valid: ${text}`;
  if (status === 403) return `Your role may not do this: ${text}`;
  if (status === 409 && /report\/sign/.test(path || "")) return `Not signed: ${text}`;
  if (status === 409) return `The robot refuses: ${text}`;
  if (status === 413) return `The request is too long: ${text}`;
  if (status === 422 || status === 400) return `Invalid request: ${text}`;
  if (status === 503) {
    if (/offline/i.test(text)) return `Robot offline: ${text}`;
    if (/redis/i.test(text)) return `Redis is down (the robot link): ${text}`;
    return `Service unavailable: ${text}`;
  }
  return `Error ${status} from ${path}: ${text}`;
}

export const auth = {
  get token() { return sessionStorage.getItem(TOKEN_KEY); },
  get robot() { return sessionStorage.getItem(ROBOT_KEY); },
  save(token, robot) { sessionStorage.setItem(TOKEN_KEY, token); sessionStorage.setItem(ROBOT_KEY, robot); },
  clear() { sessionStorage.removeItem(TOKEN_KEY); },
};

/** fetch with the token; JSON in and out; non-2xx → ApiError. `raw` returns the Response itself. */
export async function api(path, { method = "GET", body, headers = {}, raw = false, signal } = {}) {
  const h = { ...headers };
  if (auth.token) h.Authorization = `Bearer ${auth.token}`;
  if (body !== undefined && !(body instanceof Blob)) h["Content-Type"] = "application/json";
  let resp;
  try {
    resp = await fetch(path, { method, headers: h, signal,
      body: body === undefined ? undefined : body instanceof Blob ? body : JSON.stringify(body) });
  } catch (err) {
    if (err.name === "AbortError") throw err;
    throw new ApiError(0, String(err), path);
  }
  if (raw && (resp.ok || resp.status === 304)) return resp;
  if (!resp.ok) {
    let detail = resp.statusText;
    try { detail = (await resp.json()).detail ?? detail; } catch { /* not JSON */ }
    throw new ApiError(resp.status, detail, path);
  }
  if (raw) return resp;
  return resp.status === 204 ? null : resp.json();
}

/** The session's server-sent events (EventSource cannot send headers: the token goes as a query parameter). */
export function sessionEvents(eventsUrl) {
  return new EventSource(`${eventsUrl}?access_token=${encodeURIComponent(auth.token || "")}`);
}

/** Which control action a one-step live-control plan stands for (the graph's live-control APIs). */
export const CONTROL_APIS = { interrupt: "interrupt", continue: "continue", increase_force: "increase_force",
  decrease_force: "decrease_force", emergency_stop: "estop" };
