// tlscarbon web interface: plain DOM, no framework, no build step. Everything it shows comes
// from the REST API with the bearer token kept in this tab's session storage.
"use strict";

const main = document.getElementById("main");
const token = () => sessionStorage.getItem("tlscarbon-token");

/** An element with attributes (on* as listeners) and children (strings become text). */
function el(tag, attrs = {}, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === null || v === undefined || v === false) continue;
    if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const k of kids.flat()) e.append(k instanceof Node ? k : String(k ?? ""));
  return e;
}

const fmt = (v, d = 2) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(d));

/** The API's answer as JSON; throws the API's own message on an error status. */
async function api(path, opts = {}) {
  const r = await fetch(path, {
    ...opts,
    headers: { Authorization: `Bearer ${token()}`, ...(opts.headers || {}) },
  });
  if (r.status === 401) {
    signOut("The token was refused: sign in again.");
    throw new Error("unauthorized");
  }
  const type = r.headers.get("content-type") || "";
  const body = type.includes("json") ? await r.json() : await r.text();
  if (!r.ok) throw new Error(body && body.message ? `${body.error}: ${body.message}` : `${r.status} ${body}`);
  return body;
}

/** Downloads an authenticated response as a file. */
async function download(path, name) {
  const r = await fetch(path, { headers: { Authorization: `Bearer ${token()}` } });
  if (!r.ok) return alert(`${r.status}: ${await r.text()}`);
  const a = el("a", { href: URL.createObjectURL(await r.blob()), download: name });
  document.body.append(a);
  a.click();
  a.remove();
}

function signOut(message) {
  sessionStorage.removeItem("tlscarbon-token");
  route(message);
}

function signIn(message) {
  const input = el("input", { id: "token", type: "password", autocomplete: "off", size: 50, required: true });
  const err = el("p", { class: "error", id: "sign-in-error" }, message || "");
  main.replaceChildren(
    el("h2", {}, "Sign in"),
    el("form", {
      id: "sign-in",
      onsubmit: async (ev) => {
        ev.preventDefault();
        sessionStorage.setItem("tlscarbon-token", input.value.trim());
        try {
          await api("/v1/plots?limit=1");
          location.hash = "#/";
          route();
        } catch (e) {
          err.textContent = e.message === "unauthorized" ? "The token was refused." : e.message;
        }
      },
    }, el("label", {}, "API token ", input), el("button", { type: "submit" }, "Sign in")),
    err,
  );
}

async function plotList() {
  const q = new URLSearchParams(location.hash.split("?")[1] || "");
  const limit = 100, offset = Number(q.get("offset") || 0);
  const filter = (name, values) => el("select", {
    id: `filter-${name}`,
    onchange: (ev) => { q.set(name, ev.target.value); q.delete("offset"); location.hash = `#/?${q}`; },
  }, el("option", { value: "" }, `any ${name.replace("_", " ")}`),
  values.map((v) => el("option", { value: v, selected: q.get(name) === v }, v)));
  const params = new URLSearchParams({ limit, offset });
  for (const k of ["sensor", "forest_type"]) if (q.get(k)) params.set(k, q.get(k));
  const list = await api(`/v1/plots?${params}`);
  const rows = list.items.map((p) => el("tr", { "data-plot-id": p.id },
    el("td", {}, el("a", { href: `#/plots/${p.id}` }, p.name)),
    el("td", {}, p.sensor), el("td", {}, p.kind), el("td", {}, p.forest_type || ""),
    el("td", {}, p.last_job_state || "no job"), el("td", {}, p.last_status || ""),
    el("td", { class: "n" }, fmt(p.last_carbon_mg_ha)), el("td", {}, p.created_at.slice(0, 16))));
  const page = (o) => { q.set("offset", o); location.hash = `#/?${q}`; };
  main.replaceChildren(
    el("h2", {}, "Plots ", el("a", { href: "#/new", id: "new-plot" }, "+ new plot")),
    el("p", {}, filter("sensor", ["TLS", "HMLS", "ULS", "ALS"]), " ",
      filter("forest_type", ["tropical_rain", "tropical_moist", "tropical_dry", "temperate_conifer", "temperate_broadleaf", "boreal", "mangrove", "other"]),
      ` ${list.total} plots`),
    el("table", { id: "plots" }, el("thead", {}, el("tr", {},
      ["name", "sensor", "kind", "forest", "last job", "status", "Mg C/ha", "created"].map((h) => el("th", {}, h)))),
    el("tbody", {}, rows)),
    el("p", {}, offset > 0 ? el("button", { onclick: () => page(Math.max(0, offset - limit)) }, "previous") : "",
      offset + limit < list.total ? el("button", { onclick: () => page(offset + limit) }, "next") : ""),
  );
}

