// The connection pill: live, scene only (no stream), connecting or reconnecting; "streaming the
// recording" when the live link carries a replay.
import { byId } from '../dom';
import type { LinkState } from '../stream';

const TEXT: Record<LinkState, string> = {
  connecting: 'connecting…',
  live: 'live',
  'scene-only': 'live · scene only',
  reconnecting: 'reconnecting…',
};

export function showConnection(s: LinkState, detail: string, replay: boolean): void {
  const el = byId('conn');
  el.className = `pill conn-${s}`;
  el.textContent = replay && s === 'live' ? 'streaming the recording' : TEXT[s];
  el.title = detail;
}
