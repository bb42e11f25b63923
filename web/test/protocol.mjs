// The client's side of web/PROTOCOL.md, in headless Chromium against test/mock-server.mjs (which
// sends what each test tells it): snapshot and auth, joint states, model updates, range
// readings, camera frames, trajectories with their check, job events with prompts, the
// console's REST errors and read-only mode, and reconnection with the stream. These run without
// the real server; e2e.mjs runs the page against the real one.
import { test, before, after } from 'node:test';
import assert from 'node:assert/strict';
import zlib from 'node:zlib';
import { collectErrors, launchBrowser, openViewer, sleep } from './lib.mjs';
import { jobRow, startMock } from './mock-server.mjs';

let mock;
let browser;
let page;
let errors;

before(async () => {
  mock = await startMock({ truth: true });
  browser = await launchBrowser();
  page = browser.page;
  errors = collectErrors(page);
  await openViewer(page, `${mock.url}#token=secret-token-1234`);
  await page.waitForFunction(() => window.tubedock.state().connection === 'live', null, { timeout: 10000 });
});

after(async () => {
  await browser?.close();
  await mock?.close();
});

const state = () => page.evaluate(() => window.tubedock.state());

test('the snapshot comes over the stream, after the token as the first message', async () => {
  assert.equal((await state()).connection, 'live');
  assert.equal(await page.locator('#conn').textContent(), 'live');
  assert.deepEqual(mock.state.firstMessages[0], { type: 'auth', token: 'secret-token-1234' });
  assert.equal(new URL(page.url()).hash, '', 'the token leaves the address bar');
  assert.match(await page.locator('#signin').textContent(), /…1234/);
});

test('joint states move the arm', async () => {
  const q = [0.3, -0.4, 0.9, 0.1, 0.8, -0.2];
  mock.send({ type: 'joint_state', t_s: 1.0, joints_rad: q, moving: true });
  await page.waitForFunction((q) => window.tubedock.state().joints.every((v, j) => Math.abs(v - q[j]) < 1e-9), q, { timeout: 3000 });
});

test('a model update recolours the holes and the hole panel follows', async () => {
  const ts = structuredClone((await (await fetch(new URL('api/v1/scene', mock.url))).json()).tubesheet);
  ts.holes.status[0] = 'plugged';
  ts.holes.sigma_m[0] = 0.004;
  const [row, col] = [ts.holes.row[0], ts.holes.col[0]];
  await page.evaluate(([r, c]) => window.tubedock.viewHole(r, c, 0.3), [row, col]);
  await sleep(200);
  const at = await page.evaluate(([r, c]) => window.tubedock.holeScreen(r, c), [row, col]);
  await page.mouse.click(at.x, at.y);
  await page.waitForFunction((n) => document.getElementById('hole-name')?.textContent === n, `R${row}C${col}`);
  mock.send({ type: 'model_update', scene_tubesheet: ts });
  await page.waitForFunction(() => /plugged/.test(document.getElementById('hole-info').textContent));
  assert.match(await page.locator('#hole-info').textContent(), /4\.000 mm/);
});

test('the truth overlay toggles, and the hole panel shows the model error', async () => {
  assert.ok(await page.locator('#truth-toggle').isVisible(), 'toggle shown when the scene has truth');
  await page.locator('#truth').check();
  assert.match(await page.locator('#hole-info').textContent(), /model error1\.000 mm/);
});

test("each device's link is shown from the server's health, and a link down says why", async () => {
  await page.waitForFunction(() => document.querySelectorAll('#devices tbody tr[data-device]').length === 3, null, { timeout: 5000 });
  assert.match(await page.locator('#devices tr[data-device=arm]').textContent(), /up/);
  mock.state.devices.triad = { link: 'down', why: 'the triad has sent nothing for 1000 ms', errors: { timeouts: 3, disconnects: 1 } };
  await page.waitForFunction(() => /down: the triad has sent nothing/.test(document.querySelector('#devices tr[data-device=triad]')?.textContent ?? ''), null, { timeout: 5000 });
  assert.match(await page.locator('#devices tr[data-device=triad]').textContent(), /timeouts 3, disconnects 1/);
  mock.state.devices.triad = { link: 'up', last_frame_age_ms: 90, errors: { timeouts: 3, disconnects: 1 } };
  await page.waitForFunction(() => /^triadup/.test(document.querySelector('#devices tr[data-device=triad]')?.textContent ?? ''), null, { timeout: 5000 });
});

