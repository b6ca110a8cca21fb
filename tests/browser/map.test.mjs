// Headless-Chromium test of the live map: `node map.test.mjs URL SCREENSHOT.png` against a
// running `swarmloc demo`. Checks that node and UAV markers appear, that UAVs move (their DOM
// mirror changes between two reads), that picking a UAV on the map loads its stored track and
// altitude plot, that the page logs no console error, and (when run.sh passes DEMO_PID and
// DEMO_RESTART) that it reconnects by itself after the server restarts. Prints "N passed, N failed".

import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { spawn } from 'node:child_process';
import { chromium } from 'playwright-core';

const [url, shot] = process.argv.slice(2);
if (!url || !shot) {
  console.error('usage: node map.test.mjs URL SCREENSHOT.png');
  process.exit(2);
}

const results = [];
async function check(name, fn) {
  try {
    await fn();
    results.push([name, true]);
    console.log(`ok   ${name}`);
  } catch (e) {
    results.push([name, false]);
    console.log(`FAIL ${name}: ${e.message || e}`);
  }
}

const profile = fs.mkdtempSync(path.join(os.tmpdir(), 'swarmloc-chromium-'));
const context = await chromium.launchPersistentContext(profile, {
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  viewport: { width: 1400, height: 860 },
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync'],
});
const consoleErrors = [];
const page = context.pages()[0] || await context.newPage();
page.on('console', (m) => { if (m.type() === 'error') consoleErrors.push(m.text()); });
page.on('pageerror', (e) => consoleErrors.push(`uncaught: ${e.message}`));

