// Browser checks of a build's HTML (tests/test_browser.py drives this): playwright-core with
// Debian's chromium (headless WebGL via SwiftShader, flags per docs/stack-notes).
//   node browser.js PLAN.json RESULT.json
// PLAN: {chromium, screens (folder), viewport: [w, h],
//        crawl: {start, root}            every page reachable from start by <a href> under root
//        editor: {url, file_url, downloads, measure_delta, eigen_value}
//        heads: [url...]}                GLBs loaded with three.js GLTFLoader in the editor page
// RESULT: {pages: [{url, console, page_errors, failed_requests, broken_links, broken_images,
//          images, links, screenshot}], editor: {...}, heads: {url: {mesh: n_morph_targets}}}
'use strict';
const fs = require('fs');
const path = require('path');
const { chromium } = require('playwright-core');

const plan = JSON.parse(fs.readFileSync(process.argv[2], 'utf8'));
const resultPath = process.argv[3];
const FLAGS = ['--no-sandbox', '--disable-gpu', '--enable-unsafe-swiftshader'];

function shotName(url, root) {
  const rel = url.startsWith(root) ? url.slice(root.length) : url.replace(/^[a-z]+:\/+/, '');
  return (rel || 'index').replace(/[#?].*$/, '').replace(/[^A-Za-z0-9._-]+/g, '__').replace(/\.html$/, '') + '.png';
}

function watch(page) {
  const log = { console: [], page_errors: [], failed_requests: [] };
  page.on('console', (m) => { if (m.type() === 'error') log.console.push(m.text() + ' @ ' + JSON.stringify(m.location())); });
  page.on('pageerror', (e) => log.page_errors.push(String(e && e.stack || e)));
  page.on('requestfailed', (r) => log.failed_requests.push(r.url().slice(0, 200) + ': ' + (r.failure() && r.failure().errorText)));
  page.on('response', (r) => { if (r.status() >= 400) log.failed_requests.push(r.url() + ': HTTP ' + r.status()); });
  return log;
}

async function pageFacts(page) {
  return page.evaluate(async () => {
    const imgs = [...document.images];
    await Promise.all(imgs.map((i) => (i.complete ? null : new Promise((res) => { i.onload = i.onerror = res; }))));
    const ids = new Set([...document.querySelectorAll('[id],[name]')].map((e) => e.id || e.getAttribute('name')));
    return {
      images: imgs.map((i) => ({ src: (i.currentSrc || i.src).slice(0, 120), ok: i.complete && i.naturalWidth > 0 })),
      links: [...document.querySelectorAll('a[href]')].map((a) => ({ href: a.href, raw: a.getAttribute('href') })),
      missing_anchors: [...document.querySelectorAll('a[href^="#"]')].map((a) => a.getAttribute('href').slice(1))
        .filter((h) => h && !ids.has(decodeURIComponent(h))),
    };
  });
}

async function crawl(context, spec, screens) {
  const pages = [], seen = new Set(), queue = [spec.start], checked = new Map();
  while (queue.length) {
    const url = queue.shift();
    if (seen.has(url)) continue;
    seen.add(url);
    const page = await context.newPage();
    const log = watch(page);
    const rec = { url, ...log, broken_links: [], broken_images: [] };
    try {
      const resp = await page.goto(url, { waitUntil: 'load', timeout: 90000 });
      if (!resp || resp.status() >= 400) rec.failed_requests.push(url + ': HTTP ' + (resp && resp.status()));
      await page.waitForTimeout(300);
      const f = await pageFacts(page);
      rec.images = f.images.length; rec.links = f.links.length;
      rec.broken_images = f.images.filter((i) => !i.ok).map((i) => i.src);
      rec.broken_links = f.missing_anchors.map((a) => '#' + a + ' (no such anchor)');
      for (const l of f.links) {
        const target = l.href.split('#')[0];
        if (!target.startsWith(spec.root) || target === url) continue;   // outside the build, or in-page
        if (/\.html?$/i.test(target) || target.endsWith('/')) { if (!seen.has(target)) queue.push(target); continue; }
        if (!checked.has(target)) {
          const r = await context.request.get(target).catch((e) => ({ status: () => String(e) }));
          checked.set(target, r.status());
        }
        if (checked.get(target) !== 200) rec.broken_links.push(l.raw + ': ' + checked.get(target));
      }
      if (screens) { rec.screenshot = path.join(screens, shotName(url, spec.root)); await page.screenshot({ path: rec.screenshot }); }
    } catch (e) {
      rec.page_errors.push('navigation: ' + String(e));
    }
    // a link to an HTML page that does not exist is caught by the response handler of its visit
    pages.push(rec);
    await page.close();
  }
  return pages;
}

async function openEditor(context, url, screens, tag) {
  const page = await context.newPage();
  const log = watch(page);
  await page.goto(url, { waitUntil: 'load', timeout: 90000 });
  await page.waitForFunction(() => window.SCAN3DMM_EDITOR && (window.SCAN3DMM_EDITOR.ready || window.SCAN3DMM_EDITOR.errors.length),
    null, { timeout: 90000 });
  const errs = await page.evaluate(() => window.SCAN3DMM_EDITOR.errors);
  log.page_errors.push(...errs);
  if (screens) await page.screenshot({ path: path.join(screens, 'editor_' + tag + '.png') });
  return { page, log };
}

async function editorChecks(context, spec, screens) {
  const out = {};
  const { page, log } = await openEditor(context, spec.url, screens, 'http');
  out.http = log;
  const E = (fn, arg) => page.evaluate(fn, arg);
  out.groups = await E(() => Object.keys(window.SCAN3DMM_GROUPS));
  out.group = await E(() => window.SCAN3DMM_EDITOR.group);
  const weights = await E(() => window.SCAN3DMM_EDITOR.weights());
  const canvas = page.locator('#c');
  out.before = path.join(spec.downloads, 'canvas_before.png');
  await canvas.screenshot({ path: out.before });
  out.eigen = Object.keys(weights)[0] || null;
  if (out.eigen) {
    await page.locator('#e-' + out.eigen).fill(String(spec.eigen_value));
    out.eigen_weight = (await E(() => window.SCAN3DMM_EDITOR.weights()))[out.eigen];
    out.after = path.join(spec.downloads, 'canvas_after.png');
    await canvas.screenshot({ path: out.after });
    if (screens) await page.screenshot({ path: path.join(screens, 'editor_eigenvector.png') });
  }
  await page.click('#reset');
  out.start_values = await E(() => window.SCAN3DMM_EDITOR.values);
  // a selected measurement the local mode can edit (its parts have eigenvectors)
  const info = await E(() => window.SCAN3DMM_EDITOR.measurementInfo());
  const pick = info.find((m) => m.selected && m.localColumns > 0 && m.type === 'distance') ||
    info.find((m) => m.selected && m.localColumns > 0) || info.find((m) => m.localColumns > 0);
  out.measurement = pick || null;
  if (pick) {
    const target = pick.start + spec.measure_delta;
    const box = page.locator('#mv-' + pick.name);
    if (!(await box.count())) await page.check('#showall');
    await page.locator('#mv-' + pick.name).fill(target.toFixed(4));
    await page.locator('#mv-' + pick.name).dispatchEvent('change');
    out.target = Number(target.toFixed(4));
    out.last_edit = await E(() => window.SCAN3DMM_EDITOR.lastEdit);
    out.values = await E(() => window.SCAN3DMM_EDITOR.values);
    out.weights = await E(() => window.SCAN3DMM_EDITOR.weights());
    if (screens) await page.screenshot({ path: path.join(screens, 'editor_measurement.png') });
    for (const [id, name] of [['#dl-glb', 'edited.glb'], ['#dl-obj', 'edited.obj']]) {
      const [dl] = await Promise.all([page.waitForEvent('download', { timeout: 60000 }), page.click(id)]);
      const p = path.join(spec.downloads, name);
      await dl.saveAs(p);
      out[name.replace('.', '_')] = p;
    }
  }
  if (pick) {   // the same change through the model GLB's linear slider (local mode): the followers
    await page.click('#reset');
    await page.check('#linear');
    out.linear_start = await E(() => window.SCAN3DMM_EDITOR.values);
    await page.locator('#mv-' + pick.name).fill(out.target.toFixed(4));
    await page.locator('#mv-' + pick.name).dispatchEvent('change');
    out.linear_edit = await E(() => window.SCAN3DMM_EDITOR.lastEdit);
    out.linear_values = await E(() => window.SCAN3DMM_EDITOR.values);
    out.linear_sliders = await E(() => window.SCAN3DMM_EDITOR.sliderWeights());
    await page.uncheck('#linear');
  }
  if (pick) {   // the same edit in global mode with correlation propagation (when the binding has it)
    await page.click('#reset');
    await page.check('input[name=mode][value=global]');
    out.correlate_enabled = await page.isEnabled('#correlate');
    if (out.correlate_enabled) await page.check('#correlate');
    await page.locator('#mv-' + pick.name).fill(out.target.toFixed(4));
    await page.locator('#mv-' + pick.name).dispatchEvent('change');
    out.global_edit = await E(() => window.SCAN3DMM_EDITOR.lastEdit);
    out.global_values = await E(() => window.SCAN3DMM_EDITOR.values);
    if (screens) await page.screenshot({ path: path.join(screens, 'editor_global_correlate.png') });
    await page.check('input[name=mode][value=local]');
    if (out.correlate_enabled) await page.uncheck('#correlate');
  }
  if (out.groups.length > 1) {   // the group selector loads another model
    const g = out.groups[1];
    await page.selectOption('#group', g);
    await page.waitForFunction((name) => window.SCAN3DMM_EDITOR.group === name || window.SCAN3DMM_EDITOR.errors.length, g, { timeout: 60000 });
    out.switched_to = await E(() => window.SCAN3DMM_EDITOR.group);
    if (screens) await page.screenshot({ path: path.join(screens, 'editor_' + g + '.png') });
  }
  out.heads = {};
  for (const u of spec.heads || []) {
    out.heads[u] = await E((url) => window.SCAN3DMM_EDITOR.inspectGLB(url).catch((e) => ({ error: String(e) })), u);
  }
  out.errors_after = await E(() => window.SCAN3DMM_EDITOR.errors);
  await page.close();
  if (spec.file_url) {
    const f = await openEditor(context, spec.file_url, null, 'file');
    out.file = f.log;
    out.file_ready = await f.page.evaluate(() => window.SCAN3DMM_EDITOR.ready);
    await f.page.close();
  }
  return out;
}

(async () => {
  const browser = await chromium.launch({ executablePath: plan.chromium || '/usr/bin/chromium', headless: true, args: FLAGS });
  const [w, h] = plan.viewport || [1280, 800];
  const context = await browser.newContext({ viewport: { width: w, height: h }, acceptDownloads: true });
  const result = { version: browser.version() };
  try {
    if (plan.screens) fs.mkdirSync(plan.screens, { recursive: true });
    if (plan.crawl) result.pages = await crawl(context, plan.crawl, plan.screens);
    if (plan.editor) result.editor = await editorChecks(context, { heads: plan.heads, ...plan.editor }, plan.screens);
  } catch (e) {
    result.fatal = String(e && e.stack || e);
  } finally {
    await browser.close();
    fs.writeFileSync(resultPath, JSON.stringify(result, null, 1));
  }
})();
