// E-stop: the E-STOP button (always clickable when live, whatever the token: the server
// decides; ringed while latched), the latch in the console ("E-STOP latched by …") and *reset
// e-stop* (DELETE /api/v1/estop). The latch follows the stream's `estop` messages live, and is
// read from GET /api/v1/estop after each resync (the snapshot does not carry it). A recording
// has no arm to stop: off in replay.
import { api } from '../api';
import { byId } from '../dom';
import { toast } from '../notify';
import type { EstopCleared, EstopPressed, EstopState } from '../types';
import type { Access } from './access';

export class EstopPanel {
  private latch: EstopState | null = null;
  private readonly button = byId<HTMLButtonElement>('estop');
  private readonly pill = byId('estop-latch');
  private readonly reset = byId<HTMLButtonElement>('estop-reset');

  constructor(private readonly access: Access) {
    this.button.addEventListener('click', () => void this.press());
    this.reset.addEventListener('click', () => void this.clear());
  }

  /** Whether the latch is known to be set. */
  get latched(): boolean {
    return this.latch?.latched ?? false;
  }

  /** The latch as the server says it is (a stream message or GET /api/v1/estop). */
  apply(s: EstopState): void {
    this.latch = { latched: s.latched, by: s.by };
    this.render();
  }

  /** Reads the latch (after a resync: messages may have been missed). */
  async refresh(): Promise<void> {
    const r = await api<EstopState>('GET', '/api/v1/estop');
    if (r.ok && r.data && typeof r.data.latched === 'boolean') this.apply(r.data);
  }

  render(): void {
    const replay = this.access.replay;
    this.button.disabled = replay;
    this.button.title = replay ? 'replay: a recording has no arm to stop' : 'emergency stop: stops the arm now';
    const latched = !replay && this.latched;
    this.button.classList.toggle('is-latched', latched);
    this.pill.hidden = !latched;
    this.pill.textContent = `E-STOP latched${this.latch?.by ? ` by ${this.latch.by}` : ''}`;
    this.reset.hidden = !latched;
    this.reset.disabled = !this.access.canCommand();
    this.reset.title = this.access.whyNot() ?? 'reset the e-stop: motion is accepted again (refused while someone else holds the control lease)';
  }

  private async press(): Promise<void> {
    const r = await api<EstopPressed>('POST', '/api/v1/estop', {});
    if (!r.ok) return this.access.report('E-STOP', r, 15000);
    toast('E-STOP sent: the arm is stopping', 'ok');
    this.apply({ latched: true, by: r.data?.by ?? this.latch?.by ?? null });
  }

  private async clear(): Promise<void> {
    const r = await api<EstopCleared>('DELETE', '/api/v1/estop');
    if (!r.ok) return this.access.report('reset e-stop', r);
    toast('e-stop reset: motion is accepted again', 'ok');
    this.apply({ latched: false, by: null });
  }
}
