// RDSS live dashboard. Plain browser JavaScript (no build step); charts by the vendored uPlot.
// Data: the /v1 HTTP routes for the initial state and for readings (they carry the measured MAP),
// the session's WebSocket for recommendations, alarms and jobs as they happen. A dropped socket
// reconnects with back-off and since_seq, so the server replays what was missed (frames are keyed
// by id here too, so a replay never shows anything twice).
"use strict";

const KEEP = 500; // readings and recommendations kept per chart (50 min at 6 s; one page of the API)
const RECONNECT_MAX_MS = 10000;
const LEVEL_RANK = { info: 0, warning: 1, urgent: 2 };

const state = {
  token: sessionStorage.getItem("rdss-token"),
  ackBy: sessionStorage.getItem("rdss-ack-by") || "",
  me: null,
  listTimer: null,
  cur: null, // the open session's view
};

const $ = (sel) => document.querySelector(sel);
const fmt = (v, d = 1) => (v === null || v === undefined || !isFinite(v) ? "–" : Number(v).toFixed(d));
const tsec = (iso) => Date.parse(iso) / 1000;
const clock = (iso) => (iso ? new Date(iso).toLocaleTimeString() : "");

class ApiError extends Error {
  constructor(status, body) {
    super(body && body.detail ? `${status} ${body.error}: ${body.detail}` : `HTTP ${status}`);
    this.status = status;
  }
}

async function api(path, options = {}) {
  const headers = { Authorization: `Bearer ${state.token}` };
  if (options.body !== undefined) headers["Content-Type"] = "application/json";
  const response = await fetch(path, {
    method: options.method || "GET",
    headers,
    body: options.body === undefined ? undefined : JSON.stringify(options.body),
  });
  const body = response.headers.get("content-type")?.includes("json") ? await response.json() : null;
  if (!response.ok) throw new ApiError(response.status, body);
  return body;
}

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v);
  }
  for (const child of children) node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  return node;
}

// ---------------------------------------------------------------- login and routing

async function login(token) {
  state.token = token;
  state.me = await api("/dashboard/api/me");
  sessionStorage.setItem("rdss-token", token);
  $("#whoami").textContent = `role: ${state.me.role}` + (state.me.may_acknowledge ? "" : " (read only)");
}

function show(section) {
  for (const id of ["login", "list", "detail"]) $("#" + id).hidden = id !== section;
}

