// The run viewer (analysis/viewer.py writes it into the page with the data; no library).
// window.viewer exposes the drawn state for tests: viewer.state after every draw.
(function () {
  "use strict";
  const DATA = JSON.parse(document.getElementById("viewer-data").textContent);
  const NET = DATA.network;
  const PHASES = DATA.phases;
  const OCC_COLOURS = ["#8c8c8c", "#56B4E9", "#CC79A7"];  // 0, 1, 2 aboard (Okabe-Ito)
  const PHASE_COLOURS = {waiting: "#D55E00", assigned: "#E69F00", riding: "#0072B2",
                         completed: "#009E73", cancelled: "#000000"};
  const FINAL_PHASE = {completed: "completed", cancelled: "cancelled", waiting_at_end: "waiting",
                       assigned_at_end: "assigned", riding_at_end: "riding",
                       zero_length: "cancelled", lost: "cancelled"};
  const ROUTE_COLOURS = {planned: "#E69F00", shortest: "#0072B2"};
  const CURVE_COLOURS = {taxis_empty: OCC_COLOURS[0], taxis_one_aboard: OCC_COLOURS[1],
                         taxis_two_aboard: OCC_COLOURS[2], space_mean_speed_mps: "#000000",
                         planner_speed_mps: "#E69F00", requests_waiting: "#D55E00",
                         cancelled_total: "#555555"};
  const RECENT_S = 300;  // completed / cancelled requests stay on the map this long
  const $ = (id) => document.getElementById(id);
  const map = $("map"), slider = $("slider");

  // -- geometry ---------------------------------------------------------------------------
  const nJ = NET.jx.length;
  let minX = Infinity, maxX = -Infinity, minY = Infinity, maxY = -Infinity;
  for (let j = 0; j < nJ; j++) {
    minX = Math.min(minX, NET.jx[j]); maxX = Math.max(maxX, NET.jx[j]);
    minY = Math.min(minY, NET.jy[j]); maxY = Math.max(maxY, NET.jy[j]);
  }
  for (const s of NET.shape || []) {
    for (let k = 0; k < s.length; k += 2) {
      minX = Math.min(minX, s[k]); maxX = Math.max(maxX, s[k]);
      minY = Math.min(minY, s[k + 1]); maxY = Math.max(maxY, s[k + 1]);
    }
  }
  const view = {scale: 1, ox: 0, oy: 0};
  function fitView() {
    const w = map.clientWidth, h = map.clientHeight, pad = 20;
    view.scale = Math.min((w - 2 * pad) / Math.max(maxX - minX, 1),
                          (h - 2 * pad) / Math.max(maxY - minY, 1));
    view.ox = (w - view.scale * (maxX - minX)) / 2 - view.scale * minX;
    view.oy = (h + view.scale * (maxY - minY)) / 2 + view.scale * minY;
  }
  function toScreen(x, y) { return [view.ox + view.scale * x, view.oy - view.scale * y]; }
  function edgeMid(e) {
    if (NET.mx) return [NET.mx[e], NET.my[e]];
    const a = NET.ef[e], b = NET.et[e];
    return [(NET.jx[a] + NET.jx[b]) / 2, (NET.jy[a] + NET.jy[b]) / 2];
  }
  // an edge as SUMO draws it (its shape), else straight between its junctions
  function traceEdge(ctx, e) {
    const s = NET.shape ? NET.shape[e] : null;
    if (s && s.length >= 4) {
      let p = toScreen(s[0], s[1]);
      ctx.moveTo(p[0], p[1]);
      for (let k = 2; k < s.length; k += 2) { p = toScreen(s[k], s[k + 1]); ctx.lineTo(p[0], p[1]); }
      return;
    }
    const a = toScreen(NET.jx[NET.ef[e]], NET.jy[NET.ef[e]]);
    const b = toScreen(NET.jx[NET.et[e]], NET.jy[NET.et[e]]);
    ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]);
  }

  // -- state ------------------------------------------------------------------------------
  const state = {run: 0, frame: 0, time_s: 0, taxis_drawn: 0, occupancy_drawn: [0, 0, 0],
                 requests_drawn: 0, phase_counts: {}, selected: null, planned_edges: [],
                 shortest_edges: [], cursor_time_s: null, cursor_x: {}, curve_values: {},
                 final: false, draws: 0};
  let run = null, times = [0], markers = [];

  function requestPhase(R, i, t) {
    if (state.final) return FINAL_PHASE[R.status[i]] || "waiting";
    if (R.t[i] === null || t < R.t[i]) return null;
    if (R.cancel[i] !== null && t >= R.cancel[i]) return "cancelled";  // ended unserved (or lost)
    if (R.pickup[i] !== null && t >= R.pickup[i]) {
      return R.dropoff[i] !== null && t >= R.dropoff[i] ? "completed" : "riding";
    }
    if (R.match[i] !== null && t >= R.match[i]) return "assigned";
    return "waiting";
  }
  function finishedAt(R, i, phase) {
    return phase === "completed" ? R.dropoff[i] : phase === "cancelled" ? R.cancel[i] : null;
  }

  // -- map --------------------------------------------------------------------------------
  function sizeCanvas(c) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(c.clientWidth * dpr)), h = Math.max(1, Math.round(c.clientHeight * dpr));
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
    const ctx = c.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return ctx;
  }
  function drawRoute(ctx, edges, colour, width, dash) {
    if (!edges || !edges.length) return;
    ctx.save();
    ctx.strokeStyle = colour; ctx.lineWidth = width; ctx.setLineDash(dash);
    ctx.lineCap = "round"; ctx.lineJoin = "round";
    ctx.beginPath();
    for (const e of edges) traceEdge(ctx, e);
    ctx.stroke();
    ctx.restore();
  }
  function drawMap() {
    const ctx = sizeCanvas(map);
    const w = map.clientWidth, h = map.clientHeight;
    ctx.fillStyle = "#ffffff"; ctx.fillRect(0, 0, w, h);
    ctx.strokeStyle = "#c8c8c8"; ctx.lineWidth = 1;
    ctx.beginPath();
    for (let e = 0; e < NET.ef.length; e++) traceEdge(ctx, e);
    ctx.stroke();
    const t = state.time_s, R = run.requests;
    const sel = state.selected;
    state.planned_edges = sel === null ? [] : (R.planned[sel] || []);
    state.shortest_edges = sel === null ? [] : (R.shortest[sel] || []);
    drawRoute(ctx, state.planned_edges, ROUTE_COLOURS.planned, 6, []);
    drawRoute(ctx, state.shortest_edges, ROUTE_COLOURS.shortest, 2.5, [7, 5]);
    // requests: pick-up = filled square, drop-off = open square
    markers = [];
    const counts = {};
    let drawn = 0;
    for (let i = 0; i < R.id.length; i++) {
      const phase = requestPhase(R, i, t);
      if (phase === null) continue;
      const done = finishedAt(R, i, phase);
      if (!state.final && done !== null && t - done > RECENT_S && i !== sel) continue;
      counts[phase] = (counts[phase] || 0) + 1;
      drawn++;
      const colour = PHASE_COLOURS[phase];
      const p = toScreen(...edgeMid(R.o[i])), q = toScreen(...edgeMid(R.d[i]));
      ctx.fillStyle = colour; ctx.fillRect(p[0] - 3, p[1] - 3, 6, 6);
      ctx.strokeStyle = colour; ctx.lineWidth = 1.5; ctx.strokeRect(q[0] - 3.5, q[1] - 3.5, 7, 7);
      markers.push([p[0], p[1], i], [q[0], q[1], i]);
    }
    state.requests_drawn = drawn;
    state.phase_counts = counts;
    // taxis
    const P = run.positions, occ = [0, 0, 0];
    let taxis = 0;
    if (P) {
      const n = P.taxis.length, base = state.frame * n;
      const selTaxi = sel === null ? "" : R.taxi[sel];
      for (let k = 0; k < n; k++) {
        const x = P.x[base + k], y = P.y[base + k], o = P.occ[base + k];
        if (x === null || y === null || o === null) continue;
        const s = toScreen(x, y);
        ctx.beginPath(); ctx.arc(s[0], s[1], 4.5, 0, 2 * Math.PI);
        ctx.fillStyle = OCC_COLOURS[Math.min(o, 2)]; ctx.fill();
        ctx.lineWidth = 1; ctx.strokeStyle = "#ffffff"; ctx.stroke();
        if (P.taxis[k] === selTaxi) {
          ctx.beginPath(); ctx.arc(s[0], s[1], 9, 0, 2 * Math.PI);
          ctx.lineWidth = 2; ctx.strokeStyle = "#000000"; ctx.stroke();
        }
        occ[Math.min(o, 2)]++; taxis++;
      }
    }
    state.taxis_drawn = taxis;
    state.occupancy_drawn = occ;
    if (sel !== null) {  // rings round the selected request's pick-up and drop-off
      for (const e of [R.o[sel], R.d[sel]]) {
        const s = toScreen(...edgeMid(e));
        ctx.beginPath(); ctx.arc(s[0], s[1], 8, 0, 2 * Math.PI);
        ctx.lineWidth = 2; ctx.strokeStyle = "#000000"; ctx.stroke();
      }
    }
  }

  // -- charts -----------------------------------------------------------------------------
  function niceMax(v) {
    if (!(v > 0)) return 1;
    const p = Math.pow(10, Math.floor(Math.log10(v)));
    for (const m of [1, 2, 2.5, 5, 10]) if (m * p >= v) return m * p;
    return 10 * p;
  }
  function valueAt(ts, ys, t) {  // the last row at or before t
    let lo = 0, hi = ts.length - 1, k = -1;
    while (lo <= hi) { const m = (lo + hi) >> 1; if (ts[m] <= t) { k = m; lo = m + 1; } else hi = m - 1; }
    return k < 0 ? null : ys[k];
  }
  function drawChart(c) {
    const key = c.dataset.chart, C = run.curves;
    const ctx = sizeCanvas(c);
    const w = c.clientWidth, h = c.clientHeight, l = 34, r = 8, top = 30, b = 18;
    ctx.fillStyle = "#ffffff"; ctx.fillRect(0, 0, w, h);
    const cols = Object.keys(DATA.curves).filter((k) => DATA.curves[k][1] === key && C[k]);
    const tMax = Math.max(run.duration_s || 0, C.t.length ? C.t[C.t.length - 1] : 0, times[times.length - 1], 1);
    let yMax = 0;
    for (const k of cols) for (const v of C[k]) if (v !== null && v > yMax) yMax = v;
    yMax = niceMax(yMax);
    const X = (t) => l + (w - l - r) * t / tMax, Y = (v) => h - b - (h - top - b) * v / yMax;
    ctx.strokeStyle = "#999"; ctx.lineWidth = 1;
    ctx.strokeRect(l, top, w - l - r, h - top - b);
    ctx.fillStyle = "#333"; ctx.font = "11px system-ui, sans-serif";
    ctx.textAlign = "right"; ctx.fillText(String(yMax), l - 3, top + 8); ctx.fillText("0", l - 3, h - b);
    ctx.textAlign = "left"; ctx.fillText("0", l, h - 5);
    ctx.textAlign = "right"; ctx.fillText(Math.round(tMax / 60) + " min", w - r, h - 5);
    ctx.textAlign = "left"; ctx.font = "bold 11px system-ui, sans-serif";
    ctx.fillText(c.dataset.title, l, 11);
    const t = state.time_s, values = {};
    let lx = l;
    ctx.font = "11px system-ui, sans-serif";
    for (const k of cols) {
      ctx.strokeStyle = CURVE_COLOURS[k]; ctx.lineWidth = 1.5; ctx.beginPath();
      let pen = false;
      for (let i = 0; i < C.t.length; i++) {
        const v = C[k][i];
        if (v === null) { pen = false; continue; }
        if (pen) ctx.lineTo(X(C.t[i]), Y(v)); else ctx.moveTo(X(C.t[i]), Y(v));
        pen = true;
      }
      ctx.stroke();
      const v = valueAt(C.t, C[k], t);
      values[k] = v;
      const label = DATA.curves[k][0] + " " + (v === null ? "–" : (Math.round(v * 10) / 10));
      ctx.fillStyle = CURVE_COLOURS[k]; ctx.fillRect(lx, 17, 9, 9);
      ctx.fillStyle = "#333"; ctx.fillText(label, lx + 12, 26);
      lx += 18 + ctx.measureText(label).width;
    }
    const cx = X(t);
    ctx.strokeStyle = "#d00000"; ctx.lineWidth = 1.5; ctx.beginPath();
    ctx.moveTo(cx, top); ctx.lineTo(cx, h - b); ctx.stroke();
    state.cursor_x[key] = cx;
    Object.assign(state.curve_values, values);
  }

  // -- panels -----------------------------------------------------------------------------
  function fmtTime(s) {
    if (s === null || s === undefined) return "–";
    const hh = Math.floor(s / 3600), mm = Math.floor(s % 3600 / 60), ss = Math.floor(s % 60);
    return `${hh}:${String(mm).padStart(2, "0")}:${String(ss).padStart(2, "0")}`;
  }
  function fmtM(v) { return v === null || v === undefined ? "–" : (v / 1000).toFixed(2) + " km"; }
  function requestInfo() {
    const i = state.selected, R = run.requests;
    if (i === null) return "Click a pick-up or drop-off on the map, or choose a request.";
    const plan = R.planned[i];
    return [`${R.id[i]}: ${R.status[i]}${R.shared[i] ? ", shared" : ""}${R.taxi[i] ? ", " + R.taxi[i] : ""}`,
      `requested ${fmtTime(R.t[i])}, matched ${fmtTime(R.match[i])}, picked up ${fmtTime(R.pickup[i])}, dropped off ${fmtTime(R.dropoff[i])}`,
      plan ? `planned route (orange): ${plan.length} edges, ${fmtM(R.planned_m[i])}` : "no plan in plans.csv (pooled second rider, or never picked up)",
      `shortest walk (blue, dashed) ${plan ? "between the plan's ends" : "origin → destination"}: ` +
        (R.shortest[i] ? `${R.shortest[i].length} edges, ${fmtM(R.shortest_m[i])}` : "none") +
        (plan ? ` (plans.csv: ${fmtM(R.shortest_plan_m[i])})` : "")].join("\n");
  }
  function legend() {
    const sw = (c, round) => `<span class="sw" style="background:${c};${round ? "border-radius:50%" : ""}"></span>`;
    return "taxis:" + ["empty", "1 aboard", "2 aboard"].map((s, k) => sw(OCC_COLOURS[k], true) + s).join("") +
      "<br>requests (■ pick-up, □ drop-off):" + PHASES.map((p) => sw(PHASE_COLOURS[p]) + p).join("") +
      "<br>selected: " + sw(ROUTE_COLOURS.planned) + "planned" + sw(ROUTE_COLOURS.shortest) + "shortest";
  }

  function draw() {
    state.time_s = times[state.frame];
    state.cursor_time_s = state.time_s;
    // the run's own clock: a time of day where its requests carry one, else SUMO's time
    const startH = run.start_hour;
    $("clock").textContent = startH === null || startH === undefined
      ? `t = ${Math.round(state.time_s)} s (SUMO time ${fmtTime(state.time_s)})`
      : `t = ${Math.round(state.time_s)} s (${fmtTime(state.time_s + 3600 * startH)})`;
    drawMap();
    for (const c of document.querySelectorAll("canvas.chart")) drawChart(c);
    $("reqinfo").textContent = requestInfo();
    document.body.dataset.time = String(state.time_s);
    document.body.dataset.taxis = String(state.taxis_drawn);
    state.draws++;
  }
  function setFrame(f) {
    state.frame = Math.max(0, Math.min(times.length - 1, f | 0));
    slider.value = String(state.frame);
    draw();
  }
  function select(i) {
    state.selected = i === null || i === "" || i === undefined ? null : Number(i);
    $("request").value = state.selected === null ? "" : String(state.selected);
    draw();
  }
  function selectById(id) {
    const i = run.requests.id.indexOf(String(id));
    select(i < 0 ? null : i);
    return i >= 0;
  }
  function loadRun(k) {
    state.run = k; run = DATA.runs[k];
    times = run.positions ? run.positions.t : (run.curves.t.length ? run.curves.t : [0]);
    slider.max = String(times.length - 1);
    const sel = $("request");
    sel.length = 1;
    run.requests.id.forEach((id, i) => sel.add(new Option(`${id} (${run.requests.status[i]})`, String(i))));
    const m = run.metrics || {};
    $("runinfo").textContent = `${run.id}\n${run.policy}, fleet ${run.fleet}, seed ${run.seed}, ` +
      `status ${run.status}, model version ${run.model_version}\n` +
      `answer rate ${m.answer_rate_pct === null || m.answer_rate_pct === undefined ? "–" : m.answer_rate_pct.toFixed(1) + " %"}, ` +
      `${run.requests.id.length} requests recorded` +
      (run.positions ? `, ${run.positions.taxis.length} taxis every ${times.length > 1 ? times[1] - times[0] : "–"} s`
                     : "\nno positions.csv: taxis are not drawn (record_positions_s)");
    state.selected = null;
    $("request").value = "";
    setFrame(0);
  }

  // -- interaction ------------------------------------------------------------------------
  slider.addEventListener("input", () => setFrame(Number(slider.value)));
  $("run").addEventListener("change", (ev) => loadRun(Number(ev.target.value)));
  $("request").addEventListener("change", (ev) => select(ev.target.value));
  $("final").addEventListener("change", (ev) => { state.final = ev.target.checked; draw(); });
  let timer = null;
  $("play").addEventListener("click", () => {
    if (timer) { clearInterval(timer); timer = null; $("play").innerHTML = "&#9654;"; return; }
    $("play").innerHTML = "&#10074;&#10074;";
    timer = setInterval(() => {
      if (state.frame >= times.length - 1) { clearInterval(timer); timer = null; $("play").innerHTML = "&#9654;"; return; }
      setFrame(state.frame + 1);
    }, 120);
  });
  let drag = null;
  map.addEventListener("mousedown", (ev) => { drag = {x: ev.clientX, y: ev.clientY, moved: false}; });
  window.addEventListener("mousemove", (ev) => {
    if (!drag) return;
    const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
    if (Math.abs(dx) + Math.abs(dy) > 2) drag.moved = true;
    if (drag.moved) { view.ox += dx; view.oy += dy; drag.x = ev.clientX; drag.y = ev.clientY; drawMap(); }
  });
  window.addEventListener("mouseup", (ev) => {
    if (drag && !drag.moved && ev.target === map) {
      const r = map.getBoundingClientRect(), x = ev.clientX - r.left, y = ev.clientY - r.top;
      let best = null, bestD = 64;  // within 8 px
      for (const [mx, my, i] of markers) {
        const d = (mx - x) * (mx - x) + (my - y) * (my - y);
        if (d <= bestD) { bestD = d; best = i; }
      }
      select(best);
    }
    drag = null;
  });
  map.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    const r = map.getBoundingClientRect(), x = ev.clientX - r.left, y = ev.clientY - r.top;
    const f = Math.exp(-ev.deltaY * 0.0015);
    view.ox = x - (x - view.ox) * f; view.oy = y - (y - view.oy) * f; view.scale *= f;
    drawMap();
  }, {passive: false});
  map.addEventListener("dblclick", () => { fitView(); drawMap(); });
  window.addEventListener("resize", () => { fitView(); draw(); });

  DATA.runs.forEach((r, k) => $("run").add(new Option(`${r.policy} · fleet ${r.fleet} · seed ${r.seed} · ${r.id}`, String(k))));
  $("legend").innerHTML = legend();
  fitView();
  loadRun(0);
  window.viewer = {state, setFrame, select, selectById, loadRun, toScreen, edgeMid, data: DATA};
})();
