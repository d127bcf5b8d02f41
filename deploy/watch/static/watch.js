// maic watch: the page. One WebSocket brings JSON arrays of events (deploy/watch/state.py);
// window.maicState holds everything drawn, so that a test (or a curious user) can read it.
"use strict";
const COLOURS = ["#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#17becf", "#e377c2", "#bcbd22"];
const colour = i => COLOURS[i % COLOURS.length];
const STEP_MS = 250;   // one step of the episode animation
const SCALE = 6;       // image pixels -> screen pixels

const S = window.maicState = {
  connected: false, run: "", restarts: 0, graph: { n: 0, edges: [] }, episode: null,
  drawn: null, alive: {}, outcomes: [], status: [], msgs: {}, lit: {}, events: 0, log: [],
};

// ------------------------------------------------------------------------------------ the socket
function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onopen = () => { S.connected = true; header(); };
  ws.onclose = () => { S.connected = false; header(); setTimeout(connect, 1000); };
  ws.onmessage = m => { for (const e of JSON.parse(m.data)) apply(e); };
}

function apply(e) {
  S.events++;
  switch (e.type) {
    case "hello": S.run = e.run; S.restarts = e.restarts; S.outcomes = []; S.status = []; break;
    case "graph": S.graph = { n: e.n, edges: e.edges }; drawGraph(); break;
    case "episode": startEpisode(e); break;
    case "msgs": for (const [i, n] of Object.entries(e.counts)) { S.msgs[i] = (S.msgs[i] || 0) + n; S.lit[i] = performance.now(); } break;
    case "outcome": S.outcomes.push(e); if (S.outcomes.length > 2000) S.outcomes.shift(); break;
    case "status": S.status.push(e); if (S.status.length > 2000) S.status.shift(); break;
    case "alive": S.alive[e.name] = e; note(`${e.name} ${e.alive ? (e.deaths ? "is back" : "is alive") : "died"}`, e.since); drawAlive(); drawGraph(); break;
    case "restart": S.restarts = e.restarts; S.outcomes = []; note("the world restarted: a new run of batches", e.t); break;
    case "failed": note(`batch ${e.batch} failed`, e.t); break;
    case "control": if (e.command === "stop") note(`the world stopped the run: ${e.reason}`, e.t); break;
  }
  header();
}

function note(text, t) {
  S.log.unshift(`${new Date(t * 1000).toLocaleTimeString()} ${text}`);
  S.log.length = Math.min(S.log.length, 8);
  document.getElementById("log").innerHTML = S.log.join("<br>");
}

function header() {
  document.getElementById("run").textContent = `run ${S.run || "?"}`;
  const c = document.getElementById("conn");
  c.textContent = S.connected ? "live" : "disconnected (retrying)";
  c.className = S.connected ? "good" : "bad";
  const o = S.outcomes[S.outcomes.length - 1];
  document.getElementById("figures").textContent = o ?
    `accuracy ${(100 * o.accuracy).toFixed(2)}% over ${o.episodes} episodes · ${o.eps.toFixed(0)} episodes/s` : "no batch finished yet";
}

// ----------------------------------------------------------------------------------- the episode
function startEpisode(e) {
  const [k, C, H, W] = e.pixels.shape;
  const bytes = Uint8Array.from(atob(e.pixels.data), ch => ch.charCodeAt(0));
  e.images = [];
  for (let r = 0; r < k; r++) e.images.push({ C, H, W, data: bytes.subarray(r * C * H * W, (r + 1) * C * H * W) });
  S.episode = e;
  S.drawn = { batch: e.batch, step: -1, poses: {} };  // step: the last one drawn
  const box = document.getElementById("episodes");
  box.innerHTML = "";
  e.canvases = e.rows.map((row, r) => {
    const fig = document.createElement("figure");
    const cv = document.createElement("canvas");
    cv.width = e.images[r].W * SCALE; cv.height = e.images[r].H * SCALE;
    const cap = document.createElement("figcaption");
    cap.textContent = `image #${e.image_ids[r]} · label ${e.labels[r]}`;
    fig.append(cv, cap); box.append(fig);
    return cv;
  });
  document.getElementById("episode-title").textContent = `batch ${e.batch}`;
  clearInterval(S.timer);
  let next = 0;
  const tick = () => { drawEpisode(next); if (++next >= e.horizon) clearInterval(S.timer); };
  tick();
  S.timer = setInterval(tick, STEP_MS);
  drawConsensus();
}

