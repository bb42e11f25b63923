// REST calls for the console, with the bearer token from the URL fragment (`#token=...`, never a
// query string) or the sign-in field. Calls never throw: a failure comes back with the server's
// error message ({"error":{"code","message"}}) or a plain description, for the UI to show.

const TOKEN_KEY = 'tubedock.token';
let token: string | null = null;

/** Reads `#token=...` once (then takes it out of the address bar) or the session's token. */
export function initToken(): string | null {
  const m = /(?:^#|&)token=([^&]*)/.exec(location.hash);
  if (m) {
    token = decodeURIComponent(m[1]) || null;
    if (token) sessionStorage.setItem(TOKEN_KEY, token);
    history.replaceState(null, '', location.pathname + location.search);
  } else {
    token = sessionStorage.getItem(TOKEN_KEY);
  }
  return token;
}

export function setToken(t: string | null): void {
  token = t && t.trim() ? t.trim() : null;
  if (token) sessionStorage.setItem(TOKEN_KEY, token);
  else sessionStorage.removeItem(TOKEN_KEY);
}

export function getToken(): string | null {
  return token;
}

export interface ApiResult<T = unknown> {
  ok: boolean;
  status: number;
  data: T | null;
  error: { code: string; message: string } | null;
}

export async function api<T = unknown>(method: string, path: string, body?: unknown): Promise<ApiResult<T>> {
  const headers: Record<string, string> = { Accept: 'application/json' };
  if (body !== undefined) headers['Content-Type'] = 'application/json';
  if (token) headers.Authorization = `Bearer ${token}`;
  let res: Response;
  try {
    res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body), cache: 'no-store' });
  } catch (e) {
    return { ok: false, status: 0, data: null, error: { code: 'network', message: `server unreachable (${String(e)})` } };
  }
  let json: unknown = null;
  const text = await res.text().catch(() => '');
  try {
    json = text ? JSON.parse(text) : null;
  } catch {
    json = null;
  }
  if (res.ok) return { ok: true, status: res.status, data: json as T, error: null };
  const err = (json as { error?: { code?: string; message?: string } } | null)?.error;
  return {
    ok: false,
    status: res.status,
    data: null,
    error: {
      code: err?.code ?? `http_${res.status}`,
      message: err?.message ?? (text.trim().slice(0, 200) || `HTTP ${res.status} ${res.statusText}`),
    },
  };
}
