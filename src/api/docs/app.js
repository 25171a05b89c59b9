// Renders /openapi.json as a browsable reference: operations by path, their parameters,
// bodies and responses, and every schema with its properties. No framework, no network
// beyond this service; every value goes in through textContent.
"use strict";

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function refName(ref) {
  return ref.replace("#/components/schemas/", "");
}

// A schema as a short type expression, with links to named schemas.
function typeOf(s) {
  if (!s) return el("span", {}, "any");
  if (s.$ref) return el("a", { href: "#schema-" + refName(s.$ref) }, refName(s.$ref));
  for (const k of ["oneOf", "anyOf", "allOf"]) {
    if (s[k]) {
      const span = el("span", {});
      s[k].forEach((p, i) => { if (i) span.append(k === "allOf" ? " & " : " | "); span.append(typeOf(p)); });
      return span;
    }
  }
  const t = Array.isArray(s.type) ? s.type.join(" | ") : (s.type || "object");
  if (t.startsWith("array") && s.items) return el("span", {}, "array of ", typeOf(s.items));
  const span = el("span", {}, t);
  if (s.enum) span.append(" (" + s.enum.join(", ") + ")");
  if (s.format) span.append(" " + s.format);
  return span;
}

function table(head, rows) {
  const t = el("table", {}, el("tr", {}, ...head.map((h) => el("th", {}, h))));
  for (const r of rows) t.append(el("tr", {}, ...r.map((c) => el("td", {}, c))));
  return t;
}

function operation(path, method, op) {
  const body = el("div", {});
  if (op.description) body.append(el("p", {}, op.description));
  const params = op.parameters || [];
  if (params.length) {
    body.append(el("h4", {}, "Parameters"));
    body.append(table(["name", "in", "type", "required", "description"],
      params.map((p) => [el("code", {}, p.name), p.in, typeOf(p.schema), p.required ? "yes" : "", p.description || ""])));
  }
  if (op.requestBody) {
    body.append(el("h4", {}, "Request body"));
    body.append(table(["media type", "schema"],
      Object.entries(op.requestBody.content || {}).map(([m, c]) => [el("code", {}, m), typeOf(c.schema)])));
  }
  body.append(el("h4", {}, "Responses"));
  body.append(table(["status", "description", "media types"],
    Object.entries(op.responses || {}).map(([code, r]) => {
      const media = el("span", {});
      Object.entries(r.content || {}).forEach(([m, c], i) => { if (i) media.append("; "); media.append(el("code", {}, m), " ", typeOf(c.schema)); });
      return [el("code", {}, code), r.description || "", media];
    })));
  const summary = el("summary", {}, el("span", { class: "method " + method }, method), path,
    el("span", { class: "tag" }, (op.tags || []).join(", ") + (op.summary ? " — " + op.summary : "")));
  const d = el("details", { "data-search": (method + " " + path + " " + (op.tags || []).join(" ") + " " + (op.summary || "") + " " + (op.description || "")).toLowerCase() }, summary, body);
  return d;
}

function schema(name, s) {
  const body = el("div", {});
  if (s.description) body.append(el("p", {}, s.description));
  const required = new Set(s.required || []);
  const props = Object.entries(s.properties || {});
  if (props.length) {
    body.append(table(["property", "type", "required", "description"],
      props.map(([k, p]) => [el("code", {}, k), typeOf(p), required.has(k) ? "yes" : "", p.description || ""])));
  } else {
    body.append(el("p", {}, typeOf(s)));
  }
  return el("details", { id: "schema-" + name, "data-search": (name + " " + (s.description || "")).toLowerCase() },
    el("summary", {}, name), body);
}

async function main() {
  const doc = await (await fetch("/openapi.json")).json();
  const info = document.getElementById("info");
  info.textContent = `${doc.info.title} ${doc.info.version} — OpenAPI ${doc.openapi}. ` + (doc.info.description || "");
  const ops = document.getElementById("operations");
  for (const [path, item] of Object.entries(doc.paths)) {
    for (const [method, op] of Object.entries(item)) {
      if (typeof op === "object" && op.responses) ops.append(operation(path, method, op));
    }
  }
  const schemas = document.getElementById("schemas");
  for (const [name, s] of Object.entries((doc.components || {}).schemas || {})) schemas.append(schema(name, s));
  document.getElementById("filter").addEventListener("input", (e) => {
    const q = e.target.value.trim().toLowerCase();
    for (const d of document.querySelectorAll("details[data-search]")) {
      d.classList.toggle("hidden", q !== "" && !d.dataset.search.includes(q));
    }
  });
  if (location.hash) document.querySelector(location.hash)?.setAttribute("open", "");
}

main().catch((e) => { document.getElementById("info").textContent = "Could not read /openapi.json: " + e; });
