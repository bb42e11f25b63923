// The control lease, in the console: who holds it ("control: bob", or "control: free"), with
// its role, since when and whether the holder is connected in the title. It follows the
// stream's `lease` messages live, and is read from GET /api/v1/lease after each resync and each
// change (for the details the message does not carry). Hidden in replay (the live cell's lease
// is not the recording's).
import { api } from '../api';
import { byId } from '../dom';
import { utcMs } from '../format';
import type { LeaseMessage, LeaseView } from '../types';
import type { Access } from './access';

export class LeasePanel {
  /** The holder's name (null: free), and the details when read over REST. */
  private holder: string | null = null;
  private view: LeaseView | null = null;
  private known = false;
  private readonly pill = byId('lease');

  constructor(private readonly access: Access) {}

  /** The token name holding the lease (null: nobody), as last heard. */
  get holderName(): string | null {
    return this.holder;
  }

  /** A `lease` message: the holder now; the details are read again. */
  onMessage(m: LeaseMessage): void {
    this.holder = m.holder;
    this.known = true;
    if (this.view?.holder?.name !== m.holder) this.view = null;
    this.render();
    void this.refresh();
  }

  /** Reads the lease (after a resync, or a change). */
  async refresh(): Promise<void> {
    const r = await api<LeaseView>('GET', '/api/v1/lease');
    if (!r.ok || !r.data || typeof r.data.held !== 'boolean') return;
    this.view = r.data;
    this.holder = r.data.holder?.name ?? null;
    this.known = true;
    this.render();
  }

  render(): void {
    this.pill.hidden = this.access.replay || !this.known;
    this.pill.textContent = `control: ${this.holder ?? 'free'}`;
    this.pill.classList.toggle('held', this.holder !== null);
    const h = this.view?.holder;
    this.pill.title =
      this.holder === null
        ? 'the control lease is free: the next operator to command motion takes it'
        : h && h.name === this.holder
          ? `the control lease is held by ${h.name} (${h.role}) since ${utcMs(h.since_ms)} UTC; ` +
            (h.connected ? 'connected' : `not connected: it expires in ${(h.expires_in_s ?? 0).toFixed(0)} s`) +
            (h.jobs.length ? `; jobs ${h.jobs.join(', ')}` : '')
          : `the control lease is held by ${this.holder}`;
  }
}
