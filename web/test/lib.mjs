// Shared by the browser tests: start and stop the server, launch Debian's Chromium through
// playwright-core (no browser download), read PNG screenshots, collect console errors.
import { spawn } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import zlib from 'node:zlib';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';

const here = path.dirname(fileURLToPath(import.meta.url));
export const REPO = path.resolve(here, '../..');
export const ARTIFACTS = path.join(REPO, 'test-artifacts');
export const MOCK = path.join(here, 'mock-server.mjs');
export const CHROMIUM = process.env.CHROMIUM_BIN ?? '/usr/bin/chromium';
export const CHROMIUM_ARGS = [
  '--headless',
  '--no-sandbox',
  '--disable-gpu',
  '--enable-unsafe-swiftshader',
  '--disable-background-networking',
  '--disable-component-update',
  '--disable-sync',
  '--no-first-run',
];

/**
 * Starts `BIN serve --addr 127.0.0.1:PORT --db DB` (BIN: TUBEDOCK_BIN, default the debug build;
 * a path ending in .mjs runs under node, e.g. test/mock-server.mjs) and waits for the line
 * "tubedock serving on http://...". Returns { url (with `#token=` when a token is known),
 * base, token, port, stop() } (stop sends SIGTERM). A first start prints the admin token;
 * pass `token` to reuse it when restarting on the same database.
 */
