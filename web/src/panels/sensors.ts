// The sensors panel: each device's link (up or down and why, the age of its last frame, its
// error counts; from the server's health), the latest range triad reading (one row per beam:
// range, status, why) and the latest camera frame with the detected circles drawn over it.
import { byId, fill, h } from '../dom';
import { MM_PER_M } from '../frames';
import { STATUS_COLOURS } from '../tubesheet';
import type { Beam, CameraFrameMessage, Devices } from '../types';

const CIRCLE_COLOURS: Record<string, string> = { ...STATUS_COLOURS, unknown: '#facc15' };

export class SensorsPanel {
  private readonly devices = byId('devices').querySelector('tbody') ?? byId('devices');
  private readonly triad = byId('triad').querySelector('tbody') ?? byId('triad');

  showDevices(d: Devices): void {
    const rows = (['arm', 'triad', 'camera'] as const).map((name) => {
      const s = d[name];
      const errors = Object.entries(s.errors)
        .map(([k, n]) => `${k} ${n}`)
        .join(', ');
      const age = s.last_frame_age_ms === undefined ? '—' : `${(s.last_frame_age_ms / 1000).toFixed(1)} s ago`;
      return h(
        'tr',
        { 'data-device': name },
        h('td', null, name),
        h('td', { class: s.link === 'up' ? 'st-ok' : 'st-failed', title: s.why ?? '' }, s.link === 'up' ? 'up' : `down: ${s.why ?? ''}`),
        h('td', { class: 'mono' }, age),
        h('td', null, errors || 'none'),
      );
    });
    fill(this.devices, rows);
  }
  private readonly info = byId('camera-info');

  showTriad(beams: Beam[]): void {
    if (!beams.length) {
      fill(this.triad, h('tr', null, h('td', { colspan: 4, class: 'muted' }, 'empty reading')));
      return;
    }
    fill(
      this.triad,
      beams.map((b) =>
        h(
          'tr',
          null,
          h('td', null, b.sensor),
          h('td', { class: 'mono' }, b.range_m === null ? '—' : `${(b.range_m * MM_PER_M).toFixed(2)} mm`),
          h('td', { class: `st-${b.status}` }, b.status),
          h('td', null, b.why),
        ),
      ),
    );
  }

  showCamera(m: CameraFrameMessage): void {
    const img = new Image();
    img.onload = () => {
      const c = byId<HTMLCanvasElement>('camera-image');
      c.width = m.width;
      c.height = m.height;
      const g = c.getContext('2d');
      if (!g) return;
      g.drawImage(img, 0, 0, m.width, m.height);
      g.lineWidth = Math.max(1.5, m.width / 320);
      for (const k of m.circles) {
        g.strokeStyle = CIRCLE_COLOURS[k.status] ?? '#facc15';
        g.beginPath();
        // Pixel (0,0) is the centre of the top-left pixel: canvas coordinates are +0.5.
        g.arc(k.x + 0.5, k.y + 0.5, k.r, 0, 2 * Math.PI);
        g.stroke();
      }
      this.info.textContent = `${m.width}×${m.height}, ${m.circles.length} circles detected`;
    };
    img.onerror = () => (this.info.textContent = 'camera frame could not be decoded');
    img.src = `data:image/png;base64,${m.png_base64}`;
  }
}
