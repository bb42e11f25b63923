// How numbers, times and failures read on the page (SI inside; millimetres and UTC on screen).
import type { ApiResult } from './api';
import { MM_PER_M } from './frames';

/** `12.34 mm` from metres. */
export function mm(m: number, digits = 2): string {
  return `${(m * MM_PER_M).toFixed(digits)} mm`;
}

/** `2026-12-17 08:52:27` from an ISO-8601 UTC time (fractions of a second dropped). */
export function isoShort(iso: string | null): string {
  return iso ? iso.replace('T', ' ').replace(/\.\d+/, '').replace(/Z$/, '') : '—';
}

/** `2026-12-17 08:52:27` from milliseconds since the epoch. */
export function utcMs(ms: number | null): string {
  return ms === null ? '—' : new Date(ms).toISOString().replace('T', ' ').slice(0, 19);
}

/** A failed call as the operator reads it: the server's message and the status. */
export function failure(r: ApiResult): string {
  return `${r.error?.message ?? 'failed'}${r.status ? ` (${r.status})` : ''}`;
}
