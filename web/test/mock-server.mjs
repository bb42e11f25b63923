// A stand-in for `tubedock serve` that speaks web/PROTOCOL.md from fixtures (test/fixtures/,
// copied from the server's scene and URDF), for developing the viewer and testing the client's
// side of the stream (joint states, trajectories, sensor messages, reconnection) before or
// beside the real server. Not a simulator: it replays what a test tells it to send.
//
//   node test/mock-server.mjs [--port N | serve --addr 127.0.0.1:N --db IGNORED] [--no-stream]    prints "tubedock serving on http://127.0.0.1:N/"
import http from 'node:http';
import fs from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { WebSocketServer } from 'ws';

const here = path.dirname(fileURLToPath(import.meta.url));
const STATIC = path.resolve(here, '../../static');
const TYPES = { html: 'text/html; charset=utf-8', js: 'text/javascript', css: 'text/css', png: 'image/png', json: 'application/json' };

/** A job as the server's store reads it back (GET /api/v1/jobs's entries, POST's answer). */
export function jobRow(id, kind, params = {}, fields = {}) {
  return {
    id, kind, state: 'queued', params, reason: null, result: null, submitted_by: 'mock', model_version: 1,
    calibration_id: null, scenario_seed: null, created: new Date().toISOString(), started: null, finished: null, events: [], ...fields,
  };
}