test('range readings fill the triad table', async () => {
  mock.send({
    type: 'range_reading',
    beams: [
      { sensor: 0, range_m: 0.15, status: 'valid', why: 'within the gate' },
      { sensor: 1, range_m: 0.31, status: 'gross', why: '160 mm from the plane' },
      { sensor: 2, range_m: null, status: 'dropout', why: 'no echo' },
    ],
  });
  await page.waitForFunction(() => document.querySelectorAll('#triad tbody tr').length === 3);
  const text = await page.locator('#triad').textContent();
  assert.match(text, /150\.00 mm/);
  assert.match(text, /gross/);
  assert.match(text, /no echo/);
});

test('a camera frame is drawn with its circles', async () => {
  mock.send({ type: 'camera_frame', png_base64: grayPng(64, 48).toString('base64'), width: 64, height: 48, circles: [{ x: 20, y: 20, r: 8, status: 'open' }, { x: 40, y: 25, r: 8, status: 'unknown' }] });
  await page.waitForFunction(() => /2 circles/.test(document.getElementById('camera-info').textContent));
  // The circle's stroke is on the canvas (open = green).
  const px = await page.evaluate(() => Array.from(document.getElementById('camera-image').getContext('2d').getImageData(28, 20, 1, 1).data));
  assert.ok(px[1] > px[0] + 40, `green stroke expected at the circle's edge, got ${px}`);
});

test('a trajectory shows the ghost, its verdict and the colliding link, scrubbable', async () => {
  const a = [0, -0.5, 1.0, 0, 1.0, 0];
  const b = [0.6, -0.2, 0.8, 0.2, 0.9, 0.3];
  mock.send({
    type: 'trajectory',
    joints_rad: [a, b],
    times_s: [0, 2],
    check: { result: 'collision', collision: { link: 'link4', obstacle: 'divider', point_in_base: [0.5, -0.3, 0.8] }, t: 1.5 },
  });
  await page.waitForFunction(() => !document.getElementById('trajectory-panel').hidden);
  assert.match(await page.locator('#traj-verdict').textContent(), /COLLISION: link4 hits divider at t = 1\.50 s/);
  assert.equal(await page.locator('#traj-time').textContent(), '1.50 / 2.00 s');
  await page.locator('#traj-seek').fill('250');
  assert.equal(await page.locator('#traj-time').textContent(), '0.50 / 2.00 s');
  await page.locator('#traj-play').click();
  await page.waitForFunction(() => document.getElementById('traj-play').textContent === 'play', null, { timeout: 6000 });
  assert.equal(await page.locator('#traj-time').textContent(), '2.00 / 2.00 s');
  mock.send({ type: 'trajectory', joints_rad: [a, b], times_s: [0, 2], check: { result: 'free', min_clearance_m: 0.0423 } });
  await page.waitForFunction(() => /collision-free, min clearance 42\.3 mm/.test(document.getElementById('traj-verdict').textContent));
});

test('job events show phase and progress, and a prompt is answered over REST', async () => {
  mock.send({ type: 'job_event', job_id: 7, kind: 'autodock', state: 'running', phase: 'approach', message: 'moving under the site', progress: 0.42, prompt: { id: 'p1', text: 'Insert the pegs?', choices: ['confirm', 'cancel'] } });
  await page.waitForFunction(() => document.getElementById('job-progress')?.textContent === '42%');
  assert.equal(await page.locator('#job-phase').textContent(), 'approach');
  assert.ok(await page.locator('#cmd-autodock').isDisabled(), 'no new command while a job runs');
  await page.locator('#prompt button[data-answer="confirm"]').click();
  await page.waitForFunction(() => document.getElementById('prompt').hidden);
  assert.deepEqual(mock.state.answers.at(-1), { job: '7', accept: true });
  mock.send({ type: 'job_event', job_id: 7, kind: 'autodock', state: 'succeeded', phase: 'docked', message: 'docked at R8C45', progress: 1, prompt: null });
  await page.waitForFunction(() => document.getElementById('job-progress')?.textContent === '100%');
  await page.waitForFunction(() => [...document.querySelectorAll('.toast')].some((t) => /autodock succeeded/.test(t.textContent)));
});

