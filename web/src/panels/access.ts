// What this page may do: command the cell, or only watch — read-only after the server refused a
// call with 403 (the token can watch but not command; the badge says so), or watching a
// recording (replay). Panels ask `canCommand()`; main redraws them on `onChange`.
import type { ApiResult } from '../api';
import { byId } from '../dom';
import { failure } from '../format';
import { toast } from '../notify';

export class Access {
  private ro = false;
  private replaying = false;
  private readonly listeners: (() => void)[] = [];
  private readonly badge = byId('readonly');

  get readOnly(): boolean {
    return this.ro;
  }

  /** Served by `tubedock replay`, or watching a replay session: watch only. */
  get replay(): boolean {
    return this.replaying;
  }

  /** Whether this page may send commands: not read-only, not watching a recording. */
  canCommand(): boolean {
    return !this.ro && !this.replaying;
  }

  /** Why commands are off, for a disabled button's title; null when they are on. */
  whyNot(): string | null {
    if (this.replaying) return 'replay: nothing can be commanded';
    if (this.ro) return 'read-only: this token cannot command';
    return null;
  }

  onChange(fn: () => void): void {
    this.listeners.push(fn);
  }

  setReadOnly(on: boolean): void {
    this.ro = on;
    this.badge.hidden = !on;
    this.badge.title = on ? 'the server refused a command (403): this token can watch but not command' : '';
    this.changed();
  }

  setReplay(on: boolean): void {
    this.replaying = on;
    document.body.classList.toggle('replaying', on);
    this.changed();
  }

  /** Tells the operator a call failed (a 403 turns the console read-only). Nothing on success. */
  report(what: string, r: ApiResult, ms = 9000): void {
    if (r.ok) return;
    if (r.status === 403) this.setReadOnly(true);
    toast(`${what}: ${failure(r)}`, 'error', ms);
  }

  private changed(): void {
    for (const fn of this.listeners) fn();
  }
}