function newPlot() {
  const f = (name, label, attrs = {}) => el("label", {}, `${label} `, el("input", { name, ...attrs }));
  const err = el("p", { class: "error", id: "create-error" });
  const form = el("form", {
    id: "create-plot",
    onsubmit: async (ev) => {
      ev.preventDefault();
      const d = new FormData(form);
      const meta = { name: d.get("name"), crs: d.get("crs") || "local", sensor: d.get("sensor"), kind: d.get("kind") };
      if (d.get("radius")) meta.geometry = { center: [Number(d.get("cx")), Number(d.get("cy"))], radius_m: Number(d.get("radius")) };
      if (d.get("forest_type")) meta.forest_type = d.get("forest_type");
      if (d.get("species")) meta.default_species = d.get("species");
      try {
        if (d.get("params").trim()) meta.params = JSON.parse(d.get("params"));
        const p = await api("/v1/plots", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(meta) });
        location.hash = `#/plots/${p.id}`;
      } catch (e) {
        err.textContent = e.message;
      }
    },
  },
  f("name", "Name", { required: true }), f("crs", "CRS (local or EPSG:n)", { value: "local" }),
  el("label", {}, "Sensor ", el("select", { name: "sensor" }, ["TLS", "HMLS", "ULS", "ALS"].map((s) => el("option", {}, s)))),
  el("label", {}, "Kind ", el("select", { name: "kind" }, el("option", { value: "plot" }, "plot"), el("option", { value: "single_tree" }, "single tree"))),
  el("fieldset", {}, el("legend", {}, "Circular plot (optional)"), f("cx", "centre x", { type: "number", step: "any", value: 0 }),
    f("cy", "centre y", { type: "number", step: "any", value: 0 }), f("radius", "radius (m)", { type: "number", step: "any", min: 0 })),
  f("forest_type", "Forest type (IPCC)"), f("species", "Default species"),
  el("label", {}, "Parameters (JSON, optional)", el("br"), el("textarea", { name: "params", rows: 4, cols: 60 })),
  el("button", { type: "submit" }, "Create"), err);
  main.replaceChildren(el("h2", {}, "New plot"), form);
}

/**
 * Uploads one file resumably (the API's tus 1.0 endpoints) in 8 MiB chunks with a progress
 * bar: a failed chunk is retried from the server's offset, and an upload cut by a closed tab
 * resumes from there when the same file is chosen again. Returns the scan id.
 */
async function upload(plot, file, bar, campaign) {
  const key = `tus:${plot}:${campaign}:${file.name}:${file.size}:${file.lastModified}`;
  const tus = { Authorization: `Bearer ${token()}`, "Tus-Resumable": "1.0.0" };
  let scan = null;
  const offsetOf = async (url) => {
    const r = await fetch(url, { method: "HEAD", headers: tus });
    if (!r.ok) return null;
    scan = r.headers.get("Upload-Scan-Id"); // complete already
    return Number(r.headers.get("Upload-Offset"));
  };
  let url = localStorage.getItem(key);
  let offset = url ? await offsetOf(url) : null;
  if (offset === null) {
    const b64 = (s) => btoa(String.fromCharCode(...new TextEncoder().encode(s)));
    const meta = `filename ${b64(file.name)}` + (campaign ? `,campaign ${b64(campaign)}` : "");
    const r = await fetch(`/v1/plots/${plot}/uploads`, {
      method: "POST",
      headers: { ...tus, "Upload-Length": String(file.size), "Upload-Metadata": meta },
    });
    if (r.status !== 201) throw new Error(await r.text());
    url = new URL(r.headers.get("Location"), location.href).pathname;
    localStorage.setItem(key, url);
    offset = 0;
  }
  const chunk = 8 << 20;
  let failures = 0;
  while (scan === null) {
    let r;
    try {
      r = await fetch(url, {
        method: "PATCH",
        headers: { ...tus, "Upload-Offset": String(offset), "Content-Type": "application/offset+octet-stream" },
        body: file.slice(offset, offset + chunk),
      });
    } catch (e) {
      r = null; // the network dropped: ask the server where it stands
    }
    if (r && r.status === 204) {
      offset = Number(r.headers.get("Upload-Offset"));
      scan = r.headers.get("Upload-Scan-Id");
      bar.value = offset / file.size;
      failures = 0;
      continue;
    }
    if (r && r.status !== 409 && r.status < 500) throw new Error(await r.text());
    if (++failures > 5) throw new Error(r ? await r.text() : "network error");
    await new Promise((done) => setTimeout(done, 1000 * failures));
    offset = (await offsetOf(url)) ?? offset;
  }
  localStorage.removeItem(key);
  return scan;
}

