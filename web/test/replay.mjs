// Browser tests of the replay bar: a short run recorded by a real `tubedock serve` (a `move` job
// on a fresh temporary data folder, then the server stopped so the file is closed), replayed by
// `tubedock replay FILE --paused`, watched in Debian's headless Chromium. Checks the bar, the
// timeline's job phases, that pause/seek/play move the position and the arm's joints with it,
// and that nothing can be commanded; then the same file opened from a running server (the
// Recordings panel, a replay session) and back to live. Run: node --test test/replay.mjs
// (web/test.sh).
import { test, before, after } from 'node:test';
import assert from 'node:assert/strict';
import fs from 'node:fs';
import path from 'node:path';
import { collectErrors, launchBrowser, openViewer, runJob, sleep, startReplay, startServer } from './lib.mjs';

const TARGET_DEG = [40, -30, 60, 0, 60, 0];
const RAD = Math.PI / 180;
let replay;
let browser;
let file;
let recorded; // { db, token } of the run that recorded the file

before(async () => {
  const live = await startServer();
  let job;
  try {
    // From home, so that the recording starts still and then moves joint 1 by 40°.
    job = await runJob(live.base, live.token, 'move', { joints_deg: TARGET_DEG });
  } finally {
    await live.stop();
  }
  assert.equal(job.state, 'succeeded', JSON.stringify(job));
  recorded = { db: live.db, token: live.token };
  const dir = path.join(path.dirname(live.db), 'recordings');
  const files = fs.readdirSync(dir).filter((f) => f.endsWith('.mcap'));
  assert.equal(files.length, 1, `one recording in ${dir}: ${files.join(', ')}`);
  file = path.join(dir, files[0]);
  replay = await startReplay(file, { args: ['--paused'] });
  browser = await launchBrowser();
});

after(async () => {
  await browser?.close();
  await replay?.stop();
});

const state = (page) => page.evaluate(() => window.tubedock.state());

/** Waits until the page's replay status satisfies `pred(status, arg)`, polled from here every
 * 25 ms (not compiled in the page: the page's Content-Security-Policy forbids eval there). */
async function waitStatus(page, pred, arg, timeout = 10000) {
  const deadline = Date.now() + timeout;
  for (;;) {
    const s = (await state(page)).replayStatus;
    if (s && pred(s, arg)) return s;
    if (Date.now() > deadline) {
      throw new Error(`the replay status did not satisfy ${pred} within ${timeout} ms: ${JSON.stringify(s)?.slice(0, 300)}`);
    }
    await new Promise((r) => setTimeout(r, 25));
  }
}

/** Moves the seek slider to `t_ms` as a user's drag would end (input, then change). */
async function dragSeek(page, t_ms) {
  await page.locator('#replay-seek').evaluate((el, t) => {
    el.value = String(t);
    el.dispatchEvent(new Event('input', { bubbles: true }));
    el.dispatchEvent(new Event('change', { bubbles: true }));
  }, t_ms);
}

const jointsNear = (page, q, tol) =>
  page.waitForFunction(([q, tol]) => window.tubedock.state().joints.every((v, j) => Math.abs(v - q[j]) < tol), [q, tol], { timeout: 10000 });