function drawEpisode(t) {
  const e = S.episode, f = e.window;
  for (const a of Object.keys(e.agents)) S.drawn.poses[a] = e.agents[a].poses.map(p => p.slice(0, t + 1));
  e.rows.forEach((row, r) => {
    const cv = e.canvases[r], g = cv.getContext("2d"), im = e.images[r];
    const img = g.createImageData(im.W, im.H);
    for (let p = 0; p < im.H * im.W; p++) {
      const v = im.C === 1 ? [im.data[p], im.data[p], im.data[p]] : [0, 1, 2].map(c => im.data[c * im.H * im.W + p]);
      img.data.set([...v, 255], 4 * p);
    }
    const tmp = document.createElement("canvas"); tmp.width = im.W; tmp.height = im.H;
    tmp.getContext("2d").putImageData(img, 0, 0);
    g.imageSmoothingEnabled = false;
    g.fillStyle = "#000"; g.fillRect(0, 0, cv.width, cv.height);
    g.globalAlpha = 0.35; g.drawImage(tmp, 0, 0, cv.width, cv.height); g.globalAlpha = 1;
    for (const [a, ag] of Object.entries(e.agents)) {   // what was seen so far, at full brightness
      for (const [y, x] of ag.poses[r].slice(0, t + 1))
        g.drawImage(tmp, x, y, f, f, x * SCALE, y * SCALE, f * SCALE, f * SCALE);
    }
    for (const [a, ag] of Object.entries(e.agents)) {
      const path = ag.poses[r].slice(0, t + 1), c = colour(+a);
      g.strokeStyle = c; g.lineWidth = 2; g.beginPath();
      path.forEach(([y, x], s) => { const X = (x + f / 2) * SCALE, Y = (y + f / 2) * SCALE; s ? g.lineTo(X, Y) : g.moveTo(X, Y); });
      g.stroke();
      const [y, x] = path[path.length - 1];
      g.lineWidth = 3; g.strokeRect(x * SCALE, y * SCALE, f * SCALE, f * SCALE);
    }
    g.fillStyle = "#fff"; g.font = "11px sans-serif"; g.fillText(`t=${t}`, 3, 12);
  });
  S.drawn.step = t;
  drawScores();
}

function drawScores() {
  const e = S.episode, t = S.drawn.step;
  let html = "";
  for (const [a, ag] of Object.entries(e.agents)) {
    const sc = ag.scores[0][t];
    const best = sc.indexOf(Math.max(...sc));
    html += `<div class="bars"><b style="color:${colour(+a)}">agent ${a}</b> (image #${e.image_ids[0]}, t=${t})`;
    sc.forEach((v, c) => {
      html += `<div class="bar">${c}<i style="width:${Math.round(80 * v)}px;background:${c === best ? colour(+a) : "#bbb"}"></i>${(100 * v).toFixed(0)}%</div>`;
    });
    html += "</div>";
  }
  document.getElementById("scores").innerHTML = html;
}

// --------------------------------------------------------------------------------------- charts
function chart(id, series, opts = {}) {
  const cv = document.getElementById(id), g = cv.getContext("2d"), w = cv.width, h = cv.height;
  const L = 46, R = 6, T = 14, B = 18;
  g.clearRect(0, 0, w, h);
  g.fillStyle = "#333"; g.font = "10px sans-serif"; g.fillText(opts.title || "", L, 10);
  const pts = series.flatMap(s => s.points).filter(p => p[1] !== null && isFinite(p[1]) && (!opts.log || p[1] > 0));
  if (!pts.length) { g.fillText("no data yet", L + 10, h / 2); return; }
  const tr = v => opts.log ? Math.log10(v) : v;
  let x0 = Math.min(...pts.map(p => p[0])), x1 = Math.max(...pts.map(p => p[0]));
  let y0 = opts.ymin ?? Math.min(...pts.map(p => tr(p[1]))), y1 = opts.ymax ?? Math.max(...pts.map(p => tr(p[1])));
  if (x1 === x0) x1 = x0 + 1;
  if (y1 === y0) { y0 -= 0.5; y1 += 0.5; }
  const X = x => L + (x - x0) / (x1 - x0) * (w - L - R), Y = y => h - B - (tr(y) - y0) / (y1 - y0) * (h - T - B);
  g.strokeStyle = "#999"; g.lineWidth = 1; g.strokeRect(L, T, w - L - R, h - T - B);
  const fmt = v => opts.log ? `1e${v.toFixed(0)}` : (Math.abs(v) >= 100 ? v.toFixed(0) : v.toPrecision(3));
  g.fillText(fmt(y1), 2, T + 8); g.fillText(fmt(y0), 2, h - B);
  g.fillText(opts.xlabel || "", L, h - 4);
  for (const s of series) {
    g.strokeStyle = s.colour; g.lineWidth = 1.5; g.beginPath();
    let first = true;
    for (const [x, y] of s.points) {
      if (y === null || !isFinite(y) || (opts.log && y <= 0)) continue;
      first ? g.moveTo(X(x), Y(y)) : g.lineTo(X(x), Y(y)); first = false;
    }
    g.stroke();
    if (opts.dots) { g.fillStyle = s.colour; for (const [x, y] of s.points) if (y > 0) g.fillRect(X(x) - 2, Y(y) - 2, 4, 4); }
  }
}

