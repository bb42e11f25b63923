// The audit log: GET /api/v1/audit (newest first, the server's page of 100): who did what to
// what, when, and the outcome (`ok` or the refusal), loaded when the panel is opened.
import { isoShort } from '../format';
import type { AuditPage, AuditRow } from '../types';
import { listPanel, plain, table, type Column } from './table';

const COLUMNS: Column<AuditRow>[] = [
  { label: 'time (UTC)', cell: (a) => isoShort(a.time), class: () => 'mono' },
  { label: 'actor', cell: (a) => a.actor },
  { label: 'role', cell: (a) => a.role ?? '' },
  { label: 'action', cell: (a) => a.action },
  { label: 'target', cell: (a) => a.target ?? '' },
  { label: 'outcome', cell: (a) => a.outcome, class: (a) => (a.outcome === 'ok' ? 'st-ok' : 'st-refused') },
  { label: 'details', cell: (a) => plain(a.details) },
];

export class AuditPanel {
  readonly reload: () => Promise<void>;

  constructor() {
    this.reload = listPanel<AuditPage, AuditRow>({
      details: 'audit-panel',
      refresh: 'audit-refresh',
      target: 'audit',
      path: '/api/v1/audit',
      rows: (d) => d.entries,
      missing: 'the server answered without audit entries',
      render: (rows) => table(COLUMNS, rows),
    });
  }
}
