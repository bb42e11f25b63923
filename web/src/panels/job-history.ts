// The job history: GET /api/v1/jobs (newest first, the server's page of 50) as a table of the
// fields the server sends for each job, loaded when the panel is opened and after a job starts
// or ends.
import { isoShort } from '../format';
import type { JobList, JobRow } from '../types';
import type { Access } from './access';
import { listPanel, table, type Column } from './table';

const COLUMNS: Column<JobRow>[] = [
  { label: 'id', cell: (j) => j.id },
  { label: 'kind', cell: (j) => j.kind },
  { label: 'state', cell: (j) => j.state, class: (j) => `st-${j.state}` },
  { label: 'submitted by', cell: (j) => j.submitted_by },
  { label: 'created (UTC)', cell: (j) => isoShort(j.created), class: () => 'mono' },
  { label: 'finished (UTC)', cell: (j) => isoShort(j.finished), class: () => 'mono' },
  { label: 'reason', cell: (j) => j.reason ?? '' },
];

export class JobHistoryPanel {
  /** Loads the table again if the panel is open. */
  readonly reload: () => Promise<void>;

  constructor(access: Access) {
    this.reload = listPanel<JobList, JobRow>({
      details: 'history-panel',
      refresh: 'jobs-refresh',
      target: 'jobs',
      path: '/api/v1/jobs',
      rows: (d) => d.jobs,
      missing: 'the server answered without a list of jobs',
      render: (rows) => table(COLUMNS, rows),
      answered: (r) => {
        if (r.status === 403) access.setReadOnly(true);
      },
    });
  }
}
