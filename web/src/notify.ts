// Notifications: short messages at the bottom left, the newest five kept.
import { byId, h } from './dom';

export type ToastKind = 'info' | 'error' | 'ok';

export function toast(text: string, kind: ToastKind = 'info', ms = 6000): void {
  const box = byId('toasts');
  const el = h('div', { class: `toast ${kind}` }, text);
  box.appendChild(el);
  while (box.children.length > 5) box.firstElementChild?.remove();
  window.setTimeout(() => el.remove(), ms);
}
