// The Recordings panel: GET /api/v1/recordings?limit=50 (newest first), each with its start,
// length, state and jobs, and a *replay* button that opens it in a replay session (a recording
// still being written cannot be replayed yet). Under `tubedock replay` there is nothing to open.
import { h } from '../dom';
import { utcMs } from '../format';
import type { RecordingList, RecordingRow } from '../types';
import { listPanel, table, type Column } from './table';

const long = (x: RecordingRow) => (x.ended_ms === null ? '—' : `${((x.ended_ms - x.started_ms) / 1000).toFixed(0)} s`);

export class RecordingsPanel {
  readonly reload: () => Promise<void>;

  /** `open`: replay recording `id`; `canOpen`: whether this page can open one now. */
  constructor(
    private readonly open: (id: number) => void,
    private readonly canOpen: () => boolean,
  ) {
    const columns: Column<RecordingRow>[] = [
      { label: 'id', cell: (x) => x.id },
      { label: 'started (UTC)', cell: (x) => utcMs(x.started_ms), class: () => 'mono' },
      { label: 'length', cell: long },
      { label: 'state', cell: (x) => x.state, class: (x) => `st-${x.state}` },
      { label: 'jobs', cell: (x) => x.jobs.join(', ') },
      { label: '', cell: (x) => this.button(x) },
    ];
    this.reload = listPanel<RecordingList, RecordingRow>({
      details: 'recordings-panel',
      refresh: 'recordings-refresh',
      target: 'recordings',
      path: '/api/v1/recordings?limit=50',
      rows: (d) => d.recordings,
      missing: 'no list of recordings',
      render: (rows) => table(columns, rows),
    });
  }

  private button(x: RecordingRow): HTMLElement | null {
    if (!this.canOpen()) return null;
    const open = x.state === 'open';
    return h(
      'button',
      {
        class: 'small',
        'data-recording': x.id,
        disabled: open,
        title: open ? 'still being written: it can be replayed once closed' : null,
        onclick: () => this.open(x.id),
      },
      'replay',
    );
  }
}