async function plotPage(id) {
  const [plot, scans, runs, campaigns] = await Promise.all([
    api(`/v1/plots/${id}`), api(`/v1/plots/${id}/scans`), api(`/v1/plots/${id}/runs`), api(`/v1/plots/${id}/campaigns`),
  ]);
  const reference = (campaigns.find((c) => c.reference) || {}).label || "";
  const campaign = el("input", { id: "campaign", size: 12, placeholder: reference || "default", title: "campaign label, e.g. 2027-06 (empty: the reference campaign)" });
  const status = el("div", { id: "job-status" });
  const files = el("input", { type: "file", id: "scan-files", multiple: true, accept: ".las,.laz,.e57,.ply,.xyz,.txt,.pts,.csv" });
  const uploads = el("div", { id: "uploads" });
  const overrides = el("textarea", { id: "job-params", rows: 3, cols: 60, placeholder: '{"dbh": {"height_m": 1.3}}' });
  const results = el("div", { id: "results" });
  main.replaceChildren(
    el("h2", {}, plot.name),
    el("p", {}, `${plot.sensor} ${plot.kind}, CRS ${plot.crs}, ${scans.length} scan(s): `, scans.map((s) => (s.info_json && s.info_json.filename) || s.id.slice(0, 8)).join(", ")),
    el("h3", {}, "Upload scans"), el("label", {}, "Campaign ", campaign), " ", files,
    el("button", {
      id: "upload",
      onclick: async () => {
        for (const file of files.files) {
          const bar = el("progress", { max: 1, value: 0 });
          const line = el("p", {}, `${file.name} `, bar);
          uploads.append(line);
          try {
            await upload(id, file, bar, campaign.value.trim());
            line.append(el("span", { class: "ok" }, " uploaded"));
          } catch (e) {
            line.append(el("span", { class: "error" }, ` ${e.message}`));
          }
        }
      },
    }, "Upload"), uploads,
    el("h3", {}, "Run"), el("label", {}, "Parameter overrides (JSON, optional)", el("br"), overrides),
    el("button", {
      id: "run",
      onclick: async () => {
        try {
          const body = overrides.value.trim() ? JSON.stringify({ params: JSON.parse(overrides.value) }) : "";
          const c = campaign.value.trim();
          const job = await api(`/v1/plots/${id}/jobs${c ? `?campaign=${encodeURIComponent(c)}` : ""}`, { method: "POST", headers: { "Content-Type": "application/json" }, body });
          watch(job.id, status, () => plotPage(id));
        } catch (e) {
          status.replaceChildren(el("p", { class: "error" }, e.message));
        }
      },
    }, "Run"), status,
    campaignList(id, campaigns),
    runs.length ? compareRuns(id, runs) : "",
    results,
  );
  if (runs.length) await showResults(id, results);
}