test('the replay bar: phases, pause, seek and play move the position and the arm', async () => {
  const page = await browser.context.newPage();
  const errors = collectErrors(page);
  await openViewer(page, replay.url);
  // The bar, with the file's move job and its phases on the timeline.
  let s = await waitStatus(page, (s) => Array.isArray(s.jobs));
  assert.equal((await state(page)).replay, true);
  assert.equal(await page.locator('#replay-bar').isVisible(), true, 'the replay bar is shown');
  assert.equal(s.playing, false, 'started paused (--paused)');
  assert.equal(s.position_ms, s.start_ms);
  assert.equal(s.jobs.length, 1);
  assert.equal(s.jobs[0].kind, 'move');
  const phases = await page.locator('#replay-phases .phase').evaluateAll((els) => els.map((e) => ({ phase: e.dataset.phase, t: Number(e.dataset.t) })));
  assert.deepEqual(phases.map((p) => p.phase), [...new Set(s.jobs[0].events.map((e) => e.phase))], 'one segment per phase');
  assert.ok(phases.some((p) => p.phase === 'motion'), `phases shown: ${phases.map((p) => p.phase).join(', ')}`);
  assert.match(await page.locator('#replay-time').textContent(), /^0:00\.0 \/ \d+:\d\d\.\d · \d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC$/);

  // Seek to the end with the slider: the arm is where the move took it.
  await dragSeek(page, s.end_ms);
  s = await waitStatus(page, (s, end) => s.position_ms === end, s.end_ms);
  await jointsNear(page, TARGET_DEG.map((d) => d * RAD), 2e-3);
  const shownEnd = await page.locator('#replay-time').textContent();
  assert.ok(shownEnd.startsWith(`${shownEnd.split(' / ')[1].split(' ·')[0]} /`), `at the end: ${shownEnd}`);

  // Click the motion phase on the timeline: back to where the arm starts moving (home).
  const motion = phases.find((p) => p.phase === 'motion');
  await page.locator('#replay-phases .phase[data-phase="motion"]').click({ force: true });
  s = await waitStatus(page, (s, t) => s.position_ms === t, motion.t);
  // The seek's snapshot reaches the page on the stream, after the status has changed.
  await page
    .waitForFunction(() => Math.abs(window.tubedock.state().joints[0]) < 0.05, null, { timeout: 10000 })
    .catch(() => {});
  const atMotion = (await state(page)).joints;
  assert.ok(Math.abs(atMotion[0]) < 0.05, `joint 1 near home at the motion's start: ${atMotion[0]}`);

  // Play at 0.1× (the 1 s move then lasts 10 s): the position advances and the joints follow the recording.
  await page.locator('#replay-speed').selectOption('0.1');
  s = await waitStatus(page, (s) => s.speed === 0.1);
  await page.locator('#replay-play').click({ force: true });
  s = await waitStatus(page, (s, t) => s.playing && s.position_ms > t, motion.t);
  await page.waitForFunction((q0) => window.tubedock.state().joints[0] > q0 + 0.05, atMotion[0], { timeout: 10000 });
  // Pause: the position and the joints stop.
  await page.locator('#replay-play').click({ force: true });
  s = await waitStatus(page, (s) => !s.playing);
  const paused = await state(page);
  await sleep(800);
  const later = await state(page);
  assert.equal(later.replayStatus.position_ms, paused.replayStatus.position_ms, 'paused: the position stays');
  assert.deepEqual(later.joints, paused.joints, 'paused: the arm stays');
  assert.ok(paused.joints[0] < TARGET_DEG[0] * RAD - 0.01, 'paused before the end of the move');
  assert.deepEqual(errors, [], 'console errors');
  await page.close();
});

test('in replay nothing can be commanded: the console is off and the server refuses', async () => {
  const page = await browser.context.newPage();
  await openViewer(page, replay.url);
  await page.waitForFunction(() => window.tubedock.state().replay === true, null, { timeout: 10000 });
  for (const id of ['#cmd-calibrate', '#cmd-autodock', '#cmd-dock', '#cmd-undock', '#cmd-move', '#pick-mode', '#move-current']) {
    assert.equal(await page.locator(id).isVisible(), false, `${id} hidden in replay`);
  }
  assert.equal(await page.locator('#replay-console-note').isVisible(), true);
  assert.equal(await page.locator('#estop').isDisabled(), true, 'E-STOP off: there is no arm to stop');
  // Whatever the page shows, the server refuses commands (the replay's own viewer token).
  const headers = { authorization: `Bearer ${replay.token}`, 'content-type': 'application/json' };
  for (const [route, body] of [['api/v1/jobs', { kind: 'move', params: { joints_deg: TARGET_DEG } }], ['api/v1/estop', {}]]) {
    const r = await fetch(new URL(route, replay.base), { method: 'POST', headers, body: JSON.stringify(body) });
    assert.equal(r.status, 409, `POST ${route}: ${r.status}`);
    assert.match((await r.json()).error.message, /replays a recording/);
  }
  // A control request out of range is refused with a reason.
  const r = await fetch(new URL('api/v1/replay', replay.base), { method: 'POST', headers, body: JSON.stringify({ action: 'speed', speed: 50 }) });
  assert.equal(r.status, 422);
  await page.close();
});