async function route() {
  if (!state.me) {
    show("login");
    return;
  }
  const match = location.hash.match(/^#\/s\/([\w-]+)$/);
  closeSession();
  if (match) await openSession(match[1]);
  else await openList();
}

// ---------------------------------------------------------------- session list

async function openList() {
  show("list");
  await refreshList();
  state.listTimer = setInterval(() => refreshList().catch(() => {}), 5000);
}

async function refreshList() {
  const page = await api("/v1/sessions?limit=200&status=open");
  const rows = await Promise.all(
    page.items.map(async (s) => {
      const alarms = await api(`/v1/sessions/${s.id}/alarms?active_only=true&limit=50`).catch(() => ({ items: [] }));
      return { s, alarms: alarms.items };
    })
  );
  const tbody = $("#sessions tbody");
  tbody.replaceChildren(
    ...rows.map(({ s, alarms }) =>
      el(
        "tr",
        { "data-session": s.id, onclick: () => (location.hash = `#/s/${s.id}`) },
        el("td", {}, s.patient_label),
        el("td", {}, s.id),
        el("td", {}, s.status),
        el("td", {}, s.mode),
        el("td", {}, s.readings_count),
        el("td", {}, s.model_version),
        el("td", { class: alarms.length ? "error" : "" }, alarms.length ? alarms.map((a) => `${a.type} (${a.level})`).join(", ") : "none")
      )
    )
  );
  if (!rows.length) tbody.append(el("tr", {}, el("td", { colspan: 7 }, "no open sessions")));
}

// ---------------------------------------------------------------- one session

function closeSession() {
  clearInterval(state.listTimer);
  const cur = state.cur;
  if (!cur) return;
  cur.closed = true;
  clearInterval(cur.timer);
  clearTimeout(cur.reconnectTimer);
  if (cur.ws) cur.ws.close();
  for (const chart of [cur.mapChart, cur.rateChart]) chart && chart.destroy();
  state.cur = null;
}

async function openSession(id) {
  show("detail");
  const session = await api(`/v1/sessions/${id}`);
  const cur = {
    id,
    session,
    readings: [],
    lastReadingSeq: -1,
    recs: new Map(), // after_seq -> recommendation
    lastRecSeq: -1,
    alarms: new Map(),
    jobs: new Map(),
    versions: [],
    infusions: [],
    ws: null,
    wsOpen: false,
    reconnects: 0,
    backoffMs: 500,
    lastFrameAt: null,
    fetching: null,
    closed: false,
  };
  state.cur = cur;
  $("#title").textContent = session.patient_label;
  $("#session-id").textContent = `${session.id} · ${session.controller} · ${session.mode} · target ${session.target_map_mmhg} / floor ${session.floor_map_mmhg} mmHg`;
  const since = Math.max(-1, (session.last_seq ?? -1) - KEEP);
  const [recs, alarms] = await Promise.all([
    api(`/v1/sessions/${id}/recommendations?since_seq=${since}&limit=${KEEP}`),
    api(`/v1/sessions/${id}/alarms?limit=200`),
  ]);
  for (const r of recs.items) addRec(r);
  for (const a of alarms.items) cur.alarms.set(a.id, a);
  await Promise.all([fetchReadings(cur, since), fetchJobs(cur), fetchInfusions(cur)]);
  buildCharts(cur);
  render(cur);
  connect(cur);
  // The clock only re-renders (staleness) and catches readings of the warm-up, which no frame announces.
  cur.timer = setInterval(() => {
    render(cur);
    if (!cur.closed && Date.now() - (cur.lastPoll || 0) > 3000) pollAll(cur);
  }, 1000);
}

function addRec(r) {
  const cur = state.cur;
  cur.recs.set(r.after_seq, r);
  cur.lastRecSeq = Math.max(cur.lastRecSeq, r.after_seq);
  if (cur.recs.size > KEEP) cur.recs.delete(cur.recs.keys().next().value);
}

async function fetchReadings(cur, since = cur.lastReadingSeq) {
  // One fetch at a time; a frame arriving meanwhile asks for one more round.
  if (cur.fetching) {
    cur.fetchAgain = true;
    return cur.fetching;
  }
  cur.fetching = (async () => {
    do {
      cur.fetchAgain = false;
      let page;
      do {
        page = await api(`/v1/sessions/${cur.id}/readings?since_seq=${Math.max(since, cur.lastReadingSeq)}&limit=500`);
        for (const r of page.items) {
          if (r.seq > cur.lastReadingSeq) {
            cur.readings.push(r);
            cur.lastReadingSeq = r.seq;
          }
        }
      } while (page.next_since_seq !== null && page.items.length);
      if (cur.readings.length > KEEP) cur.readings.splice(0, cur.readings.length - KEEP);
    } while (cur.fetchAgain);
  })().finally(() => (cur.fetching = null));
  return cur.fetching;
}

async function fetchJobs(cur) {
  const [jobs, versions] = await Promise.all([
    api(`/v1/sessions/${cur.id}/jobs`),
    api(`/v1/sessions/${cur.id}/model-versions`),
  ]);
  for (const j of jobs.items) cur.jobs.set(j.id, j);
  cur.versions = versions.items;
}

async function fetchInfusions(cur) {
  if (cur.infusionsForbidden) return;
  try {
    const page = await api(`/v1/sessions/${cur.id}/infusions?limit=500`);
    cur.infusions = page.items.slice().sort((a, b) => tsec(a.started_at) - tsec(b.started_at));
  } catch (err) {
    if (err.status !== 403) throw err;
    cur.infusionsForbidden = true; // a role that may not list infusions: the delivered rates still show
  }
}

async function pollAll(cur) {
  cur.lastPoll = Date.now();
  try {
    await fetchReadings(cur);
    await fetchInfusions(cur);
    const alarms = await api(`/v1/sessions/${cur.id}/alarms?limit=200`); // acks by others
    for (const a of alarms.items) cur.alarms.set(a.id, a);
    if (!cur.closed) render(cur);
  } catch (err) {
    console.warn("poll failed", err);
  }
}

// ---------------------------------------------------------------- WebSocket with replay

function connect(cur) {
  if (cur.closed) return;
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/v1/sessions/${cur.id}/stream`;
  const ws = new WebSocket(url);
  cur.ws = ws;
  ws.onopen = () => {
    ws.send(JSON.stringify({ type: "auth", token: state.token, since_seq: cur.lastRecSeq }));
  };
  ws.onmessage = (event) => {
    const frame = JSON.parse(event.data);
    cur.lastFrameAt = Date.now();
    if (frame.type === "ready") {
      cur.wsOpen = true;
      cur.backoffMs = 500;
    } else if (frame.type === "recommendation") {
      addRec(frame.recommendation);
      fetchReadings(cur).then(() => render(cur)).catch(() => {});
      fetchInfusions(cur).catch(() => {});
    } else if (frame.type === "alarm") {
      cur.alarms.set(frame.alarm.id, frame.alarm);
    } else if (frame.type === "job") {
      cur.jobs.set(frame.job.id, frame.job);
      if (frame.job.status === "SUCCEEDED") fetchJobs(cur).then(() => render(cur)).catch(() => {});
    } else if (frame.type === "error") {
      console.warn("stream error frame", frame);
    }
    render(cur);
  };
  ws.onclose = (event) => {
    cur.wsOpen = false;
    cur.lastClose = event.code;
    if (cur.closed || cur.ws !== ws) return;
    if (event.code === 1008) {
      cur.fatal = "the server refused this token for the stream (1008)";
      render(cur);
      return;
    }
    cur.reconnects += 1;
    const delay = cur.backoffMs;
    cur.backoffMs = Math.min(RECONNECT_MAX_MS, cur.backoffMs * 2);
    cur.reconnectTimer = setTimeout(() => connect(cur), delay);
    render(cur);
  };
}

// ---------------------------------------------------------------- charts

function stepped() {
  return uPlot.paths.stepped({ align: 1 });
}

function markerHook(cur) {
  // Fine-tune finishes and model swaps as vertical lines (green accepted, grey rejected/failed).
  return (u) => {
    const { ctx, bbox } = u;
    ctx.save();
    for (const job of cur.jobs.values()) {
      if (!job.finished_at) continue;
      const x = u.valToPos(tsec(job.finished_at), "x", true);
      if (x < bbox.left || x > bbox.left + bbox.width) continue;
      const accepted = job.result && job.result.accepted;
      ctx.strokeStyle = accepted ? "#0a7d32" : "#888";
      ctx.setLineDash([4, 3]);
      ctx.lineWidth = 1.5 * devicePixelRatio;
      ctx.beginPath();
      ctx.moveTo(x, bbox.top);
      ctx.lineTo(x, bbox.top + bbox.height);
      ctx.stroke();
      ctx.fillStyle = ctx.strokeStyle;
      ctx.font = `${11 * devicePixelRatio}px sans-serif`;
      ctx.fillText(accepted ? "fine-tune ✓" : "fine-tune ✗", x + 3, bbox.top + 12 * devicePixelRatio);
    }
    ctx.restore();
  };
}

function chartWidth() {
  return Math.max(400, $("#detail").clientWidth - 40);
}

function buildCharts(cur) {
  const common = (height) => ({
    width: chartWidth(),
    height,
    scales: { x: { time: true } },
    legend: { live: false },
    hooks: { draw: [markerHook(cur)] },
  });
  cur.mapChart = new uPlot(
    {
      ...common(300),
      series: [
        {},
        { label: "measured MAP", stroke: "#1f4fd1", width: 2, spanGaps: true, points: { show: false } },
        { label: "predicted mean", stroke: "#7b2cbf", width: 2, dash: [6, 4], spanGaps: true, points: { show: false } },
        { label: "band upper", stroke: "rgba(123,44,191,0.35)", width: 1, spanGaps: true, points: { show: false } },
        { label: "band lower (chance constraint)", stroke: "rgba(123,44,191,0.35)", width: 1, spanGaps: true, points: { show: false } },
        { label: "floor", stroke: "#b00020", width: 1.5, dash: [3, 3], points: { show: false } },
        { label: "target", stroke: "#0a7d32", width: 1.5, dash: [8, 4], points: { show: false } },
      ],
      bands: [{ series: [3, 4], fill: "rgba(123,44,191,0.15)" }],
      axes: [{}, { label: "mmHg" }],
    },
    [[], [], [], [], [], [], []],
    $("#map-chart")
  );
  cur.rateChart = new uPlot(
    {
      ...common(200),
      series: [
        {},
        { label: "recommended", stroke: "#c77700", width: 2, paths: stepped(), spanGaps: true, points: { show: false } },
        { label: "enacted (pump records)", stroke: "#0a7d32", width: 2, paths: stepped(), spanGaps: true, points: { show: false } },
        { label: "delivered (reported with readings)", stroke: "#1f4fd1", width: 1, paths: stepped(), spanGaps: true, dash: [2, 2], points: { show: false } },
        { label: "planned (horizon)", stroke: "#c77700", width: 1.5, paths: stepped(), spanGaps: true, dash: [6, 4], points: { show: false } },
      ],
      axes: [{}, { label: "ml/min" }],
    },
    [[], [], [], [], []],
    $("#rate-chart")
  );
  window.addEventListener("resize", () => {
    for (const chart of [cur.mapChart, cur.rateChart]) chart && chart.setSize({ width: chartWidth(), height: chart.height });
  });
}

function mapData(cur) {
  const s = cur.session;
  const cols = new Map(); // t -> [map, mean, upper, lower]
  const put = (t, i, v) => {
    if (!cols.has(t)) cols.set(t, [null, null, null, null]);
    cols.get(t)[i] = v;
  };
  for (const r of cur.readings) put(tsec(r.time), 0, r.map_mmhg);
  const rec = latestRec(cur);
  if (rec && rec.horizon.length) {
    const t0 = tsec(rec.reading_time);
    const last = cur.readings.find((r) => r.seq === rec.after_seq);
    if (last) put(t0, 1, last.map_mmhg); // the predicted mean starts at the reading it was made after
    for (const h of rec.horizon) {
      const t = t0 + h.time_offset_min * 60;
      const half = h.predicted_map_mean_mmhg - h.lower_bound_mmhg;
      put(t, 1, h.predicted_map_mean_mmhg);
      put(t, 2, h.predicted_map_mean_mmhg + half);
      put(t, 3, h.lower_bound_mmhg);
    }
  }
  const ts = [...cols.keys()].sort((a, b) => a - b);
  const col = (i) => ts.map((t) => cols.get(t)[i]);
  return [ts, col(0), col(1), col(2), col(3), ts.map(() => s.floor_map_mmhg), ts.map(() => s.target_map_mmhg)];
}

function rateData(cur) {
  const cols = new Map();
  const put = (t, i, v) => {
    if (!cols.has(t)) cols.set(t, [null, null, null, null]);
    cols.get(t)[i] = v;
  };
  for (const r of cur.recs.values()) put(tsec(r.reading_time), 0, r.rate_ml_min);
  for (const inf of cur.infusions) put(tsec(inf.started_at), 1, inf.rate_ml_min);
  for (const r of cur.readings) if (r.delivered_rate_ml_min !== null) put(tsec(r.time), 2, r.delivered_rate_ml_min);
  const rec = latestRec(cur);
  if (rec) {
    // The plan over the horizon: step k's rate applies from the reading time + (k-1) intervals.
    const t0 = tsec(rec.reading_time);
    const dt = rec.horizon.length ? rec.horizon[0].time_offset_min * 60 : 0;
    for (const h of rec.horizon) put(t0 + h.time_offset_min * 60 - dt, 3, h.planned_rate_ml_min);
    if (rec.horizon.length) put(t0 + rec.horizon[rec.horizon.length - 1].time_offset_min * 60, 3, rec.horizon[rec.horizon.length - 1].planned_rate_ml_min);
  }
  const ts = [...cols.keys()].sort((a, b) => a - b);
  const col = (i) => ts.map((t) => cols.get(t)[i]);
  return [ts, col(0), col(1), col(2), col(3)];
}

function latestRec(cur) {
  return cur.recs.size ? cur.recs.get(cur.lastRecSeq) : null;
}

// ---------------------------------------------------------------- rendering

function staleness(cur) {
  const rec = latestRec(cur);
  const now = Date.now();
  const staleAlarm = [...cur.alarms.values()].find((a) => a.type === "stale_data" && a.active);
  if (cur.fatal) return { level: "down", text: `STREAM CLOSED: ${cur.fatal}` };
  if (!cur.wsOpen) {
    return { level: "down", text: `STREAM DISCONNECTED — reconnecting (attempt ${cur.reconnects}); values below may be out of date` };
  }
  const last = cur.readings.length ? cur.readings[cur.readings.length - 1] : null;
  if (rec && Date.parse(rec.valid_until) <= now) {
    const age = last ? Math.round((now - Date.parse(last.time)) / 1000) : null;
    return { level: "down", text: `STALE: no new reading for ${age ?? "?"} s — the recommendation expired at ${clock(rec.valid_until)}; do not act on it` };
  }
  if (staleAlarm && (!last || Date.parse(last.time) <= Date.parse(staleAlarm.created_at))) {
    return { level: "warn", text: `STALE DATA alarm since ${clock(staleAlarm.created_at)}` };
  }
  return null;
}

function render(cur) {
  if (cur.closed || !cur.mapChart) return;
  const rec = latestRec(cur);
  const last = cur.readings.length ? cur.readings[cur.readings.length - 1] : null;
  const enacted = cur.infusions.length ? cur.infusions[cur.infusions.length - 1].rate_ml_min : last?.delivered_rate_ml_min;
  $("#num-map").textContent = fmt(last?.map_mmhg);
  $("#num-rate").textContent = fmt(rec?.rate_ml_min);
  $("#num-enacted").textContent = fmt(enacted);
  $("#num-margin").textContent = fmt(rec?.min_margin_mmhg);
  $("#num-seq").textContent = last ? last.seq : "–";
  $("#num-age").textContent = last ? `at ${clock(last.time)}` : "";
  $("#stream-state").textContent = cur.wsOpen ? "live" : "down";
  $("#stream-state").className = "v " + (cur.wsOpen ? "live" : "down");
  $("#stream-detail").textContent = `reconnects ${cur.reconnects}` + (cur.lastFrameAt ? ` · last frame ${Math.round((Date.now() - cur.lastFrameAt) / 1000)} s ago` : "");
  $("#rec-line").textContent = rec
    ? `${rec.controller} · ${rec.mode} · model ${rec.model_version}` +
      (rec.fallback ? ` · FALLBACK: ${rec.fallback_reason}` : "") +
      (rec.caps_bound.length ? ` · caps: ${rec.caps_bound.map((c) => c.code).join(", ")}` : "") +
      ` · solve ${fmt(rec.solver.solve_ms, 1)} ms`
    : "warming up: no recommendation yet";

  const stale = staleness(cur);
  const banner = $("#stale-banner");
  banner.hidden = !stale;
  banner.textContent = stale ? stale.text : "";
  banner.className = "banner" + (stale && stale.level === "warn" ? " warn" : "");
  $("#numbers").classList.toggle("stale", Boolean(stale && stale.level === "down"));

  cur.mapChart.setData(mapData(cur));
  cur.rateChart.setData(rateData(cur));
  renderAlarms(cur);
  renderJobs(cur);
}

function renderAlarms(cur) {
  const alarms = [...cur.alarms.values()].sort((a, b) => (b.created_at > a.created_at ? 1 : -1));
  $("#alarms tbody").replaceChildren(
    ...alarms.slice(0, 50).map((a) =>
      el(
        "tr",
        { class: `level-${a.level}`, "data-alarm": a.id },
        el("td", {}, clock(a.created_at)),
        el("td", {}, a.type),
        el("td", {}, a.level),
        el("td", {}, a.message),
        el("td", { class: "alarm-state" }, a.active ? "ACTIVE" : `ack by ${a.acknowledged_by} ${clock(a.acknowledged_at)}`),
        el("td", {}, a.active && state.me.may_acknowledge ? el("button", { class: "ack", onclick: () => acknowledge(cur, a) }, "Acknowledge") : "")
      )
    )
  );
}

async function acknowledge(cur, alarm) {
  const by = state.ackBy || `dashboard (${state.me.role})`;
  try {
    const updated = await api(`/v1/alarms/${alarm.id}/ack`, { method: "POST", body: { by, silence_min: 0 } });
    cur.alarms.set(updated.id, updated);
  } catch (err) {
    alert(`acknowledge failed: ${err.message}`);
  }
  render(cur);
}

function renderJobs(cur) {
  const jobs = [...cur.jobs.values()].sort((a, b) => (b.created_at > a.created_at ? 1 : -1));
  $("#jobs tbody").replaceChildren(
    ...jobs.map((j) => {
      const res = j.result;
      const text = res ? `${res.accepted ? "accepted" : "rejected"} · RMSE ${fmt(res.rmse_before_mmhg, 2)} → ${fmt(res.rmse_after_mmhg, 2)} mmHg` : j.error || "";
      return el("tr", {}, el("td", {}, clock(j.finished_at || j.created_at)), el("td", {}, `${j.trigger}${j.slot_min !== null ? ` @${j.slot_min} min` : ""}`), el("td", {}, j.status), el("td", {}, text));
    })
  );
  if (!jobs.length) $("#jobs tbody").append(el("tr", {}, el("td", { colspan: 4 }, "no fine-tunes yet")));
  $("#versions tbody").replaceChildren(
    ...cur.versions.map((v) => el("tr", {}, el("td", {}, clock(v.created_at)), el("td", {}, v.version), el("td", {}, v.source)))
  );
}

// ---------------------------------------------------------------- start

$("#login-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  state.ackBy = $("#ack-by").value.trim();
  sessionStorage.setItem("rdss-ack-by", state.ackBy);
  try {
    await login($("#token").value.trim());
    $("#login-error").textContent = "";
    await route();
  } catch (err) {
    $("#login-error").textContent = err.status === 401 ? "unknown or revoked token" : err.message;
  }
});
$("#back").addEventListener("click", (event) => {
  event.preventDefault();
  location.hash = "";
});
window.addEventListener("hashchange", () => route().catch((err) => console.error(err)));

(async () => {
  if (state.token) {
    try {
      await login(state.token);
    } catch {
      state.token = null;
      sessionStorage.removeItem("rdss-token");
    }
  }
  await route();
})();

// For tests and the curious: the live state, and a way to cut the stream (it must come back).
window.rdssDashboard = {
  state,
  points: () => (state.cur && state.cur.mapChart ? state.cur.mapChart.data[0].length : 0),
  measuredPoints: () => (state.cur && state.cur.mapChart ? state.cur.mapChart.data[1].filter((v) => v !== null).length : 0),
  horizonPoints: () => (state.cur && state.cur.mapChart ? state.cur.mapChart.data[2].filter((v) => v !== null).length : 0),
  dropStream: () => state.cur && state.cur.ws && state.cur.ws.close(),
};
