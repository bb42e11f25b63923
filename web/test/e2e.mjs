// Browser tests of the viewer against the real server: `TUBEDOCK_BIN serve` on a free port
// (default /work/main/target/debug/tubedock relative to the repo: target/debug/tubedock), driven
// in Debian's headless Chromium by playwright-core. Run: node --test test/e2e.mjs (web/test.sh).
// Artifacts: test-artifacts/viewer.png and test-artifacts/frame-times.json at the repo root.
import { test, before, after } from 'node:test';
import assert from 'node:assert/strict';
import fs from 'node:fs';
import path from 'node:path';
import {
  ARTIFACTS, collectErrors, decodePng, hasRoute, launchBrowser, openViewer, pixelStats, sleep, startServer,
} from './lib.mjs';

const BACKGROUND_RGB = [0x16, 0x1b, 0x22]; // src/viewer.ts BACKGROUND
const SIM_ARGS = ['--sim-speed', '0.5'];
let server;
let browser;
let scene;
let streamServed;

before(async () => {
  fs.mkdirSync(ARTIFACTS, { recursive: true });
  // Simulated motion at half speed: the e-stop test's move then lasts about 3 s, time enough for
  // a click through headless Chromium's software WebGL to land mid-move.
  server = await startServer({ args: SIM_ARGS });
  const r = await fetch(new URL('api/v1/scene', server.base), { headers: { Authorization: `Bearer ${server.token}` } });
  assert.equal(r.status, 200, `GET /api/v1/scene answered ${r.status}: the viewer needs it`);
  scene = await r.json();
  streamServed = await hasRoute(server.url, 'api/v1/stream');
  browser = await launchBrowser();
});

after(async () => {
  await browser?.close();
  await server?.stop();
});

/** Console errors that are not the known absence of routes the server does not serve yet. */
function unexpected(errors) {
  return errors.filter((e) => streamServed || !/api\/v1\/stream/.test(`${e.text} ${e.url}`));
}

test('the page loads with every hole and no console errors', async () => {
  const page = await browser.context.newPage();
  const errors = collectErrors(page);
  await openViewer(page, server.url);
  await sleep(1500); // let the first frames, the stream attempt and the health watch run
  const st = await page.evaluate(() => window.tubedock.state());
  assert.equal(st.holes, scene.tubesheet.holes.row.length, 'one instance per hole');
  assert.ok(st.holes > 1000, `thousands of holes expected, the scene has ${st.holes}`);
  assert.match(st.connection, /^(live|scene-only)$/);
  assert.deepEqual(unexpected(errors), [], 'console errors');
  assert.equal(await page.locator('#estop').isVisible(), true, 'E-STOP always visible');
  await page.close();
});

test('the WebGL canvas is not blank', async () => {
  const page = await browser.context.newPage();
  await openViewer(page, server.url);
  await page.evaluate(() => window.tubedock.setView('overview'));
  await sleep(800);
  const shot = await page.locator('#view').screenshot();
  const stats = pixelStats(decodePng(shot), BACKGROUND_RGB);
  console.log(`canvas: ${(stats.nonBackground * 100).toFixed(1)}% non-background pixels, ${stats.distinctColours} distinct colours`);
  assert.ok(stats.nonBackground > 0.2, `only ${(stats.nonBackground * 100).toFixed(1)}% of the canvas is drawn`);
  assert.ok(stats.distinctColours >= 12, `only ${stats.distinctColours} distinct colours`);
  await page.screenshot({ path: path.join(ARTIFACTS, 'viewer.png') });
  await page.close();
});