test('a running server opens a recording for replay in the viewer, and goes back to live', async () => {
  // The recording's own server again (same database: the recording is closed and listed).
  const live = await startServer({ db: recorded.db, token: recorded.token });
  const page = await browser.context.newPage();
  const errors = collectErrors(page);
  try {
    await openViewer(page, live.url);
    await page.waitForFunction(() => window.tubedock.state().modeKnown, null, { timeout: 10000 });
    const home = (await state(page)).joints;
    assert.equal((await state(page)).replay, false);
    assert.equal(await page.locator('#replay-bar').isVisible(), false, 'no replay bar when live');
    await page.locator('#recordings-panel > summary').click();
    const button = page.locator('#recordings button[data-recording]:not([disabled])');
    await button.first().waitFor({ timeout: 10000 });
    assert.equal(await button.count(), 1, 'one closed recording (this run\'s own is still open)');
    assert.equal(await page.locator('#recordings button[data-recording][disabled]').count(), 1, 'the open one cannot be replayed yet');
    await button.first().click({ force: true });
    let s = await waitStatus(page, (s) => Array.isArray(s.jobs) && s.jobs.length === 1);
    const st = await state(page);
    assert.ok(st.session && st.replay, `a replay session: ${JSON.stringify(st.session)}`);
    assert.equal(await page.locator('#replay-bar').isVisible(), true);
    assert.equal(await page.locator('#replay-exit').isVisible(), true, 'a way back to live');
    assert.equal(await page.locator('#cmd-move').isVisible(), false, 'commands hidden while replaying');
    assert.equal(await page.locator('#estop').isDisabled(), true);
    // The session's stream drives the arm: seek to the end, the arm is where the move took it.
    await page.waitForFunction(() => window.tubedock.state().connection === 'live', null, { timeout: 10000 });
    await dragSeek(page, s.end_ms);
    s = await waitStatus(page, (s, end) => s.position_ms === end, s.end_ms);
    await jointsNear(page, TARGET_DEG.map((d) => d * RAD), 2e-3);
    // The live arm did not move (the session moves nothing).
    const headers = { authorization: `Bearer ${live.token}` };
    const liveScene = await (await fetch(new URL('api/v1/scene', live.base), { headers })).json();
    assert.deepEqual(liveScene.arm.joints_rad, home, 'the live arm stays where it was');
    // Back to live: the session ends, the page resynchronises on the live cell.
    await page.locator('#replay-exit').click({ force: true });
    await page.waitForFunction(() => !window.tubedock.state().replay && window.tubedock.state().session === null, null, { timeout: 10000 });
    await jointsNear(page, home, 1e-6);
    assert.equal(await page.locator('#cmd-move').isVisible(), true, 'commands back when live');
    assert.equal(await page.locator('#replay-bar').isVisible(), false);
    assert.equal(await page.locator('#estop').isDisabled(), false);
    const gone = await fetch(new URL(`api/v1/replays/${st.session.id}`, live.base), { headers });
    assert.equal(gone.status, 404, 'the session ended');
    assert.deepEqual(errors, [], 'console errors');
  } finally {
    await page.close();
    await live.stop();
  }
});
