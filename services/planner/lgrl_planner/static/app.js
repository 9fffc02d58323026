// LGRL trace viewer: runs -> episodes -> decisions, read from the planner's /v1 API.
//
// Rules this file keeps:
// - Every text that comes from a trace reaches the page through textContent or a text node
//   (the el() helper); nothing here assigns innerHTML, so a mission holding <script> is text.
// - The whole view state lives in the URL hash (#run=..&episode=..&backend=..&cached=..&trace=..),
//   so a link to any view, filters included, can be shared and reloads to the same view.
// - The bearer token, if the planner needs one, stays in this tab's sessionStorage.
"use strict";

const TOKEN_KEY = "lgrl.planner.token";
const PAGE_LIMIT = 200;     // traces per /v1/traces request
const MAX_PAGES = 50;       // at most PAGE_LIMIT * MAX_PAGES decisions per view
const STATE_KEYS = ["run", "episode", "backend", "cached", "trace", "q"];

class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

// --- DOM ------------------------------------------------------------------------------------

// el("a", {href: "#x", class: "c"}, "text", childNode, ...): children that are not nodes become
// text nodes, so data can never become markup.
function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === undefined || value === null || value === false) continue;
    if (key === "class") node.className = value;
    else if (key === "text") node.textContent = String(value);
    else if (key === "open") node.open = Boolean(value);
    else node.setAttribute(key, String(value));
  }
  for (const child of children.flat()) {
    if (child === undefined || child === null || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

function clear(node) {
  while (node.firstChild) node.removeChild(node.firstChild);
}

function setStatus(text, kind) {
  const status = document.getElementById("status");
  status.textContent = text || "";
  status.className = "status" + (kind ? " " + kind : "");
}

// --- URL state ------------------------------------------------------------------------------

function readState() {
  const params = new URLSearchParams(location.hash.replace(/^#/, ""));
  const state = {};
  for (const key of STATE_KEYS) {
    const value = params.get(key);
    if (value) state[key] = value;
  }
  return state;
}

function hashOf(state) {
  const params = new URLSearchParams();
  for (const key of STATE_KEYS) if (state[key]) params.set(key, state[key]);
  const text = params.toString();
  return "#" + text;
}

function link(state, text, attrs) {
  return el("a", Object.assign({href: hashOf(state)}, attrs || {}), text);
}

function filtersOf(state) {
  const out = {};
  for (const key of ["backend", "cached", "q"]) if (state[key]) out[key] = state[key];
  return out;
}

// --- API ------------------------------------------------------------------------------------

async function api(path, params) {
  const url = new URL(path, location.origin);
  for (const [key, value] of Object.entries(params || {})) {
    if (value !== undefined && value !== null && value !== "") url.searchParams.set(key, value);
  }
  const headers = {Accept: "application/json"};
  const token = sessionStorage.getItem(TOKEN_KEY);
  if (token) headers.Authorization = "Bearer " + token;
  const response = await fetch(url, {headers});
  if (!response.ok) {
    let detail = response.statusText;
    try {
      const body = await response.json();  // the planner's errors: {error, detail, status}
      const more = typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail ?? "");
      detail = [body.error, more].filter((s) => s && s !== '""').join(": ") || detail;
    } catch (_) { /* not JSON: keep the status text */ }
    if (response.status === 401 || response.status === 403) {
      throw new ApiError(response.status, "the planner wants a bearer token (paste one above): " + detail);
    }
    throw new ApiError(response.status, `${url.pathname} answered ${response.status}: ${detail}`);
  }
  return response.json();
}

// All decisions that match the query, following next_cursor (the API pages newest first).
async function allTraces(query) {
  const traces = [];
  let cursor = null;
  for (let page = 0; page < MAX_PAGES; page++) {
    const body = await api("/v1/traces", Object.assign({limit: PAGE_LIMIT, cursor}, query));
    traces.push(...(body.traces || []));
    cursor = body.next_cursor;
    if (!cursor) return {traces, truncated: false};
  }
  return {traces, truncated: true};
}

function traceQuery(state) {
  const query = {run_id: state.run};
  if (state.episode) query.episode_id = state.episode;
  if (state.backend) query.backend = state.backend;
  if (state.cached) query.cached = state.cached;
  return query;
}

// Decisions of an episode in the order they were made: by step, then by time.
function inOrder(traces) {
  return traces.slice().sort((a, b) => (a.step - b.step) || (a.ts - b.ts));
}

// --- formatting -----------------------------------------------------------------------------

function time(ts) {
  if (typeof ts !== "number") return "";
  return new Date(ts * 1000).toISOString().replace("T", " ").replace(/\.\d+Z$/, "Z");
}

function ms(value) {
  return typeof value === "number" ? value.toFixed(1) + " ms" : "";
}

function json(value) {
  return JSON.stringify(value, null, 2);
}

function badge(text, kind) {
  return el("span", {class: "badge " + (kind || "")}, text);
}

function table(headers, rows, attrs) {
  return el("table", attrs || {},
    el("thead", {}, el("tr", {}, headers.map((h) => el("th", {}, h)))),
    el("tbody", {}, rows));
}

// --- views ----------------------------------------------------------------------------------

function crumbs(state, extra) {
  const nav = document.getElementById("crumbs");
  clear(nav);
  const keep = filtersOf(state);
  nav.append(link(keep, "runs"));
  if (state.run) nav.append(" / ", link(Object.assign({run: state.run}, keep), state.run, {class: "crumb-run"}));
  if (state.episode) {
    nav.append(" / ", link(Object.assign({run: state.run, episode: state.episode}, keep), state.episode, {class: "crumb-episode"}));
  }
  if (extra) nav.append(" / ", extra);
}

async function viewRuns(view, state) {
  crumbs(state);
  const body = await api("/v1/runs");
  const runs = Array.isArray(body) ? body : (body.runs || []);
  const keep = filtersOf(state);
  view.append(el("h2", {}, `Runs (${runs.length})`));
  if (!runs.length) {
    view.append(el("p", {class: "muted"}, "No decisions recorded yet: point a trainer at this planner (--planner-url)."));
    return;
  }
  const rows = runs.map((r) => el("tr", {class: "run-row"},
    el("td", {}, link(Object.assign({run: r.run_id}, keep), r.run_id, {class: "run-link"})),
    el("td", {class: "num"}, r.episodes ?? ""),
    el("td", {class: "num"}, r.decisions ?? ""),
    el("td", {class: "num"}, r.cached ?? ""),
    el("td", {}, time(r.first_seen)),
    el("td", {}, time(r.last_seen))));
  view.append(table(["run", "episodes", "decisions", "cache hits", "first decision", "last decision"], rows, {id: "runs"}));
}

function episodesOf(traces) {
  const byId = new Map();
  for (const t of traces) {
    let e = byId.get(t.episode_id);
    if (!e) {
      e = {id: t.episode_id, env: t.env_id, mission: (t.world || {}).mission, n: 0, hits: 0, invalid: 0,
        first: t.ts, last: t.ts, lastStep: t.step, backends: new Set()};
      byId.set(t.episode_id, e);
    }
    e.n += 1;
    e.hits += t.cached ? 1 : 0;
    e.invalid += t.valid === false ? 1 : 0;
    e.backends.add(t.backend);
    if (t.ts < e.first) { e.first = t.ts; e.mission = (t.world || {}).mission; }
    if (t.ts > e.last) e.last = t.ts;
    e.lastStep = Math.max(e.lastStep, t.step);
  }
  return [...byId.values()].sort((a, b) => a.first - b.first);
}

async function viewRun(view, state) {
  crumbs(state);
  const {traces, truncated} = await allTraces(traceQuery(state));
  fillBackends(traces);
  const needle = (state.q || "").toLowerCase();
  const episodes = episodesOf(traces).filter((e) => !needle || String(e.id).toLowerCase().includes(needle));
  view.append(el("h2", {}, `Run ${state.run}: ${episodes.length} episodes, ${traces.length} decisions`));
  if (truncated) view.append(el("p", {class: "warn"}, `showing the newest ${traces.length} decisions only`));
  if (!episodes.length) {
    view.append(el("p", {class: "muted"}, "No decisions match these filters."));
    return;
  }
  const keep = filtersOf(state);
  const rows = episodes.map((e) => el("tr", {class: "episode-row"},
    el("td", {}, link(Object.assign({run: state.run, episode: e.id}, keep), e.id, {class: "episode-link"})),
    el("td", {}, e.env),
    el("td", {class: "mission"}, e.mission ?? ""),
    el("td", {class: "num"}, e.n),
    el("td", {class: "num"}, e.lastStep),
    el("td", {class: "num"}, e.hits),
    el("td", {class: "num"}, e.invalid),
    el("td", {}, [...e.backends].join(", ")),
    el("td", {}, time(e.first))));
  view.append(table(["episode", "env", "mission", "decisions", "last step", "cache hits", "invalid", "backends", "started"],
    rows, {id: "episodes"}));
}

function section(title, content, attrs) {
  if (content === undefined || content === null || content === "" || (Array.isArray(content) && !content.length)) {
    return null;
  }
  const body = typeof content === "string" ? el("pre", {}, content) : content;
  return el("details", Object.assign({class: "field"}, attrs || {}), el("summary", {}, title), body);
}

// One decision; `alone` (a decision shown outside its episode) also repeats the mission.
function decisionCard(t, index, state, open, alone) {
  const keep = filtersOf(state);
  const here = Object.assign({run: t.run_id, episode: t.episode_id, trace: t.id}, keep);
  const subgoal = t.subgoal || (t.parsed_subgoal && t.parsed_subgoal.text) || "(no subgoal)";
  const head = el("div", {class: "decision-head"},
    el("span", {class: "decision-index"}, `#${index + 1}`),
    el("span", {class: "decision-step"}, `step ${t.step}`),
    el("span", {class: "decision-subgoal"}, subgoal),
    badge(t.backend + (t.model ? ` (${t.model})` : ""), "backend"),
    t.cached ? badge("cache hit", "hit") : badge("fresh", "miss"),
    t.valid === false ? badge("invalid", "bad") : badge("valid", "ok"),
    badge(ms(t.latency_ms), "latency"),
    link(here, "link", {class: "decision-link", title: "link to this decision"}));
  const facts = el("dl", {class: "facts"},
    el("dt", {}, "validation"), el("dd", {class: "validation"}, t.validation ?? ""),
    el("dt", {}, "tokens"), el("dd", {}, `${t.prompt_tokens ?? 0} prompt + ${t.completion_tokens ?? 0} completion`),
    el("dt", {}, "retries"), el("dd", {}, String(t.retries ?? 0)),
    el("dt", {}, "time"), el("dd", {}, time(t.ts)),
    el("dt", {}, "trace id"), el("dd", {class: "trace-id"}, t.id),
    t.source_trace_id ? [el("dt", {}, "answer reused from"),
      el("dd", {}, link(Object.assign({trace: t.source_trace_id}, keep), t.source_trace_id))] : null,
    t.prompt_version ? [el("dt", {}, "prompt version"), el("dd", {}, t.prompt_version)] : null);
  const plan = (t.plan || []).map((s) => (s && s.text) || json(s));
  const fields = el("div", {class: "decision-fields"},
    section("description", t.description, {open: true}),
    section("prompt", t.prompt, {open}),
    section("reasoning", t.reasoning, {open}),
    section("raw answer", t.raw_completion, {open}),
    section("parsed subgoal", t.parsed_subgoal ? json(t.parsed_subgoal) : null, {open}),
    section("plan", plan.length ? el("ol", {}, plan.map((p) => el("li", {}, p))) : null, {open}),
    section("errors", (t.errors || []).length ? el("ul", {}, t.errors.map((e) => el("li", {}, e))) : null, {open: true}),
    section("fallbacks", (t.fallbacks || []).length ? t.fallbacks.join(" -> ") : null),
    section("attempts", (t.attempts || []).length ? json(t.attempts) : null),
    section("world state", t.world ? json(t.world) : null));
  return el("li", {class: "decision" + (open ? " selected" : ""), id: "d-" + t.id, "data-step": t.step},
    head,
    alone ? el("p", {class: "mission-line"}, el("span", {class: "muted"}, "mission: "),
      el("span", {class: "mission"}, (t.world || {}).mission ?? "")) : null,
    facts,
    el("div", {class: "decision-body"}, drawWorld(t), fields));
}

// The world as the planner saw it (world.js), beside the fields; a world that cannot be drawn
// says so in the card and leaves the rest of the view standing.
function drawWorld(t) {
  if (!t.world || !t.world.agent) return null;
  try {
    return worldFigure(t.world, t.parsed_subgoal);
  } catch (error) {
    return el("p", {class: "warn world-error"}, "could not draw this world state: " + (error.message || error));
  }
}

async function viewEpisode(view, state) {
  crumbs(state);
  const {traces, truncated} = await allTraces(traceQuery(state));
  fillBackends(traces);
  const ordered = inOrder(traces);
  const first = ordered[0] || {};
  view.append(el("h2", {}, `Episode ${state.episode}`),
    el("p", {class: "episode-facts"},
      el("span", {}, `${ordered.length} decisions`), " · ",
      el("span", {}, first.env_id || ""), " · ",
      el("span", {class: "muted"}, "mission: "), el("span", {class: "mission", id: "episode-mission"}, (first.world || {}).mission ?? "")));
  if (truncated) view.append(el("p", {class: "warn"}, `showing the newest ${traces.length} decisions only`));
  if (!ordered.length) {
    view.append(el("p", {class: "muted"}, "No decisions match these filters."));
    return;
  }
  const list = el("ol", {class: "decisions", id: "decisions"},
    ordered.map((t, i) => decisionCard(t, i, state, t.id === state.trace)));
  view.append(list);
}

async function viewTrace(view, state) {
  const t = await api("/v1/traces/" + encodeURIComponent(state.trace));
  const keep = filtersOf(state);
  crumbs({}, el("span", {}, "decision " + t.id));
  view.append(el("h2", {}, "Decision"),
    el("p", {}, "run ", link(Object.assign({run: t.run_id}, keep), t.run_id, {class: "run-link"}),
      ", episode ", link(Object.assign({run: t.run_id, episode: t.episode_id, trace: t.id}, keep), t.episode_id, {class: "episode-link"})),
    el("ol", {class: "decisions", id: "decisions"}, decisionCard(t, 0, {}, true, true)));
}

// --- filters, token, routing ----------------------------------------------------------------

function fillBackends(traces) {
  const list = document.getElementById("backend-names");
  const names = new Set([...list.children].map((o) => o.value));
  for (const t of traces) {
    if (!names.has(t.backend)) {
      names.add(t.backend);
      list.append(el("option", {value: t.backend}));
    }
  }
}

function syncFilterForm(state) {
  document.getElementById("f-backend").value = state.backend || "";
  document.getElementById("f-cached").value = state.cached || "";
  document.getElementById("f-episode").value = state.q || "";
  const share = document.getElementById("share-link");
  share.setAttribute("href", location.pathname + hashOf(state));
}

function applyFilters(event) {
  event.preventDefault();
  const state = readState();
  state.backend = document.getElementById("f-backend").value.trim();
  state.cached = document.getElementById("f-cached").value;
  state.q = document.getElementById("f-episode").value.trim();
  delete state.trace;
  location.hash = hashOf(state);
}

function showTokenState() {
  const has = Boolean(sessionStorage.getItem(TOKEN_KEY));
  document.getElementById("token-state").textContent = has ? "token set for this tab" : "no token";
}

function setupToken() {
  document.getElementById("token-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const input = document.getElementById("token-input");
    const value = input.value.trim();
    if (value) sessionStorage.setItem(TOKEN_KEY, value);
    input.value = "";
    showTokenState();
    render();
  });
  document.getElementById("token-clear").addEventListener("click", () => {
    sessionStorage.removeItem(TOKEN_KEY);
    showTokenState();
    render();
  });
  showTokenState();
}

let renderCount = 0;

async function render() {
  const mine = ++renderCount;
  const state = readState();
  syncFilterForm(state);
  const view = document.getElementById("view");
  const next = el("div", {});
  document.body.dataset.state = "loading";
  setStatus("loading…");
  try {
    if (state.run && state.episode) await viewEpisode(next, state);
    else if (state.run) await viewRun(next, state);
    else if (state.trace) await viewTrace(next, state);
    else await viewRuns(next, state);
    if (mine !== renderCount) return;  // a newer view was asked for meanwhile
    clear(view);
    view.append(next);
    const selected = state.trace && document.getElementById("d-" + state.trace);
    if (selected) selected.scrollIntoView({block: "start"});
    setStatus("");
    document.body.dataset.state = "ready";
  } catch (error) {
    if (mine !== renderCount) return;
    clear(view);
    setStatus(error.message || String(error), "error");
    document.body.dataset.state = "error";
  }
}

document.addEventListener("DOMContentLoaded", () => {
  setupToken();
  document.getElementById("filters").addEventListener("submit", applyFilters);
  window.addEventListener("hashchange", render);
  render();
});