export async function startServer({ bin = process.env.TUBEDOCK_BIN ?? path.join(REPO, 'target/debug/tubedock'), port = 0, db, args = [], token } = {}) {
  const dir = db ? path.dirname(db) : fs.mkdtempSync(path.join(os.tmpdir(), 'tubedock-e2e-'));
  db ??= path.join(dir, 't.db');
  const serveArgs = ['serve', '--addr', `127.0.0.1:${port}`, '--db', db, ...args];
  const child = bin.endsWith('.mjs')
    ? spawn(process.execPath, [bin, ...serveArgs], { stdio: ['ignore', 'pipe', 'pipe'] })
    : spawn(bin, serveArgs, { stdio: ['ignore', 'pipe', 'pipe'], env: { RUST_LOG: 'warn', ...process.env } });
  let stderr = '';
  child.stderr.on('data', (d) => (stderr = (stderr + d).slice(-4000)));
  const url = await new Promise((resolve, reject) => {
    let out = '';
    const timer = setTimeout(() => reject(new Error(`server did not print its URL in 60 s; stderr:\n${stderr}`)), 60000);
    child.stdout.on('data', (d) => {
      out += d;
      const m = /tubedock serving on (http:\/\/\S+?)\/?(\s|$)/.exec(out);
      if (m) {
        clearTimeout(timer);
        // A first start on an empty database prints its admin token before the URL.
        const t = /admin token \(shown once[^:]*: (tdk_[0-9a-f]+)/.exec(out);
        token = t ? t[1] : token;
        resolve(`${m[1]}/`);
      }
    });
    child.on('exit', (code) => {
      clearTimeout(timer);
      reject(new Error(`server exited (${code}) before serving; stderr:\n${stderr}`));
    });
  });
  child.stdout.resume();
  const exited = new Promise((r) => child.on('exit', r));
  return {
    // The console's sign-in link: the token travels in the fragment, never to the server.
    url: token ? `${url}#token=${token}` : url,
    base: url,
    token,
    db,
    port: Number(new URL(url).port),
    stderr: () => stderr,
    stop: async () => {
      if (child.exitCode === null) child.kill('SIGTERM');
      const t = setTimeout(() => child.kill('SIGKILL'), 10000);
      await exited;
      clearTimeout(t);
    },
  };
}

/** A fresh Chromium profile each time (launchPersistentContext makes it the --user-data-dir). */
export async function launchBrowser(viewport = { width: 1400, height: 850 }) {
  const dir = fs.mkdtempSync(path.join(os.tmpdir(), 'tubedock-chromium-'));
  const context = await chromium.launchPersistentContext(dir, {
    executablePath: CHROMIUM,
    headless: true,
    args: CHROMIUM_ARGS,
    viewport,
  });
  const page = context.pages()[0] ?? (await context.newPage());
  return {
    context,
    page,
    close: async () => {
      await context.close();
      fs.rmSync(dir, { recursive: true, force: true });
    },
  };
}

/** Console errors and uncaught exceptions of a page, as strings. */
export function collectErrors(page) {
  const errors = [];
  page.on('console', (m) => {
    if (m.type() === 'error') errors.push({ text: m.text(), url: m.location()?.url ?? '' });
  });
  page.on('pageerror', (e) => errors.push({ text: `uncaught: ${e.message}`, url: '' }));
  return errors;
}

export async function openViewer(page, url) {
  await page.goto(url);
  await page.waitForFunction(() => window.tubedock?.ready === true, null, { timeout: 30000 });
}

/** Decodes an 8-bit RGB/RGBA, non-interlaced PNG (what Chromium's screenshots are). */
export function decodePng(buf) {
  if (buf.readUInt32BE(0) !== 0x89504e47) throw new Error('not a PNG');
  let off = 8;
  let width = 0, height = 0, colourType = 0;
  const idat = [];
  while (off < buf.length) {
    const len = buf.readUInt32BE(off);
    const type = buf.toString('latin1', off + 4, off + 8);
    const data = buf.subarray(off + 8, off + 8 + len);
    if (type === 'IHDR') {
      width = data.readUInt32BE(0);
      height = data.readUInt32BE(4);
      if (data[8] !== 8 || data[12] !== 0) throw new Error('only 8-bit non-interlaced PNGs');
      colourType = data[9];
    } else if (type === 'IDAT') idat.push(data);
    else if (type === 'IEND') break;
    off += 12 + len;
  }
  const bpp = colourType === 6 ? 4 : colourType === 2 ? 3 : 0;
  if (!bpp) throw new Error(`PNG colour type ${colourType} not handled`);
  const raw = zlib.inflateSync(Buffer.concat(idat));
  const stride = width * bpp;
  const px = Buffer.alloc(height * stride);
  for (let y = 0; y < height; y++) {
    const f = raw[y * (stride + 1)];
    const line = raw.subarray(y * (stride + 1) + 1, (y + 1) * (stride + 1));
    for (let x = 0; x < stride; x++) {
      const a = x >= bpp ? px[y * stride + x - bpp] : 0;
      const b = y > 0 ? px[(y - 1) * stride + x] : 0;
      const c = x >= bpp && y > 0 ? px[(y - 1) * stride + x - bpp] : 0;
      let v = line[x];
      if (f === 1) v += a;
      else if (f === 2) v += b;
      else if (f === 3) v += (a + b) >> 1;
      else if (f === 4) {
        const p = a + b - c;
        const pa = Math.abs(p - a), pb = Math.abs(p - b), pc = Math.abs(p - c);
        v += pa <= pb && pa <= pc ? a : pb <= pc ? b : c;
      }
      px[y * stride + x] = v & 255;
    }
  }
  return { width, height, bpp, px };
}

/** Share of pixels away from `bg` (RGB) and the number of distinct colours (4 bits/channel). */
export function pixelStats(png, bg) {
  let off = 0;
  const colours = new Set();
  const n = png.width * png.height;
  for (let i = 0; i < n; i++) {
    const r = png.px[i * png.bpp], g = png.px[i * png.bpp + 1], b = png.px[i * png.bpp + 2];
    if (Math.abs(r - bg[0]) + Math.abs(g - bg[1]) + Math.abs(b - bg[2]) > 24) off++;
    colours.add(((r >> 4) << 8) | ((g >> 4) << 4) | (b >> 4));
  }
  return { nonBackground: off / n, distinctColours: colours.size };
}

export const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

/** Whether the server answers a route (404 means "not there yet"). */
export async function hasRoute(url, route) {
  try {
    const r = await fetch(new URL(route, url));
    await r.arrayBuffer();
    return r.status !== 404;
  } catch {
    return false;
  }
}

/**
 * Starts `BIN replay FILE --addr 127.0.0.1:PORT ...args` and waits for its line "open the viewer:
 * http://ADDR/#token=T". Returns { url (with the token fragment), base, token, stop() }.
 */
export async function startReplay(file, { bin = process.env.TUBEDOCK_BIN ?? path.join(REPO, 'target/debug/tubedock'), args = [] } = {}) {
  const child = spawn(bin, ['replay', file, '--addr', '127.0.0.1:0', ...args], {
    stdio: ['ignore', 'pipe', 'pipe'],
    env: { RUST_LOG: 'warn', ...process.env },
  });
  let stderr = '';
  child.stderr.on('data', (d) => (stderr = (stderr + d).slice(-4000)));
  const found = await new Promise((resolve, reject) => {
    let out = '';
    const timer = setTimeout(() => reject(new Error(`replay did not print its URL in 60 s; stderr:\n${stderr}`)), 60000);
    child.stdout.on('data', (d) => {
      out += d;
      const m = /open the viewer: (http:\/\/\S+?)\/#token=(tdk_[0-9a-f]+)/.exec(out);
      if (m) {
        clearTimeout(timer);
        resolve({ base: `${m[1]}/`, token: m[2] });
      }
    });
    child.on('exit', (code) => {
      clearTimeout(timer);
      reject(new Error(`replay exited (${code}) before serving; stderr:\n${stderr}`));
    });
  });
  child.stdout.resume();
  const exited = new Promise((r) => child.on('exit', r));
  return {
    ...found,
    url: `${found.base}#token=${found.token}`,
    stderr: () => stderr,
    stop: async () => {
      if (child.exitCode === null) child.kill('SIGTERM');
      const t = setTimeout(() => child.kill('SIGKILL'), 10000);
      await exited;
      clearTimeout(t);
    },
  };
}

/** Submits a job over REST and polls it to its end; returns the final job. */
export async function runJob(base, token, kind, params, { timeoutMs = 120000 } = {}) {
  const headers = { authorization: `Bearer ${token}`, 'content-type': 'application/json' };
  const r = await fetch(new URL('api/v1/jobs', base), { method: 'POST', headers, body: JSON.stringify({ kind, params }) });
  const text = await r.text();
  if (r.status !== 202) throw new Error(`POST jobs ${kind}: ${r.status} ${text}`);
  const { id } = JSON.parse(text);
  const deadline = Date.now() + timeoutMs;
  for (;;) {
    const job = await (await fetch(new URL(`api/v1/jobs/${id}`, base), { headers })).json();
    if (!['queued', 'running', 'waiting_for_operator'].includes(job.state)) return job;
    if (Date.now() > deadline) throw new Error(`${kind} job ${id} did not finish: ${JSON.stringify(job)}`);
    await sleep(200);
  }
}