test('clicking a hole shows its row and column', async () => {
  const page = await browser.context.newPage();
  await openViewer(page, server.url);
  const h = scene.tubesheet.holes;
  // Holes away from the docking site (where a docked end effector would hide them from below),
  // each seen from 0.3 m below; then its neighbour one pitch away in the same view.
  const mid = Math.floor(h.row.length / 2);
  const picks = [0, mid, h.row.length - 1].map((i) => ({ row: h.row[i], col: h.col[i] }));
  for (const { row, col } of picks) {
    assert.ok(await page.evaluate(([r, c]) => window.tubedock.viewHole(r, c, 0.3), [row, col]));
    await sleep(300);
    for (const [r, c] of [[row, col], [row, col + 1], [row, col - 1]]) {
      const at = await page.evaluate(([r, c]) => window.tubedock.holeScreen(r, c), [r, c]);
      if (!at) continue; // no such neighbour at the edge of the sheet
      await page.mouse.click(at.x, at.y);
      await page.waitForFunction((name) => document.getElementById('hole-name')?.textContent === name, `R${r}C${c}`, { timeout: 3000 });
      await checkHistoryShown(page, r, c);
    }
  }
  // A failing history request is shown in the panel, with the server's message.
  await page.route('**/api/v1/model/holes/**', (route) =>
    route.fulfill({ status: 503, contentType: 'application/json', body: JSON.stringify({ error: { code: 'unavailable', message: 'store busy (test)' } }) }));
  const { row, col } = picks[1];
  await page.evaluate(([r, c]) => window.tubedock.selectHole(r, c + 2), [row, col]);
  await page.waitForSelector('#hole-history-error', { timeout: 3000 });
  assert.match(await page.locator('#hole-history-error').textContent(), /store busy \(test\) \(503\)/);
  await page.close();
});

/** The hole panel lists exactly the versions the server names for R<row>C<col> (or says none). */
async function checkHistoryShown(page, row, col) {
  const r = await fetch(new URL(`api/v1/model/holes/${row}/${col}`, server.base), { headers: { Authorization: `Bearer ${server.token}` } });
  assert.equal(r.status, 200, `GET model/holes/${row}/${col}`);
  const { history } = await r.json();
  const shown = await page.waitForFunction(() => {
    const el = document.getElementById('hole-history');
    if (!el || /loading/.test(el.textContent)) return null;
    return { versions: [...el.querySelectorAll('li[data-version]')].map((li) => Number(li.dataset.version)), text: el.textContent };
  }, null, { timeout: 5000 }).then((h) => h.jsonValue());
  assert.deepEqual(shown.versions, history.map((h) => h.version), `R${row}C${col} history shown: ${shown.text}`);
  if (!history.length) assert.match(shown.text, /unchanged since the nominal model/);
  return history;
}

test('two clicks measure a distance', async () => {
  const page = await browser.context.newPage();
  await openViewer(page, server.url);
  const h = scene.tubesheet.holes;
  const i = Math.floor(h.row.length / 2);
  const [row, col] = [h.row[i], h.col[i]];
  await page.evaluate(([r, c]) => window.tubedock.viewHole(r, c, 0.4), [row, col]);
  await page.locator('#measure').check();
  await sleep(300);
  for (const c of [col, col + 2]) {
    const at = await page.evaluate(([r, c]) => window.tubedock.holeScreen(r, c), [row, c]);
    await page.mouse.click(at.x, at.y);
  }
  const expected = Math.hypot(h.x_m[i + 2] - h.x_m[i], h.y_m[i + 2] - h.y_m[i]) * 1000;
  const text = await page.locator('#measure-distance').textContent();
  assert.equal(text.split(' ')[0], expected.toFixed(1), `measured "${text}"`);
  await page.close();
});

test('frame time with the full tubesheet', async () => {
  const page = await browser.context.newPage();
  await openViewer(page, server.url);
  await page.evaluate(() => window.tubedock.setView('overview'));
  await sleep(500);
  const ft = await page.evaluate(() => window.tubedock.measureFrames(2000));
  const holes = scene.tubesheet.holes.row.length;
  const line = `frame time (${holes} holes, 1400x850, headless Chromium + SwiftShader): median ${ft.median_ms.toFixed(1)} ms, p95 ${ft.p95_ms.toFixed(1)} ms over ${ft.frames} frames (render() CPU ${ft.mean_render_cpu_ms.toFixed(1)} ms)`;
  console.log(line);
  fs.writeFileSync(path.join(ARTIFACTS, 'frame-times.json'), JSON.stringify({ holes, ...ft, note: line }, null, 2) + '\n');
  assert.ok(ft.frames >= 5, 'the render loop ran');
  await page.close();
});

