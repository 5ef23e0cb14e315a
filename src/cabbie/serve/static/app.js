// cabbie's map page: plain JavaScript and SVG, no library, no tiles (works offline).
// GET /info once (grid, days, slots, methods, roads); GET /maps/{day}/{slot} for the heat map;
// POST /route when an origin and a destination are clicked.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const COLOURS = ["#1f5fbf", "#d1495b", "#2a9d8f", "#8e44ad", "#e07a1f", "#3d405b", "#6a994e"];
const CELL = 40; // SVG units per cell width
const state = { info: null, origin: null, destination: null, width: 0, height: 0, seq: 0 };
const $ = (id) => document.getElementById(id);

function el(name, attrs, parent) {
  const node = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

function say(text, error = false) {
  const s = $("status");
  s.textContent = text;
  s.classList.toggle("error", error);
}

// lon/lat <-> SVG coordinates (row 0 is the northern edge).
function toXY(lon, lat) {
  const g = state.info.grid;
  return [
    ((lon - g.min_lon) / (g.max_lon - g.min_lon)) * state.width,
    ((g.max_lat - lat) / (g.max_lat - g.min_lat)) * state.height,
  ];
}
function toLonLat(x, y) {
  const g = state.info.grid;
  return [
    g.min_lon + (x / state.width) * (g.max_lon - g.min_lon),
    g.max_lat - (y / state.height) * (g.max_lat - g.min_lat),
  ];
}

function minutes(hhmm) {
  const [h, m] = hhmm.split(":").map(Number);
  return h * 60 + m;
}

// The slot index of the chosen departure time, or -1 outside the run's hours.
function slotIndex() {
  const info = state.info;
  const t = minutes($("time").value || info.slots[0]) * 60;
  const first = minutes(info.slots[0]) * 60;
  const s = Math.floor((t - first) / info.slot_s);
  return s >= 0 && s < info.slots.length ? s : -1;
}

function durationText(s) {
  const m = Math.floor(s / 60);
  const h = Math.floor(m / 60);
  return h ? `${h} h ${m % 60} min` : `${m} min ${Math.round(s % 60)} s`;
}

function drawGrid() {
  const info = state.info;
  const g = info.grid;
  const [hm, wm] = info.cell_size_m;
  state.width = g.cols * CELL;
  state.height = g.rows * CELL * (hm / wm);
  const map = $("map");
  map.setAttribute("viewBox", `0 0 ${state.width} ${state.height}`);
  const heat = $("heat");
  heat.replaceChildren();
  const ch = state.height / g.rows;
  for (let r = 0; r < g.rows; r++) {
    for (let c = 0; c < g.cols; c++) {
      const cls = info.usable[r][c] ? "cell" : "cell undriven";
      el("rect", { x: c * CELL, y: r * ch, width: CELL, height: ch, class: cls,
                   "data-row": r, "data-col": c }, heat);
    }
  }
  drawRoads();
}

function drawRoads() {
  const layer = $("road-layer");
  layer.replaceChildren();
  const roads = state.info.roads;
  $("roads-toggle").hidden = !roads;
  if (!roads || !$("roads").checked) return;
  const g = state.info.grid;
  const ch = state.height / g.rows;
  const centre = (r, c) => [(c + 0.5) * CELL, (r + 0.5) * ch];
  for (let r = 0; r < g.rows; r++) {
    for (let c = 0; c < g.cols; c++) {
      if (!roads.passable[r][c]) {
        el("rect", { x: c * CELL, y: r * ch, width: CELL, height: ch, class: "blocked" }, layer);
      }
      if (!roads.arterial[r][c]) continue;
      const art = (rr, cc) => rr >= 0 && rr < g.rows && cc >= 0 && cc < g.cols && roads.arterial[rr][cc];
      const links = [[0, 1], [1, 0]];
      // Diagonals only where no orthogonal pair already joins the two cells (ring roads).
      if (art(r + 1, c + 1) && !art(r, c + 1) && !art(r + 1, c)) links.push([1, 1]);
      if (art(r + 1, c - 1) && !art(r, c - 1) && !art(r + 1, c)) links.push([1, -1]);
      for (const [dr, dc] of links) {
        if (!art(r + dr, c + dc)) continue;
        const [x1, y1] = centre(r, c);
        const [x2, y2] = centre(r + dr, c + dc);
        el("line", { x1, y1, x2, y2, class: "road" }, layer);
      }
    }
  }
}

async function getJSON(url, options) {
  const res = await fetch(url, options);
  const body = await res.json();
  if (!res.ok) throw new Error(body.message || `${res.status} ${res.statusText}`);
  return body;
}

async function loadHeat() {
  const slot = slotIndex();
  if (slot < 0) {
    say(`${$("time").value} is outside the run's hours`, true);
    return;
  }
  const kind = $("kind").value;
  const seq = ++state.seq;
  const data = await getJSON(`/maps/${$("day").value}/${slot}?kind=${kind}`);
  if (seq !== state.seq) return; // a newer choice is on its way
  const means = data.features.map((f) => f.properties.mean_s).filter((v) => v !== null).sort((a, b) => a - b);
  const lo = means[Math.floor(means.length * 0.05)] ?? 0;
  const hi = means[Math.floor(means.length * 0.95)] ?? 1;
  const cells = $("heat").children;
  const g = state.info.grid;
  for (const f of data.features) {
    const p = f.properties;
    const rect = cells[p.row * g.cols + p.col];
    if (p.mean_s === null || !state.info.usable[p.row][p.col]) {
      rect.removeAttribute("style");
      continue;
    }
    const x = Math.min(1, Math.max(0, (p.mean_s - lo) / Math.max(hi - lo, 1e-9)));
    rect.style.fill = `hsl(${120 * (1 - x)} 70% ${45 + 5 * Math.sin(Math.PI * x)}%)`;
    rect.dataset.meanS = p.mean_s;
  }
  $("scale").innerHTML = `<span>${Math.round(lo)} s</span><span class="bar"></span>` +
    `<span>${Math.round(hi)} s per move (${kind}, ${data.start}: ${data.maps})</span>`;
}

function mark(point, colour) {
  const [x, y] = toXY(point[0], point[1]);
  el("circle", { cx: x, cy: y, r: 7, fill: colour, class: "mark" }, $("marks"));
}

function chosenMethods() {
  const compare = [...$("compare").querySelectorAll("input:checked")].map((i) => i.value);
  return { method: $("method").value, compare: compare.filter((m) => m !== $("method").value) };
}

async function plan() {
  if (!state.origin || !state.destination) return;
  const { method, compare } = chosenMethods();
  const body = {
    origin: { lon: state.origin[0], lat: state.origin[1] },
    destination: { lon: state.destination[0], lat: state.destination[1] },
    depart: `${$("day").value}T${$("time").value}:00`,
    method,
    compare,
  };
  say("Planning...");
  $("routes").replaceChildren();
  $("etas").replaceChildren();
  let fc;
  try {
    fc = await getJSON("/route", {
      method: "POST",
      headers: { "content-type": "application/json" },
      body: JSON.stringify(body),
    });
  } catch (e) {
    say(e.message, true);
    return;
  }
  fc.features.forEach((f, i) => {
    const p = f.properties;
    const colour = COLOURS[i % COLOURS.length];
    const pts = f.geometry.coordinates.map(([lon, lat]) => toXY(lon, lat).join(",")).join(" ");
    el("polyline", { points: pts, stroke: colour, class: `route ${p.role}`, "data-method": p.method },
       $("routes"));
    const li = document.createElement("li");
    li.dataset.method = p.method;
    const eta = p.reached && p.eta_s !== null
      ? `<span class="eta">ETA ${durationText(p.eta_s)}</span>, arrive ${p.arrive.slice(11, 16)}`
      : `<span class="eta">no route</span> (${p.reached ? "a move has no predicted time" : "did not reach the destination"})`;
    const flag = p.hindsight ? " <em>(hindsight)</em>" : "";
    li.innerHTML = `<span class="swatch" style="background:${colour}"></span>${p.label}${flag}: ${eta}, ${p.moves.length} moves`;
    $("etas").appendChild(li);
  });
  say(`Routes on the ${fc.eta_maps}, departing ${fc.depart.slice(0, 16).replace("T", " ")}. Click again for a new origin.`);
}

function onClick(event) {
  const map = $("map");
  const pt = map.createSVGPoint();
  pt.x = event.clientX;
  pt.y = event.clientY;
  const p = pt.matrixTransform(map.getScreenCTM().inverse());
  const lonlat = toLonLat(p.x, p.y);
  if (!state.origin || state.destination) {
    state.origin = lonlat;
    state.destination = null;
    $("marks").replaceChildren();
    $("routes").replaceChildren();
    $("etas").replaceChildren();
    mark(lonlat, "#222");
    say("Now click a destination.");
  } else {
    state.destination = lonlat;
    mark(lonlat, "#d1495b");
    plan();
  }
}

function fillControls() {
  const info = state.info;
  $("run").textContent = info.run;
  $("tz").textContent = info.tz;
  const day = $("day");
  for (const d of info.days) {
    const o = new Option(info.test_days.includes(d) ? `${d} (test)` : d, d);
    day.add(o);
  }
  day.value = info.test_days[0] || info.days[0];
  $("time").value = info.slots[Math.min(3, info.slots.length - 1)];
  const method = $("method");
  const compare = $("compare");
  for (const m of info.methods) {
    const text = m.hindsight ? `${m.label} (hindsight)` : m.label;
    method.add(new Option(text, m.method));
    const lab = document.createElement("label");
    const box = document.createElement("input");
    box.type = "checkbox";
    box.value = m.method;
    box.checked = m.method === "dijkstra" && m.method !== info.default;
    lab.append(box, ` ${text}`);
    compare.appendChild(lab);
  }
  method.value = info.default;
}

async function start() {
  try {
    state.info = await getJSON("/info");
  } catch (e) {
    say(`cannot load the run: ${e.message}`, true);
    return;
  }
  fillControls();
  drawGrid();
  $("map").addEventListener("click", onClick);
  const refresh = async () => {
    try {
      await loadHeat();
      await plan();
    } catch (e) {
      say(e.message, true);
    }
  };
  for (const id of ["day", "time", "kind"]) $(id).addEventListener("change", refresh);
  $("method").addEventListener("change", plan);
  $("compare").addEventListener("change", plan);
  $("roads").addEventListener("change", drawRoads);
  await refresh();
  say("Click an origin on the map.");
  document.body.dataset.ready = "1";
}

start();