test('commands go to POST /api/v1/jobs with the bearer token', async () => {
  await page.locator('#cmd-calibrate').click();
  await page.waitForFunction(() => [...document.querySelectorAll('.toast')].some((t) => /calibrate started/.test(t.textContent)));
  const job = mock.state.jobs.at(-1);
  assert.equal(job.kind, 'calibrate');
  assert.equal(job.auth, 'Bearer secret-token-1234');
});

test('the job history lists the fields the server sends for each job', async () => {
  await page.locator('#history-panel > summary').click();
  await page.waitForSelector('#jobs table');
  const heads = await page.locator('#jobs th').allTextContents();
  assert.deepEqual(heads, ['id', 'kind', 'state', 'submitted by', 'created (UTC)', 'finished (UTC)', 'reason']);
  const cells = await page.locator('#jobs tbody tr').first().locator('td').allTextContents();
  const job = mock.state.jobs.at(-1);
  assert.deepEqual(cells.slice(0, 4), [String(job.id), 'calibrate', 'queued', 'mock']);
  assert.match(cells[4], /^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d$/);
  assert.equal(cells[5], '—', 'not finished');
  await page.locator('#history-panel > summary').click();
});

test('e-stop and lease messages show the latch and the lease holder live', async () => {
  await page.waitForFunction(() => document.getElementById('lease')?.textContent === 'control: free');
  mock.send({ type: 'estop', latched: true, by: 'admin' });
  await page.waitForFunction(() => document.getElementById('estop-latch')?.hidden === false);
  assert.equal(await page.locator('#estop-latch').textContent(), 'E-STOP latched by admin');
  assert.ok(await page.locator('#estop-reset').isEnabled(), 'an operator can reset it');
  assert.equal((await state()).estopLatched, true);
  mock.send({ type: 'estop', latched: false, by: 'admin' });
  await page.waitForFunction(() => document.getElementById('estop-latch')?.hidden && document.getElementById('estop-reset')?.hidden);
  mock.send({ type: 'lease', event: 'acquire', by: 'bob', holder: 'bob' });
  await page.waitForFunction(() => document.getElementById('lease')?.textContent === 'control: bob');
  // The details come from GET /api/v1/lease, read again after the change.
  await page.waitForFunction(() => /held by bob \(operator\)/.test(document.getElementById('lease')?.title));
  assert.equal((await state()).leaseHolder, 'bob');
  mock.send({ type: 'lease', event: 'release', by: 'bob', holder: null });
  await page.waitForFunction(() => document.getElementById('lease')?.textContent === 'control: free');
});

test('an interrupted job is finished, and values show as text, never as markup', async () => {
  const markup = '<img src=x id=injected onerror="window.injected=1">';
  mock.send({ type: 'job_event', job_id: 9, kind: 'move', state: 'running', phase: 'motion', message: markup, progress: 0.5, prompt: null, data: {} });
  await page.waitForFunction(() => document.getElementById('job-progress')?.textContent === '50%');
  assert.ok(await page.locator('#job-cancel').isVisible(), 'a running job can be cancelled');
  assert.ok(await page.locator('#cmd-calibrate').isDisabled(), 'no new command while a job runs');
  assert.match(await page.locator('#job').textContent(), /<img src=x id=injected/);
  assert.equal(await page.locator('#injected').count(), 0, 'the message was not parsed as HTML');
  mock.send({ type: 'job_event', job_id: 9, kind: 'move', state: 'interrupted', phase: 'finished', message: 'the server stopped while it ran', progress: null, data: {} });
  await page.waitForFunction(() => document.getElementById('job-cancel') === null);
  assert.ok(await page.locator('#cmd-calibrate').isEnabled(), 'an interrupted job is over: commands are back');
  await page.waitForFunction(() => [...document.querySelectorAll('.toast')].some((t) => /move interrupted: the server stopped while it ran/.test(t.textContent)));
  assert.equal(await page.evaluate(() => window.injected ?? null), null);
});

test('invalid docking picks are explained and dock stays disabled', async () => {
  await page.locator('#pick-clear').click();
  assert.match(await page.locator('#picks').textContent(), /pick 4 holes, one per peg \(0 picked\)/);
  assert.ok(await page.locator('#cmd-dock').isDisabled());
  await page.locator('#pick-site').click();
  assert.match(await page.locator('#picks').textContent(), /R8C45, R8C49, R12C45, R12C49 ✓ valid/);
  assert.ok(await page.locator('#cmd-dock').isEnabled());
});