/** Polls a job once a second until it ends, showing its stage and progress. */
async function watch(job, box, done) {
  const bar = el("progress", { max: 1, value: 0, id: "job-progress" });
  const text = el("span", { id: "job-state" });
  box.replaceChildren(el("p", {}, "Job ", text, " ", bar));
  for (;;) {
    const j = await api(`/v1/jobs/${job}`);
    bar.value = j.progress || 0;
    text.textContent = `${j.state} ${j.stage || ""}`;
    if (["succeeded", "failed", "cancelled"].includes(j.state)) {
      if (j.error) box.append(el("p", { class: "error" }, j.error));
      if (j.state === "succeeded") done();
      return;
    }
    await new Promise((r) => setTimeout(r, 1000));
  }
}

async function showResults(id, box) {
  const [sum, trees] = await Promise.all([api(`/v1/plots/${id}/summary`), api(`/v1/plots/${id}/trees`)]);
  const s = sum.summary, c = s.carbon;
  const flags = [...new Set(trees.trees.flatMap((t) => t.flags))].sort();
  const table = el("table", { id: "trees" });
  let sortKey = "tree_id", dir = 1, flag = "";
  const cols = [["tree_id", "id", 0], ["dbh_cm", "DBH cm", 1], ["height_m", "height m", 1], ["carbon_kg", "carbon kg", 1], ["biomass_route", "route"], ["flags", "flags"]];
  const draw = () => {
    const rows = trees.trees.filter((t) => !flag || t.flags.includes(flag))
      .sort((a, b) => (a[sortKey] > b[sortKey] ? dir : a[sortKey] < b[sortKey] ? -dir : 0));
    table.replaceChildren(
      el("thead", {}, el("tr", {}, cols.map(([k, h]) => el("th", { "data-sort": k, onclick: () => { dir = sortKey === k ? -dir : 1; sortKey = k; draw(); } }, h)))),
      el("tbody", {}, rows.map((t) => el("tr", { "data-tree-id": t.tree_id }, cols.map(([k, , d]) =>
        el("td", { class: d === undefined ? "" : "n" }, k === "flags" ? t.flags.join(" ") : d === undefined ? t[k] : fmt(t[k], d)))))));
  };
  draw();
  const frame = el("iframe", { id: "report", title: "plot report" });
  box.replaceChildren(
    el("h3", {}, "Result"),
    el("p", { id: "stock" }, `Status ${s.status}${s.reason ? `: ${s.reason}` : ""}. `,
      c ? `Carbon ${fmt(c.carbon_mg_ha.mean)} Mg C/ha [${fmt(c.carbon_mg_ha.p2_5)}, ${fmt(c.carbon_mg_ha.p97_5)}], AGB ${fmt(c.agb_mg_ha.mean)} Mg/ha, ` : "no stock, ",
      `${s.trees} trees.`),
    el("p", {},
      el("button", { onclick: () => download(`/v1/plots/${id}/trees?format=csv`, "trees.csv") }, "trees.csv"), " ",
      el("button", { onclick: () => download(`/v1/plots/${id}/trees?format=geojson`, "trees.geojson") }, "trees.geojson"), " ",
      el("button", { onclick: () => download(`/v1/plots/${id}/report`, "report.html") }, "report.html")),
    el("label", {}, "Flag ", el("select", { id: "flag-filter", onchange: (e) => { flag = e.target.value; draw(); } },
      el("option", { value: "" }, "all trees"), flags.map((f) => el("option", { value: f }, f)))),
    table,
    el("h3", {}, "Report"), frame,
  );
  // The report needs the token, so it is fetched and shown from a blob.
  const r = await fetch(`/v1/plots/${id}/report`, { headers: { Authorization: `Bearer ${token()}` } });
  frame.src = URL.createObjectURL(new Blob([await r.text()], { type: "text/html" }));
}