test('the page reconnects and resynchronises after the server restarts', async () => {
  const page = await browser.context.newPage();
  await openViewer(page, server.url);
  const before = await page.evaluate(() => window.tubedock.state());
  const port = server.port;
  await server.stop();
  await page.waitForFunction(() => window.tubedock.state().connection === 'reconnecting', null, { timeout: 15000 });
  assert.equal(await page.locator('#conn').textContent(), 'reconnecting…');
  server = await startServer({ port, db: server.db, token: server.token, args: SIM_ARGS });
  await page.waitForFunction(
    (n) => {
      const s = window.tubedock.state();
      return s.syncs > n && (s.connection === 'live' || s.connection === 'scene-only');
    },
    before.syncs,
    { timeout: 30000 },
  );
  const st = await page.evaluate(() => window.tubedock.state());
  assert.equal(st.holes, scene.tubesheet.holes.row.length);
  assert.match(await page.locator('#conn').textContent(), /^live/);
  await page.close();
});

test('the e-stop latch and the lease holder follow the server live', async () => {
  const page = await browser.context.newPage();
  const errors = collectErrors(page);
  await openViewer(page, server.url);
  const headers = { authorization: `Bearer ${server.token}` };
  const call = async (method, route) => {
    const r = await fetch(new URL(route, server.base), { method, headers });
    const text = await r.text();
    assert.equal(r.status, 200, `${method} ${route}: ${text}`);
    return JSON.parse(text);
  };
  const text = (id) => page.evaluate((id) => document.getElementById(id).textContent, id);
  await page.waitForFunction(() => document.getElementById('lease')?.textContent === 'control: free', null, { timeout: 10000 });
  try {
    // Over REST, as another console of the same token would: the page hears it on the stream.
    const { holder } = await call('POST', 'api/v1/lease');
    await page.waitForFunction((n) => document.getElementById('lease')?.textContent === `control: ${n}`, holder.name, { timeout: 5000 });
    await call('POST', 'api/v1/estop');
    await page.waitForFunction(() => document.getElementById('estop-latch')?.hidden === false, null, { timeout: 5000 });
    assert.equal(await text('estop-latch'), `E-STOP latched by ${holder.name}`);
    assert.ok(await page.locator('#estop-reset').isVisible(), 'reset offered while latched');
    await call('DELETE', 'api/v1/estop');
    await page.waitForFunction(() => document.getElementById('estop-latch')?.hidden, null, { timeout: 5000 });
    await call('DELETE', 'api/v1/lease');
    await page.waitForFunction(() => document.getElementById('lease')?.textContent === 'control: free', null, { timeout: 5000 });
  } finally {
    // Whatever failed, the tests after this one start with the latch clear and the lease free.
    for (const route of ['api/v1/estop', 'api/v1/lease']) {
      await fetch(new URL(route, server.base), { method: 'DELETE', headers }).then((r) => r.arrayBuffer());
    }
  }
  assert.deepEqual(unexpected(errors), [], 'console errors');
  await page.close();
});

// ---- the server's jobs (docking procedures, REST jobs and e-stop) -----------------------------

/** Runs a console command to its end, answering its prompts with "confirm"; returns the last
 * state and the phases seen. */
async function runCommand(page, id) {
  const before = await page.evaluate(() => window.tubedock.state().job?.job_id ?? null);
  await page.locator(id).click({ force: true });
  await page.waitForFunction((b) => (window.tubedock.state().job?.job_id ?? null) !== b, before, { timeout: 30000 });
  const seen = new Set();
  const deadline = Date.now() + 10 * 60 * 1000;
  let st;
  for (;;) {
    st = await page.evaluate(() => window.tubedock.state());
    if (st.job?.phase) seen.add(st.job.phase);
    if (st.job && /^(succeeded|failed|cancelled|aborted)$/.test(st.job.state)) break;
    if (st.job?.prompt && st.job.state === 'waiting_for_operator') {
      await page.locator('#prompt button[data-answer="confirm"]').click({ force: true }).catch(() => {});
    }
    if (process.env.E2E_TRACE) console.log(id, st.job?.state, st.job?.phase, st.job?.message?.slice(0, 80));
    assert.ok(Date.now() < deadline, `${id} did not finish in 10 minutes`);
    await sleep(300);
  }
  return { st, seen };
}