test('E-STOP refused with 403 shows the server\'s message and turns the console read-only', async () => {
  await page.locator('#estop').click();
  await page.waitForFunction(() => [...document.querySelectorAll('.toast')].some((t) => /mock: this token is read-only/.test(t.textContent)));
  assert.equal(mock.state.estops, 1);
  assert.ok(await page.locator('#readonly').isVisible(), 'read-only badge');
  for (const id of ['#cmd-calibrate', '#cmd-autodock', '#cmd-dock', '#cmd-undock', '#cmd-move']) {
    assert.ok(await page.locator(id).isDisabled(), `${id} disabled when read-only`);
  }
  // The e-stop itself stays clickable for everyone: the server decides.
  assert.ok(await page.locator('#estop').isEnabled());
});

test('the page resynchronises from a new snapshot after the stream drops', async () => {
  const before = await state();
  const port = new URL(mock.url).port;
  await mock.close();
  await page.waitForFunction(() => window.tubedock.state().connection === 'reconnecting', null, { timeout: 10000 });
  mock = await startMock({ port: Number(port), truth: true });
  await page.waitForFunction((n) => window.tubedock.state().syncs > n && window.tubedock.state().connection === 'live', before.syncs, { timeout: 20000 });
  assert.deepEqual(mock.state.firstMessages[0], { type: 'auth', token: 'secret-token-1234' });
});

test('after a resync, a job left unfinished is read back over REST', async () => {
  mock.send({ type: 'job_event', job_id: 41, kind: 'autodock', state: 'running', phase: 'approach', message: 'moving', progress: 0.3, prompt: null, data: {} });
  await page.waitForFunction(() => window.tubedock.state().job?.job_id === 41);
  const before = await state();
  const port = new URL(mock.url).port;
  await mock.close();
  await page.waitForFunction(() => window.tubedock.state().connection === 'reconnecting', null, { timeout: 10000 });
  // The job ended while the page was away; the new snapshot does not carry it.
  const ended = jobRow(41, 'autodock', {}, {
    state: 'failed', reason: 'stopped: e-stop latched by admin', finished: new Date().toISOString(),
    events: [{ id: 9, time: new Date().toISOString(), phase: 'finished', message: 'stopped: e-stop latched by admin', data: { progress: 1 } }],
  });
  mock = await startMock({ port: Number(port), truth: true, jobs: [ended] });
  await page.waitForFunction((n) => window.tubedock.state().syncs > n && window.tubedock.state().connection === 'live', before.syncs, { timeout: 20000 });
  await page.waitForFunction(() => window.tubedock.state().job?.state === 'failed', null, { timeout: 5000 });
  assert.equal(await page.locator('#job-phase').textContent(), 'finished');
  assert.match(await page.locator('#job').textContent(), /stopped: e-stop latched by admin/);
});

test('no uncaught errors on the page', () => {
  assert.deepEqual(errors.filter((e) => /uncaught/.test(e.text)), []);
});

/** A w×h mid-grey 8-bit RGB PNG. */
function grayPng(w, h) {
  const crcTable = Array.from({ length: 256 }, (_, n) => {
    let c = n;
    for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
    return c >>> 0;
  });
  const crc = (buf) => {
    let c = 0xffffffff;
    for (const b of buf) c = crcTable[(c ^ b) & 255] ^ (c >>> 8);
    return (c ^ 0xffffffff) >>> 0;
  };
  const chunk = (type, data) => {
    const len = Buffer.alloc(4);
    len.writeUInt32BE(data.length);
    const td = Buffer.concat([Buffer.from(type, 'latin1'), data]);
    const c = Buffer.alloc(4);
    c.writeUInt32BE(crc(td));
    return Buffer.concat([len, td, c]);
  };
  const ihdr = Buffer.alloc(13);
  ihdr.writeUInt32BE(w, 0);
  ihdr.writeUInt32BE(h, 4);
  ihdr.set([8, 2, 0, 0, 0], 8);
  const raw = Buffer.alloc(h * (w * 3 + 1), 128);
  for (let y = 0; y < h; y++) raw[y * (w * 3 + 1)] = 0;
  return Buffer.concat([Buffer.from([0x89, 0x50, 0x4e, 0x47, 0x0d, 0x0a, 0x1a, 0x0a]), chunk('IHDR', ihdr), chunk('IDAT', zlib.deflateSync(raw)), chunk('IEND', Buffer.alloc(0))]);
}