const T = 30000;
let restarted = null;
try {
  await page.goto(url, { waitUntil: 'load' });

  await check('node markers appear (GET /api/v1/nodes)', async () => {
    await page.waitForFunction(() => document.querySelectorAll('#node-list tr[data-node]').length >= 3, null, { timeout: T });
  });

  await check('the live stream connects', async () => {
    await page.waitForSelector('#conn[data-state="open"]', { timeout: T });
  });

  let first = {};
  await check('UAV markers appear with finite positions', async () => {
    await page.waitForFunction(() => document.querySelectorAll('#uav-list tr[data-uav]:not([data-fixless])').length >= 2, null, { timeout: T });
    first = await page.$$eval('#uav-list tr[data-uav]:not([data-fixless])', (rows) => Object.fromEntries(
      rows.map((r) => [r.dataset.uav, [Number(r.dataset.x), Number(r.dataset.y), Number(r.dataset.t)]])));
    for (const [uav, [x, y, t]] of Object.entries(first)) {
      if (![x, y, t].every(Number.isFinite)) throw new Error(`${uav} has position ${x}, ${y} at ${t}`);
    }
  });

  await check('UAVs move: a later DOM read has newer fixes at other positions', async () => {
    await page.waitForFunction((before) => {
      const rows = [...document.querySelectorAll('#uav-list tr[data-uav]:not([data-fixless])')];
      const moved = rows.filter((r) => {
        const b = before[r.dataset.uav];
        return b && Number(r.dataset.t) >= b[2] + 2
          && Math.hypot(Number(r.dataset.x) - b[0], Number(r.dataset.y) - b[1]) > 0.5;
      });
      return moved.length >= Math.min(2, Object.keys(before).length);
    }, first, { timeout: T, polling: 500 });
  });

  await check('UAV statuses load (GET /api/v1/uavs?all=true): each fixed row has its covariance check', async () => {
    await page.waitForFunction(() => {
      const rows = [...document.querySelectorAll('#uav-list tr[data-uav]:not([data-fixless])')];
      return rows.length >= 2 && rows.every((r) => ['true', 'false'].includes(r.children[2].dataset.understated));
    }, null, { timeout: T, polling: 500 });
  });

  await check('fixes of the default method carry a velocity (shown as speed and arrow)', async () => {
    await page.waitForFunction(() => {
      const rows = [...document.querySelectorAll('#uav-list tr[data-uav]:not([data-fixless])')];
      return rows.length >= 2 && rows.every((r) => Number.isFinite(parseFloat(r.dataset.speed)));
    }, null, { timeout: T, polling: 500 });
  });

  let picked = null;
  await check('clicking a UAV marker on the map selects it', async () => {
    const box = await page.locator('#map').boundingBox();
    // The markers' screen positions as last drawn (the view re-fits itself while the UAVs move,
    // so a position read from the list may be a frame old): a UAV inside the map with no other
    // marker within 30 px, so that the click has one answer. The UAVs move on between the read
    // and the click; a click that lands beside the marker is tried again with a fresh read.
    const read = () => page.evaluate(([w, h]) => {
      const m = window.swarmlocMap;
      const pts = (m.lastUavs || []).map((u) => ({ uav: u.uav, p: m.toScreen(u.fix.x, u.fix.y) }));
      return pts.filter(({ p }) => p[0] > 20 && p[1] > 20 && p[0] < w - 20 && p[1] < h - 20)
        .filter(({ uav, p }) => pts.every((o) => o.uav === uav || Math.hypot(o.p[0] - p[0], o.p[1] - p[1]) > 30))
        .map(({ uav, p }) => ({ uav, sx: p[0], sy: p[1] }));
    }, [box.width, box.height]);
    const misses = [];
    for (let attempt = 0; attempt < 3 && !picked; attempt++) {
      const candidates = await read();
      if (candidates.length === 0) throw new Error('no isolated UAV marker inside the map');
      const target = candidates[0];
      await page.mouse.click(box.x + target.sx, box.y + target.sy);
      try {
        await page.waitForFunction((u) => document.querySelector('#selected').dataset.uav === u, target.uav, { timeout: 3000 });
        picked = target.uav;
      } catch (e) {
        misses.push({ ...target, selected: await page.$eval('#selected', (el) => el.dataset.uav ?? null) });
      }
    }
    if (!picked) throw new Error(`three clicks on a marker selected nothing: ${JSON.stringify(misses)}`);
  });

  await check('the selected UAV shows its stored track and altitude plot', async () => {
    if (!picked) {
      // Fall back to the list, so that the track is still checked.
      picked = await page.$eval('#uav-list tr[data-uav]:not([data-fixless])', (r) => r.dataset.uav);
      await page.click(`#uav-list tr[data-uav="${picked}"]`);
    }
    await page.waitForFunction(() => {
      const info = document.querySelector('#track-info');
      return info.dataset.loaded === 'true' && Number(info.dataset.points) >= 5
        && Number(document.querySelector('#alt-plot').dataset.points) >= 5;
    }, null, { timeout: T });
    const visible = await page.isVisible('#alt-plot');
    if (!visible) throw new Error('the altitude plot is hidden');
  });

  await check('node status shows report rates', async () => {
    await page.waitForFunction(() => [...document.querySelectorAll('#node-list tr[data-node]')]
      .some((r) => r.children[2].textContent !== 'never'), null, { timeout: T });
  });

  await check('UAV names on the map do not overlap', async () => {
    await page.waitForFunction(() => (window.swarmlocMap?.labelBoxes || []).length >= 1, null, { timeout: T });
    const boxes = await page.evaluate(() => window.swarmlocMap.labelBoxes);
    for (let i = 0; i < boxes.length; i++) {
      for (let j = i + 1; j < boxes.length; j++) {
        const a = boxes[i], b = boxes[j];
        if (a.x < b.x + b.w && a.x + a.w > b.x && a.y < b.y + b.h && a.y + a.h > b.y) {
          throw new Error(`${a.uav} and ${b.uav} overlap: ${JSON.stringify([a, b])}`);
        }
      }
    }
  });

  fs.mkdirSync(path.dirname(shot), { recursive: true });
  await page.screenshot({ path: shot });
  console.log(`screenshot: ${shot}`);

  await check('at 800 px wide the map keeps most of the width (the lists go under it)', async () => {
    await page.setViewportSize({ width: 800, height: 860 });
    await page.waitForTimeout(300);
    const m = await page.$eval('#map', (e) => e.getBoundingClientRect().toJSON());
    const a = await page.$eval('aside', (e) => e.getBoundingClientRect().toJSON());
    if (m.width < 700) throw new Error(`map ${m.width} px wide of 800`);
    if (a.top < m.bottom - 1) throw new Error(`the lists (top ${a.top}) are not under the map (bottom ${m.bottom})`);
    const narrow = shot.replace(/\.png$/, '-800.png');
    await page.screenshot({ path: narrow });
    console.log(`screenshot: ${narrow}`);
    await page.setViewportSize({ width: 1400, height: 860 });
    await page.waitForTimeout(300);
    const wide = await page.$eval('#map', (e) => e.getBoundingClientRect().width);
    if (wide < 800) throw new Error(`at 1400 px the map is ${wide} px wide`);
  });

  await check('the API page lists every operation and schema, with code spans rendered', async () => {
    const docs = await context.newPage();
    docs.on('pageerror', (e) => consoleErrors.push(`api page: ${e.message}`));
    await docs.goto(new URL('api/v1/docs', url).href, { waitUntil: 'load' });
    await docs.waitForFunction(() => document.querySelectorAll('#ops details.op').length >= 16, null, { timeout: T });
    const got = await docs.evaluate(() => ({
      ops: document.querySelectorAll('#ops details.op').length,
      schemas: document.querySelectorAll('#schemas details.op').length,
      codeInText: document.querySelectorAll('#ops p code').length,
      backticks: [...document.querySelectorAll('#ops p')].some((p) => p.textContent.includes('`')),
    }));
    await docs.close();
    if (got.schemas < 20) throw new Error(`only ${got.schemas} schemas listed`);
    if (got.codeInText === 0 || got.backticks) throw new Error(`code spans not rendered: ${JSON.stringify(got)}`);
  });

  await check('no console errors', async () => {
    if (consoleErrors.length) throw new Error(consoleErrors.join(' | '));
  });

  // Restart the server under the page (DEMO_PID and DEMO_RESTART given by run.sh): the page
  // shows the outage, reconnects by itself and shows fresh fixes again.
  if (process.env.DEMO_PID && process.env.DEMO_RESTART) {
    await check('the page reconnects by itself after a server restart', async () => {
      const before = consoleErrors.length;
      process.kill(Number(process.env.DEMO_PID), 'SIGINT');
      await page.waitForSelector('#conn[data-state="closed"]', { timeout: T });
      const [cmd, ...args] = JSON.parse(process.env.DEMO_RESTART);
      // The old demo may still hold the port for a moment: start again until one stays up.
      let tries = 0;
      const start = () => {
        restarted = spawn(cmd, args, { stdio: 'ignore' });
        if (process.env.DEMO_PID_FILE) fs.writeFileSync(process.env.DEMO_PID_FILE, String(restarted.pid));
        restarted.on('exit', (code) => {
          if (code !== 0 && code !== null && tries++ < 50) setTimeout(start, 200);
        });
      };
      start();
      const t0 = await page.$eval('#uav-list tr[data-uav]:not([data-fixless])', (r) => Number(r.dataset.t));
      await page.waitForSelector('#conn[data-state="open"]', { timeout: 60000 });
      await page.waitForFunction((t) => Number(document.querySelector('#uav-list tr[data-uav]:not([data-fixless])').dataset.t) > t + 1,
        t0, { timeout: T });
      // While the server was down the browser logs refused connections; nothing else.
      const other = consoleErrors.slice(before).filter((e) => !/ERR_CONNECTION_REFUSED|WebSocket connection to/.test(e));
      if (other.length) throw new Error(other.join(' | '));
    });
  }
} finally {
  if (restarted) restarted.kill('SIGINT');
  await context.close();
  fs.rmSync(profile, { recursive: true, force: true });
}

const failed = results.filter(([, ok]) => !ok).length;
console.log(`${results.length - failed} passed, ${failed} failed`);
process.exit(failed ? 1 : 0);