test('e-stop from the page stops a move', async () => {
  const page = await browser.context.newPage();
  await openViewer(page, server.url);
  // A long move (about 3 s at half speed): joint 1 to the far side.
  await page.locator('#move-current').click();
  await page.locator('#move-form input').first().fill('60');
  await page.locator('#cmd-move').click();
  // Press e-stop once the arm is moving (after the collision check), well before the end.
  await page.waitForFunction(() => window.tubedock.state().job?.phase === 'motion', null, { timeout: 30000 });
  // force: Playwright's actionability wait (a stable element) takes over a second while
  // software WebGL keeps the page busy; an operator's click is not delayed like that.
  await page.locator('#estop').click({ force: true });
  await page.waitForFunction(() => /^(failed|aborted|cancelled)$/.test(window.tubedock.state().job?.state ?? ''), null, { timeout: 10000 })
    .catch(async (e) => {
      console.log('job after e-stop:', JSON.stringify(await page.evaluate(() => window.tubedock.state().job)));
      throw e;
    });
  const a = await page.evaluate(() => window.tubedock.state().joints);
  await sleep(1000);
  const b = await page.evaluate(() => window.tubedock.state().joints);
  assert.ok(a.every((q, j) => Math.abs(q - b[j]) < 1e-3), 'the arm stays stopped after e-stop');
  assert.ok(Math.abs(b[0] - Math.PI / 3) > 0.05, 'the move did not complete');
  // Reset the latch for the tests after this one (the lease holder's token, as the page's).
  const r = await fetch(new URL('/api/v1/estop', server.base), { method: 'DELETE', headers: { authorization: `Bearer ${server.token}` } });
  assert.equal(r.status, 200, await r.text());
  await page.close();
});

// After the e-stop test: a move right after this sequence was once seen to finish before the
// e-stop click landed (left open; see the closing note).
test('calibrate (prompts answered on the page), autodock and undock from the console', async () => {
  const page = await browser.context.newPage();
  const errors = collectErrors(page);
  await openViewer(page, server.url);
  const cal = await runCommand(page, '#cmd-calibrate');
  assert.equal(cal.st.job.state, 'succeeded', `calibrate ended ${cal.st.job.state}: ${cal.st.job.message}`);
  const start = await page.evaluate(() => window.tubedock.state().joints);
  const { st, seen } = await runCommand(page, '#cmd-autodock');
  assert.equal(st.job.state, 'succeeded', `autodock ended ${st.job.state}: ${st.job.message}`);
  assert.ok(seen.size >= 2, `progress shown through phases: ${[...seen].join(', ')}`);
  assert.ok(st.joints.some((q, j) => Math.abs(q - start[j]) > 0.01), 'the arm\'s joints changed');
  // The holes the autodock measured now have a history, and the hole panel lists it.
  const vr = await fetch(new URL('api/v1/model/versions?limit=100', server.base), { headers: { Authorization: `Bearer ${server.token}` } });
  assert.equal(vr.status, 200, 'GET model/versions');
  const measured = (await vr.json()).versions.flatMap((v) => v.details?.updates ?? []).map((u) => u.hole).filter(Boolean);
  assert.ok(measured.length > 0, 'the autodock updated some holes');
  assert.ok(await page.evaluate(({ row, col }) => window.tubedock.selectHole(row, col), measured[0]));
  const hist = await checkHistoryShown(page, measured[0].row, measured[0].col);
  assert.ok(hist.length >= 1, `R${measured[0].row}C${measured[0].col}: a history of at least one version`);
  await page.evaluate(() => window.tubedock.setView('below'));
  await sleep(500);
  await page.screenshot({ path: path.join(ARTIFACTS, 'docked.png') });
  // Back out, so that the tests after this one start with the pegs clear of the holes.
  const un = await runCommand(page, '#cmd-undock');
  assert.equal(un.st.job.state, 'succeeded', `undock ended ${un.st.job.state}: ${un.st.job.message}`);
  // And home (over REST with the same token, which holds the lease through this page's stream).
  const headers = { authorization: `Bearer ${server.token}`, 'content-type': 'application/json' };
  const r = await fetch(new URL("/api/v1/jobs", server.base), { method: 'POST', headers, body: JSON.stringify({ kind: 'move', params: { joints_deg: [0, -30, 60, 0, 60, 0] } }) });
  const text = await r.text();
  assert.equal(r.status, 202, text);
  const { id } = JSON.parse(text);
  for (let i = 0; ; i++) {
    const job = await (await fetch(new URL(`/api/v1/jobs/${id}`, server.base), { headers })).json();
    if (!['queued', 'running'].includes(job.state)) {
      assert.equal(job.state, 'succeeded', JSON.stringify(job));
      break;
    }
    assert.ok(i < 600, 'the move home did not finish');
    await sleep(200);
  }
  assert.deepEqual(errors, []);
  await page.close();
});