function drawConsensus() {
  const e = S.episode;
  if (!e) return;
  // 0 (the agents hold the same estimate bit for bit) is drawn at 1e-17, below double precision
  const points = e.consensus.map(([k, s]) => [k, Math.max(s, 1e-17)]);
  chart("consensus", [{ colour: "#222", points }], { log: true, xlabel: "round", dots: true,
        title: `batch ${e.batch}: spread of the agents' estimates (max − min over agents), ${points.length} rounds` });
  document.getElementById("classes").innerHTML = Object.entries(e.agents).map(([a, ag]) =>
    `<span style="color:${colour(+a)}">agent ${a} ends with ${ag.classes ? ag.classes.join(", ") : "?"}</span>`).join(" · ")
    + ` &nbsp; (labels ${e.labels.join(", ")})`;
}

function drawCharts() {
  const t0 = S.outcomes.length ? S.outcomes[0].t : 0;
  chart("accuracy", [{ colour: "#1f77b4", points: S.outcomes.map(o => [o.t - t0, o.accuracy]) }],
        { ymin: 0, ymax: 1, title: "running accuracy", xlabel: "seconds" });
  chart("rate", [{ colour: "#2ca02c", points: S.outcomes.map(o => [o.t - t0, o.eps]) }], { ymin: 0, title: "episodes/s" });
  const has = S.status.length > 0;
  document.getElementById("learner-none").style.display = has ? "none" : "block";
  for (const [id, key] of [["loss", "loss"], ["reward", "reward"], ["version", "version"], ["staleness", "staleness"]])
    chart(id, [{ colour: "#9467bd", points: S.status.map(s => [s.batch, s[key]]) }], { title: key, xlabel: "batch" });
}

// ---------------------------------------------------------------------------------- graph, alive
function drawGraph() {
  const svg = document.getElementById("graph"), n = S.graph.n;
  const pos = i => [100 * Math.sin(2 * Math.PI * i / n), -100 * Math.cos(2 * Math.PI * i / n)];
  let out = `<defs><marker id="arrow" viewBox="0 0 10 10" refX="22" refY="5" markerWidth="6" markerHeight="6" orient="auto">
    <path d="M0,0 L10,5 L0,10 z" fill="#888"/></marker></defs>`;
  for (const [j, i] of S.graph.edges) {
    let [x1, y1] = pos(j), [x2, y2] = pos(i);
    const len = Math.hypot(x2 - x1, y2 - y1) || 1, ox = 4 * (y2 - y1) / len, oy = -4 * (x2 - x1) / len;  // j→i beside i→j
    x1 += ox; x2 += ox; y1 += oy; y2 += oy;
    out += `<line data-from="${j}" data-to="${i}" x1="${x1}" y1="${y1}" x2="${x2}" y2="${y2}" marker-end="url(#arrow)"/>`;
  }
  for (let i = 0; i < n; i++) {
    const [x, y] = pos(i), a = S.alive[`agent ${i}`];
    out += `<circle data-agent="${i}" class="${a && !a.alive ? "dead" : ""}" cx="${x}" cy="${y}" r="14" fill="${colour(i)}"/>
      <text x="${x}" y="${y}">${i}</text>`;
  }
  svg.innerHTML = out;
}

function lightEdges() {
  const now = performance.now();
  for (const line of document.querySelectorAll("#graph line")) {
    const lit = now - (S.lit[line.dataset.from] || -1e9) < 300;
    line.classList.toggle("lit", lit);
  }
  document.getElementById("msgcount").textContent = "messages seen: " +
    Object.entries(S.msgs).map(([i, n]) => `agent ${i} ${n}`).join(", ");
}

function drawAlive() {
  const names = Object.keys(S.alive).sort();
  document.getElementById("alive").innerHTML = names.map(k => {
    const a = S.alive[k], when = new Date(a.since * 1000).toLocaleTimeString();
    const cls = !a.alive ? "dead" : a.deaths ? "back" : "";
    return `<li class="${cls}">${k} — ${a.alive ? "alive" : "DEAD"} since ${when}${a.deaths ? `, died ${a.deaths}×` : ""}</li>`;
  }).join("");
}

setInterval(() => { lightEdges(); drawCharts(); }, 200);
connect();