/** The plot's campaigns and, with two measured, the change between them (the report). */
function campaignList(id, campaigns) {
  if (!campaigns.length) return "";
  const table = el("table", { id: "campaigns" },
    el("tr", {}, ["campaign", "date", "reference", "scans", "runs", "monuments"].map((h) => el("th", {}, h))),
    campaigns.map((c) => el("tr", {}, [c.label, c.date || "–", c.reference ? "yes" : "", c.scans, c.runs, c.monuments.length].map((v) => el("td", {}, String(v))))));
  const measured = campaigns.filter((c) => c.runs > 0);
  if (measured.length < 2) return el("div", {}, el("h3", {}, "Campaigns"), table);
  const pick = (name, k) => el("select", { id: `change-${name}` }, measured.map((c, i) => el("option", { value: c.label, selected: i === k }, c.label)));
  // Campaigns come by date, the undated last: the later one is the last that is not the reference.
  const k = Math.max(0, measured.findIndex((c) => c.reference));
  const later = measured.map((c, i) => i).filter((i) => i !== k).pop();
  const from = pick("from", k), to = pick("to", later);
  const out = el("div", { id: "change" });
  const q = () => `from=${encodeURIComponent(from.value)}&to=${encodeURIComponent(to.value)}`;
  return el("div", {}, el("h3", {}, "Campaigns"), table, "Change from ", from, " to ", to, " ",
    el("button", {
      id: "show-change",
      onclick: async () => {
        const r = await fetch(`/v1/plots/${id}/change?${q()}&format=html`, { headers: { Authorization: `Bearer ${token()}` } });
        if (!r.ok) return out.replaceChildren(el("p", { class: "error" }, (await r.json()).message));
        const frame = el("iframe", { id: "change-report", title: "change report" });
        frame.src = URL.createObjectURL(new Blob([await r.text()], { type: "text/html" }));
        out.replaceChildren(el("p", {},
          el("button", { onclick: () => download(`/v1/plots/${id}/change?${q()}&format=csv`, "change_trees.csv") }, "change_trees.csv"), " ",
          el("button", { onclick: () => download(`/v1/plots/${id}/change?${q()}&format=geojson`, "change_trees.geojson") }, "change_trees.geojson"), " ",
          el("button", { onclick: () => download(`/v1/plots/${id}/change?${q()}`, "change.json") }, "change.json")), frame);
      },
    }, "Show change"), out);
}

/** Two runs side by side: stock, counts and parameter hashes. */
function compareRuns(id, runs) {
  const pick = (name) => el("select", { id: `run-${name}` }, runs.map((r, k) =>
    el("option", { value: r.job_id, selected: k === (name === "a" ? runs.length - 1 : 0) }, `${r.created_at.slice(0, 19)} ${r.job_id.slice(0, 8)}`)));
  const a = pick("a"), b = pick("b");
  const out = el("div", { id: "comparison" });
  return el("div", {}, el("h3", {}, "Compare runs"), a, " ", b, " ",
    el("button", {
      id: "compare",
      onclick: async () => {
        const [x, y] = await Promise.all([a.value, b.value].map((j) => api(`/v1/plots/${id}/summary?job=${j}`)));
        const row = (label, f) => el("tr", {}, el("th", {}, label), el("td", {}, f(x.summary)), el("td", {}, f(y.summary)));
        out.replaceChildren(el("table", {},
          row("parameters SHA-256", (s) => s.provenance.params_sha256.slice(0, 12)),
          row("status", (s) => s.status),
          row("trees", (s) => s.trees),
          row("carbon Mg C/ha", (s) => (s.carbon ? fmt(s.carbon.carbon_mg_ha.mean) : "–")),
          row("95 % interval", (s) => (s.carbon ? `${fmt(s.carbon.carbon_mg_ha.p2_5)}–${fmt(s.carbon.carbon_mg_ha.p97_5)}` : "–")),
          row("basal area m²/ha", (s) => fmt(s.basal_area_m2_ha)),
          row("version", (s) => s.provenance.version)));
      },
    }, "Compare"), out);
}

async function route(message) {
  const signedIn = !!token();
  document.getElementById("sign-out").hidden = !signedIn;
  if (!signedIn) return signIn(message);
  const h = location.hash || "#/";
  try {
    if (h.startsWith("#/new")) newPlot();
    else if (h.startsWith("#/plots/")) await plotPage(h.slice(8).split("?")[0]);
    else await plotList();
  } catch (e) {
    if (e.message !== "unauthorized") main.replaceChildren(el("p", { class: "error" }, e.message));
  }
}

document.getElementById("sign-out").addEventListener("click", () => signOut());
window.addEventListener("hashchange", () => route());
route();
