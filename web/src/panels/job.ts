// The current job: kind, id, state, phase, progress and message from its `job_event`s, a
// *cancel job* button while it is unfinished, and its prompt's choices (answered with POST
// /api/v1/jobs/{id}/answer). A job that ends says so in a notification. After a resync (a new
// snapshot without the job, which the server does not carry yet) an unfinished job is read back
// from GET /api/v1/jobs/{id}, so a job that ended during an outage does not stay "running".
import { api } from '../api';
import { byId, fill, h } from '../dom';
import { toast } from '../notify';
import { isFinal, type JobDetail, type JobEventBody, type Prompt } from '../types';
import type { Access } from './access';

export class JobPanel {
  private current: JobEventBody | null = null;
  /** The prompt answered from this page (`job/prompt`), hidden until the next one. */
  private answered: string | null = null;
  private readonly el = byId('job');
  private readonly prompt = byId('prompt');

  /** `onChange`: the job or its prompt changed; `onFinished`: a job ended (live, not replay). */
  constructor(
    private readonly access: Access,
    private readonly onChange: () => void,
    private readonly onFinished: () => void,
  ) {}

  /** The latest event of the job shown, or null. */
  get job(): JobEventBody | null {
    return this.current;
  }

  /** Whether a job is unfinished (no new command until it ends). */
  get busy(): boolean {
    return this.current !== null && !isFinal(this.current.state);
  }

  /** Whether the operator can answer the job's prompt now. */
  get canAnswer(): boolean {
    const e = this.current;
    return !!e?.prompt && !isFinal(e.state) && this.access.canCommand();
  }

  /** A job's event (from the stream, or a snapshot). */
  apply(e: JobEventBody): void {
    this.current = e;
    this.render();
    if (isFinal(e.state) && !this.access.replay) {
      toast(`${e.kind} ${e.state}${e.message ? `: ${e.message}` : ''}`, e.state === 'succeeded' ? 'ok' : 'error', 12000);
      this.onFinished();
    }
  }

  /** No job (a replay starts or ends). */
  clear(): void {
    this.current = null;
    this.render();
  }

  /** A new snapshot: `job` is the one it carries (null today); without it, an unfinished job
   * shown here is read back over REST. */
  async resync(job: JobEventBody | null): Promise<void> {
    if (job) return this.apply(job);
    const shown = this.current;
    if (!shown || isFinal(shown.state) || this.access.replay) return;
    const r = await api<JobDetail>('GET', `/api/v1/jobs/${encodeURIComponent(String(shown.job_id))}`);
    if (!r.ok || !r.data || this.current !== shown) return; // failed, or the stream told us first
    const d = r.data;
    const last = d.events.at(-1);
    const data = (last?.data ?? null) as { progress?: unknown; prompt?: unknown } | null;
    this.apply({
      job_id: d.id,
      kind: d.kind,
      state: d.state,
      phase: last?.phase ?? '',
      message: (isFinal(d.state) ? d.reason : null) ?? last?.message ?? '',
      progress: typeof data?.progress === 'number' ? data.progress : isFinal(d.state) ? 1 : shown.progress,
      prompt: d.state === 'waiting_for_operator' && isPrompt(data?.prompt) ? data.prompt : null,
      data,
    });
  }

  /** Answers the job's prompt: `confirm` accepts, anything else rejects. */
  async answer(choice: string): Promise<void> {
    const e = this.current;
    if (!e?.prompt) return;
    const r = await api('POST', `/api/v1/jobs/${encodeURIComponent(String(e.job_id))}/answer`, { accept: choice === 'confirm' });
    if (!r.ok) return this.access.report('answer', r);
    this.answered = promptKey(e);
    this.prompt.hidden = true;
  }

  /** Draws the job and its prompt (again after the console's access changed). */
  render(): void {
    const e = this.current;
    if (!e) {
      this.el.className = 'job muted';
      this.el.textContent = 'No job.';
      this.prompt.hidden = true;
      this.onChange();
      return;
    }
    const final = isFinal(e.state);
    const pct = Math.round(Math.max(0, Math.min(1, e.progress ?? 0)) * 100);
    this.el.className = 'job';
    fill(
      this.el,
      h('div', null, h('b', null, e.kind), ` job ${e.job_id} · `, h('span', { class: `st-${e.state}` }, e.state)),
      h('div', null, 'phase: ', h('span', { id: 'job-phase' }, e.phase), ' · ', h('span', { id: 'job-progress' }, `${pct}%`)),
      h('div', { class: 'bar' }, h('div', { style: { width: `${pct}%` } })),
      h('div', { class: 'muted' }, e.message),
      !final &&
        !this.access.replay &&
        h('button', { id: 'job-cancel', class: 'small', disabled: !this.access.canCommand(), onclick: () => void this.cancel(e.job_id) }, 'cancel job'),
    );
    if (e.prompt && !final && promptKey(e) !== this.answered) {
      const canCommand = this.access.canCommand();
      fill(
        this.prompt,
        h('div', null, e.prompt.text),
        h(
          'div',
          { class: 'row' },
          e.prompt.choices.map((c) => h('button', { 'data-answer': c, disabled: !canCommand, onclick: () => void this.answer(c) }, c)),
        ),
      );
      this.prompt.hidden = false;
    } else this.prompt.hidden = true;
    this.onChange();
  }

  private async cancel(id: number): Promise<void> {
    const r = await api('POST', `/api/v1/jobs/${encodeURIComponent(String(id))}/cancel`, {});
    if (!r.ok) this.access.report('cancel', r);
    else toast(`cancel sent for job ${id}`, 'ok');
  }
}

function promptKey(e: JobEventBody): string {
  return `${e.job_id}/${e.prompt?.id ?? ''}`;
}

function isPrompt(v: unknown): v is Prompt {
  const p = v as Prompt | null;
  return !!p && typeof p.id === 'string' && typeof p.text === 'string' && Array.isArray(p.choices);
}
