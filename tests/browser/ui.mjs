// The web interface end to end in headless Chromium (Debian's, through playwright-core):
// sign in, create a plot (a refused one first), upload a scan, watch the job, read the
// results and the report, check them against the API, rescan it as a second campaign and read
// the change report, open the report offline, and time
// the plot list with 1 000 plots. Run by tests/browser.rs, which starts the server.
// Env: BASE (server URL), TOKEN (admin token), SCAN (a LAS/LAZ file), SHOTS (screenshot dir).
import { chromium } from "playwright-core";
import assert from "node:assert/strict";
import fs from "node:fs";

const { BASE, TOKEN, SCAN, SHOTS } = process.env;
const api = async (path, opts = {}) => {
  const r = await fetch(BASE + path, { ...opts, headers: { Authorization: `Bearer ${TOKEN}`, ...(opts.headers || {}) } });
  assert.ok(r.ok, `${path}: ${r.status}`);
  return (r.headers.get("content-type") || "").includes("json") ? r.json() : r.text();
};

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync"],
});
const step = (name) => console.log(`browser: ${name}`);
try {
  const context = await browser.newContext({ viewport: { width: 1280, height: 900 } });
  const page = await context.newPage();
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  // The refused token's 401 and the refused plot's 422 are expected; any other failed load
  // or script error is not.
  page.on("console", (m) => { if (m.type() === "error" && !/status of (401|422)/.test(m.text())) errors.push(m.text()); });

  step("sign in");
  await page.goto(BASE + "/");
  await page.fill("#token", "not-a-token");
  await page.click("#sign-in button");
  await page.waitForSelector("#sign-in-error:has-text('refused')");
  await page.fill("#token", TOKEN);
  await page.click("#sign-in button");
  await page.waitForSelector("#plots");
  await page.screenshot({ path: `${SHOTS}/01-plots.png`, fullPage: true });

  step("create a plot: the API's validation message first");
  await page.click("#new-plot");
  await page.fill("input[name=name]", "pine plot");
  await page.fill("input[name=crs]", "EPSG:notanumber");
  await page.click("#create-plot button[type=submit]");
  const refusal = await page.waitForSelector("#create-error:not(:empty)");
  assert.match(await refusal.textContent(), /crs/i);
  await page.screenshot({ path: `${SHOTS}/02-create-refused.png`, fullPage: true });
  await page.fill("input[name=crs]", "local");
  await page.click("#create-plot button[type=submit]");
  await page.waitForSelector("#scan-files");
  const plot = page.url().split("#/plots/")[1];
  assert.ok(plot, page.url());

  step("upload the scan resumably (tus) with its progress bar");
  await page.setInputFiles("#scan-files", SCAN);
  await page.click("#upload");
  await page.waitForSelector("#uploads .ok");
  const scans = await api(`/v1/plots/${plot}/scans`);
  assert.equal(scans.length, 1);
  assert.equal(scans[0].info_json.filename, SCAN.split("/").pop(), "uploaded through tus with its name");
  await page.screenshot({ path: `${SHOTS}/03-uploaded.png`, fullPage: true });

  step("run and watch the job");
  await page.click("#run");
  await page.waitForSelector("#job-state");
  await page.waitForSelector("#trees tbody tr", { timeout: 300_000 });
  const trees = (await api(`/v1/plots/${plot}/trees`)).trees;
  const summary = (await api(`/v1/plots/${plot}/summary`)).summary;
  assert.equal(await page.locator("#trees tbody tr").count(), trees.length);
  // One campaign (none named: `default`, the reference), its scan and its run.
  const campaigns = await page.locator("#campaigns tr").allTextContents();
  assert.equal(campaigns.length, 2, `${campaigns}`);
  assert.match(campaigns[1], /^default–yes11/, "label, no date, reference, 1 scan, 1 run");
  const stock = await page.textContent("#stock");
  assert.ok(stock.includes(summary.carbon.carbon_mg_ha.mean.toFixed(2)), `${stock} vs ${summary.carbon.carbon_mg_ha.mean}`);
  for (const t of trees) {
    const row = page.locator(`#trees tr[data-tree-id="${t.tree_id}"] td`);
    assert.equal(await row.nth(1).textContent(), t.dbh_cm.toFixed(1), `tree ${t.tree_id} DBH`);
  }
  const flagged = trees.filter((t) => t.flags.length > 0);
  if (flagged.length) {
    await page.selectOption("#flag-filter", flagged[0].flags[0]);
    const n = trees.filter((t) => t.flags.includes(flagged[0].flags[0])).length;
    assert.equal(await page.locator("#trees tbody tr").count(), n);
  }
  await page.click('#trees th[data-sort="dbh_cm"]');
  await page.screenshot({ path: `${SHOTS}/04-results.png`, fullPage: true });

  step("the report in its frame");
  const frame = page.frameLocator("#report");
  await frame.locator("#stem-map").waitFor();
  assert.equal(await frame.locator("#stem-map [data-tree-id]").count(), trees.length);
  for (const t of trees) assert.equal(await frame.locator(`#stem-map [data-tree-id="${t.tree_id}"]`).count(), 1);
  assert.equal((await frame.locator("#carbon-mean").textContent()), summary.carbon.carbon_mg_ha.mean.toFixed(2));
  // A tree whose only flag is its default wood density gets no card: nothing of its scan to see.
  const carded = flagged.filter((t) => t.flags.some((f) => f !== "wd_default"));
  assert.ok(carded.length > 0, "pine_plot has trees flagged for their scan");
  for (const t of carded) {
    assert.equal(await frame.locator(`.tree-card[data-tree-id="${t.tree_id}"] svg.cross-section`).count(), 1, `tree ${t.tree_id}`);
  }

  step("compare two runs");
  await page.click("#run");
  await page.waitForSelector("#compare", { timeout: 300_000 });
  await page.waitForFunction(() => document.querySelectorAll("#run-a option").length === 2, null, { timeout: 300_000 });
  await page.click("#compare");
  await page.waitForSelector("#comparison table");
  await page.screenshot({ path: `${SHOTS}/05-compare.png`, fullPage: true });

  step("a second campaign and the change report");
  // The same points in other bytes (the LAS header's file source id): a rescan that found the
  // plot unchanged, so every tree survives.
  const rescan = new Uint8Array(fs.readFileSync(SCAN));
  rescan[4] ^= 1;
  await api(`/v1/plots/${plot}/scans?campaign=2031-06`, { method: "POST", body: rescan });
  const rejob = await api(`/v1/plots/${plot}/jobs?campaign=2031-06`, { method: "POST" });
  for (let k = 0; ; k++) {
    const j = await api(`/v1/jobs/${rejob.id}`);
    if (j.state === "succeeded") break;
    assert.ok(!["failed", "cancelled"].includes(j.state) && k < 600, JSON.stringify(j));
    await new Promise((r) => setTimeout(r, 500));
  }
  await page.reload();
  await page.click("#show-change");
  await page.waitForSelector("#change-report, #change .error");
  assert.equal(await page.locator("#change .error").count(), 0, await page.locator("#change").textContent());
  const change = page.frameLocator("#change-report");
  await change.locator("#delta-c").waitFor();
  assert.equal(await change.locator("#fate-survivor").textContent(), String(trees.length));
  assert.equal(await change.locator("#fate-map circle").count(), trees.length);
  assert.equal(await change.locator("#dod-map").count(), 1, "the terrain's change is drawn");
  await page.screenshot({ path: `${SHOTS}/07-change.png`, fullPage: true });

  step("the report offline");
  const html = await api(`/v1/plots/${plot}/report`);
  const offline = await browser.newContext();
  await offline.setOffline(true);
  const requests = [];
  await offline.route("**/*", (r) => { requests.push(r.request().url()); r.abort(); });
  const rp = await offline.newPage();
  await rp.setContent(html, { waitUntil: "load" });
  assert.equal(await rp.locator("#stem-map [data-tree-id]").count(), trees.length);
  const images = await rp.evaluate(() => [...document.querySelectorAll("image")].map((i) => i.getBBox().width));
  assert.ok(images.length === 2 && images.every((w) => w > 0), `rasters drawn: ${images}`);
  assert.deepEqual(requests, [], "the report loads nothing");
  await rp.screenshot({ path: `${SHOTS}/06-report-offline.png`, fullPage: true });
  await offline.close();

  step("plot list with 1 000 plots");
  const have = (await api("/v1/plots?limit=1")).total;
  for (let k = have; k < 1000; k += 50) {
    await Promise.all([...Array(Math.min(50, 1000 - k)).keys()].map((j) => api("/v1/plots", {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ name: `plot ${k + j}`, crs: "local", sensor: "TLS" }),
    })));
  }
  assert.equal((await api("/v1/plots?limit=1")).total, 1000);
  const times = [];
  for (let k = 0; k < 5; k++) {
    const t0 = Date.now();
    await page.goto(`${BASE}/#/?k=${k}`);
    await page.waitForFunction(() => document.querySelectorAll("#plots tbody tr").length === 100);
    times.push(Date.now() - t0);
  }
  times.sort((a, b) => a - b);
  console.log(`browser: plot list page load with 1000 plots: median ${times[2]} ms, max ${times[4]} ms (5 loads)`);
  await page.screenshot({ path: `${SHOTS}/07-plot-list-1000.png` });
  assert.deepEqual(errors, [], "no script errors");
  step("done");
} finally {
  await browser.close();
}
