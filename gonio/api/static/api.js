// The dashboard's HTTP client: the token, requests to the gonio API, and errors in words.
//
// URLs are relative to the page, so the dashboard also works behind a proxy that serves the
// service under a path prefix.

const TOKEN_KEY = "gonio-token";

/** The API token kept for this tab (sessionStorage: gone when the tab closes), or "". */
export function getToken() {
  try {
    return sessionStorage.getItem(TOKEN_KEY) || "";
  } catch {
    return "";
  }
}

export function setToken(token) {
  sessionStorage.setItem(TOKEN_KEY, token);
}

export function clearToken() {
  sessionStorage.removeItem(TOKEN_KEY);
}

/** The absolute URL of an API path such as "runs/3". */
export function url(path) {
  return new URL(path, document.baseURI).href;
}

/** An answer the API refused (status >= 400), or no answer at all (status 0). */
export class ApiError extends Error {
  constructor(status, statusText, detail, method, path) {
    super(detail);
    this.status = status;
    this.statusText = statusText;
    this.detail = detail;
    this.method = method;
    this.path = path;
  }
}

/** The ApiError of a failed response: the API's {"detail": ...}, else its text. */
export async function errorOf(response, method = "GET", path = response.url) {
  let detail = "";
  try {
    const text = await response.text();
    try {
      const body = JSON.parse(text);
      detail = typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail ?? body);
    } catch {
      detail = text.trim().slice(0, 500);
    }
  } catch {
    detail = "";
  }
  return new ApiError(response.status, response.statusText, detail || response.statusText, method, path);
}

/**
 * Send one request; the parsed JSON answer, or an ApiError.
 * Mutating requests carry the token as "Authorization: Bearer"; GETs are open.
 */
export async function api(method, path, body) {
  const headers = { Accept: "application/json" };
  if (method !== "GET") {
    const token = getToken();
    if (token) headers.Authorization = `Bearer ${token}`;
  }
  const init = { method, headers, cache: "no-store" };
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(url(path), init);
  } catch (error) {
    throw new ApiError(0, "", `the service did not answer (${error.message}); is gonio serve running?`,
                       method, path);
  }
  if (!response.ok) throw await errorOf(response, method, path);
  if (response.status === 204) return null;
  return response.json();
}

/** A sentence for a person: what the service said, and what to do about it. */
export function describeError(error) {
  if (!(error instanceof ApiError)) return String(error?.message ?? error);
  const status = error.status ? `HTTP ${error.status}${error.statusText ? " " + error.statusText : ""}` : "";
  const hints = {
    401: getToken() ? "" : " Enter the API token at the top of the page (gonio serve prints it; it is also "
                          + "in the file DB.token next to the store).",
    403: " The token entered is not this service's token: enter the right one at the top of the page.",
  };
  const said = status ? `refused (${status}): ${error.detail}` : error.detail;
  return `${said}${hints[error.status] ?? ""}`;
}