/** `jobs`: rows the mock starts with (jobRow(), with `events` for GET /api/v1/jobs/{id}). */
export function startMock({ port = 0, stream = true, truth = false, jobs = [] } = {}) {
  const scene = JSON.parse(fs.readFileSync(path.join(here, 'fixtures/scene.json'), 'utf8'));
  const urdf = fs.readFileSync(path.join(here, 'fixtures/arm.urdf'), 'utf8');
  if (truth) {
    // A made-up truth: the sheet 2 mm higher, bowed, each hole 1 mm off along x.
    const ts = scene.tubesheet;
    const t = ts.base_from_tubesheet.translation;
    scene.truth = {
      base_from_tubesheet: { ...ts.base_from_tubesheet, translation: [t[0], t[1], t[2] + 0.002] },
      bow: { center_xy_m: [1.46, 0.7], radius_m: 40 },
      holes: { x_m: ts.holes.x_m.map((x) => x + 0.001), y_m: [...ts.holes.y_m] },
    };
  }
  const state = {
    joints: [...scene.arm.joints_rad], auth: [], firstMessages: [], jobs: [...jobs], answers: [], estops: 0,
    estop: { latched: false, by: null }, lease: null,
    // As GET /api/v1/health reports them (a test may change them).
    devices: {
      arm: { link: 'up', last_frame_age_ms: 12, errors: {} },
      triad: { link: 'up', last_frame_age_ms: 140, errors: {} },
      camera: { link: 'up', errors: {} },
    },
  };
  const json = (res, code, body) => {
    res.writeHead(code, { 'content-type': 'application/json' });
    res.end(JSON.stringify(body));
  };
  const server = http.createServer((req, res) => {
    const url = new URL(req.url, 'http://x');
    const p = url.pathname;
    if (p === '/api/v1/health') return json(res, 200, { status: 'ok', version: 'mock', db: 'ok', hardware: 'sim', devices: state.devices, uptime_s: 1 });
    if (p === '/api/v1/scene') return json(res, 200, { ...scene, arm: { ...scene.arm, joints_rad: state.joints } });
    if (p === '/api/v1/arm.urdf') {
      res.writeHead(200, { 'content-type': 'application/xml' });
      return res.end(urdf);
    }
    if (p === '/api/v1/jobs' && req.method === 'POST') {
      let body = '';
      req.on('data', (c) => (body += c));
      req.on('end', () => {
        const { kind, params } = JSON.parse(body || '{}');
        const job = { ...jobRow(state.jobs.length + 1, kind, params), auth: req.headers.authorization ?? null };
        state.jobs.push(job);
        json(res, 202, row(job));
      });
      return;
    }
    if (p === '/api/v1/jobs') return json(res, 200, { jobs: state.jobs.map(row).reverse(), next_cursor: null });
    const one = /^\/api\/v1\/jobs\/(\d+)$/.exec(p);
    if (one) {
      const job = state.jobs.find((j) => j.id === Number(one[1]));
      if (!job) return json(res, 404, { error: { code: 'not_found', message: `no job ${one[1]}` } });
      const { auth, ...detail } = job;
      return json(res, 200, detail);
    }
    const answer = /^\/api\/v1\/jobs\/([^/]+)\/answer$/.exec(p);
    if (answer && req.method === 'POST') {
      let body = '';
      req.on('data', (c) => (body += c));
      req.on('end', () => {
        state.answers.push({ job: answer[1], ...JSON.parse(body || '{}') });
        json(res, 200, { ok: true });
      });
      return;
    }
    if (p === '/api/v1/lease' && req.method === 'GET') {
      return json(res, 200, { held: state.lease !== null, holder: state.lease, timeout_s: 10 });
    }
    if (p === '/api/v1/estop' && req.method === 'GET') return json(res, 200, state.estop);
    if (p === '/api/v1/estop') {
      if (req.method === 'POST') state.estops++;
      return json(res, 403, { error: { code: 'forbidden', message: 'mock: this token is read-only' } });
    }
    if (p.startsWith('/api/')) return json(res, 404, { error: { code: 'not_found', message: `no API route ${p}` } });
    const file = path.join(STATIC, p === '/' ? 'index.html' : path.normalize(p).replace(/^([/\\])+/, ''));
    if (!file.startsWith(STATIC) || !fs.existsSync(file) || fs.statSync(file).isDirectory()) {
      res.writeHead(404);
      return res.end('not found\n');
    }
    res.writeHead(200, { 'content-type': TYPES[path.extname(file).slice(1)] ?? 'application/octet-stream' });
    fs.createReadStream(file).pipe(res);
  });
  const clients = new Set();
  if (stream) {
    const wss = new WebSocketServer({ noServer: true });
    server.on('upgrade', (req, sock, head) => {
      if (new URL(req.url, 'http://x').pathname !== '/api/v1/stream') return sock.destroy();
      wss.handleUpgrade(req, sock, head, (ws) => {
        clients.add(ws);
        let first = true;
        ws.on('message', (d) => {
          const m = JSON.parse(String(d));
          if (first) state.firstMessages.push(m);
          first = false;
          if (m.type === 'auth') state.auth.push(m.token);
        });
        ws.on('close', () => clients.delete(ws));
        const snapshot = { type: 'snapshot', scene: { ...scene, arm: { ...scene.arm, joints_rad: state.joints } }, joints_rad: state.joints, t_s: 0, job: null };
        ws.send(JSON.stringify(snapshot));
      });
    });
  }
  // What the REST routes answer follows what the stream said.
  const send = (m) => {
    if (m.type === 'joint_state') state.joints = m.joints_rad;
    if (m.type === 'estop') state.estop = { latched: m.latched, by: m.latched ? m.by : null };
    if (m.type === 'lease') {
      state.lease = m.holder && { name: m.holder, role: 'operator', since_ms: Date.now(), connected: true, expires_in_s: null, jobs: [] };
    }
    for (const ws of clients) ws.send(JSON.stringify(m));
  };
  function row({ auth, events, ...job }) {
    return job;
  }
  return new Promise((resolve) => {
    server.listen(port, '127.0.0.1', () => {
      const url = `http://127.0.0.1:${server.address().port}/`;
      resolve({
        url,
        state,
        send,
        clients,
        close: () =>
          new Promise((r) => {
            for (const ws of clients) ws.terminate();
            server.closeAllConnections?.();
            server.close(() => r());
          }),
      });
    });
  });
}

if (process.argv[1] === fileURLToPath(import.meta.url)) {
  // Accepts the real server's `serve --addr HOST:PORT --db PATH` too (the tests start either).
  const a = process.argv.indexOf('--addr');
  const i = process.argv.indexOf('--port');
  const port = a > 0 ? Number(process.argv[a + 1].split(':').pop()) : i > 0 ? Number(process.argv[i + 1]) : 0;
  const m = await startMock({ port, stream: !process.argv.includes('--no-stream') && !process.env.MOCK_NO_STREAM, truth: process.argv.includes('--truth') });
  process.on('SIGTERM', async () => {
    await m.close();
    process.exit(0);
  });
  console.log(`tubedock serving on ${m.url} (mock)`);
}
