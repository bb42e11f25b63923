// The console's tables (job history, audit log, recordings): typed columns over typed rows, and
// the list panels that read them when opened.
import { api, type ApiResult } from '../api';
import { byId, fill, h, type Child } from '../dom';
import { failure } from '../format';

export interface Column<T> {
  label: string;
  cell(row: T): Child | Child[];
  /** A class for the cell, e.g. `st-failed` to colour a state. */
  class?(row: T): string;
}

/** A scrolling grid of `rows` by `columns`, or "none". */
export function table<T>(columns: Column<T>[], rows: T[]): HTMLElement {
  if (!rows.length) return h('div', { class: 'muted' }, 'none');
  return h(
    'div',
    { class: 'scroll' },
    h(
      'table',
      { class: 'grid' },
      h('thead', null, h('tr', null, columns.map((c) => h('th', null, c.label)))),
      h('tbody', null, rows.map((r) => h('tr', null, columns.map((c) => h('td', { class: c.class?.(r) }, c.cell(r)))))),
    ),
  );
}

/** A JSON value as one line of text (objects as JSON, null as —). */
export function plain(v: unknown): string {
  if (v === null || v === undefined) return '—';
  return typeof v === 'object' ? JSON.stringify(v) : String(v);
}

/** The error line a panel shows in place of its table. */
function errorLine(text: string): HTMLElement {
  return h('div', { class: 'st-plugged' }, text);
}

/** A list panel: a `<details>` whose list is read from `path` when it is opened and on its
 * *refresh* button, and drawn into `target` (or the failure, with the server's message). */
export interface ListSpec<T, R> {
  details: string;
  refresh: string;
  target: string;
  path: string;
  /** The rows in the answer; undefined when the answer has none (said as `missing`). */
  rows(answer: T): R[] | undefined;
  missing: string;
  render(rows: R[]): Node;
  /** Sees every answer (e.g. a 403). */
  answered?(r: ApiResult<T>): void;
}

/** Wires a list panel; the returned function reads the list again, but only while it is open. */
export function listPanel<T, R>(spec: ListSpec<T, R>): () => Promise<void> {
  const details = byId<HTMLDetailsElement>(spec.details);
  const reload = async () => {
    if (!details.open) return;
    const r = await api<T>('GET', spec.path);
    spec.answered?.(r);
    const rows = r.ok && r.data ? spec.rows(r.data) : undefined;
    fill(byId(spec.target), Array.isArray(rows) ? spec.render(rows) : errorLine(r.ok ? spec.missing : failure(r)));
  };
  details.addEventListener('toggle', () => void reload());
  byId(spec.refresh).addEventListener('click', () => void reload());
  return reload;
}
