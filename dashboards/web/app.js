// The vservo dashboard: the task list, a form to start a task, and the
// selected task live: e_T, e_θ and K1 (uPlot) from its Server-Sent Events,
// and its latest stereo images with the detected and estimated LEDs.
"use strict";

const api = (path) => `/api/v1${path}`;
const $ = (id) => document.getElementById(id);
const fmt = (v, digits) => (v === null || v === undefined ? "–" : Number(v).toFixed(digits));

let selected = null;
let source = null;
let series = null;
let plots = [];
let redraw = false;
let lastFrame = [null, null];
// Per camera: whether a frame is being fetched, and the object URL shown.
const loading = [false, false];
const shown = [null, null];

function plot(el, title, lines) {
  const opts = {
    title,
    width: Math.max(260, el.clientWidth || 400),
    height: 220,
    scales: { x: { time: false } },
    axes: [{ label: "sim time (s)" }, {}],
    series: [{ label: "t (s)" }, ...lines.map(([label, stroke]) => ({ label, stroke, width: 1.5, spanGaps: true }))],
  };
  return new uPlot(opts, [[], ...lines.map(() => [])], el);
}

function resetPlots() {
  plots.forEach((p) => p.destroy());
  series = { t: [], et: [], etm: [], eth: [], ethm: [], k1: [], vl: [], vr: [] };
  plots = [
    plot($("plot-et"), "e_T (mm)", [["true", "#c0392b"], ["measured", "#2471a3"]]),
    plot($("plot-etheta"), "e_θ (rad)", [["true", "#c0392b"], ["measured", "#2471a3"]]),
    plot($("plot-k1"), "K1 and LEDs seen", [["K1", "#7d3c98"], ["LEDs left / 6", "#27ae60"], ["LEDs right / 6", "#d68910"]]),
  ];
  ["plot-et", "plot-etheta", "plot-k1"].forEach((id) => ($(id).dataset.points = "0"));
}

function draw() {
  if (!redraw) return;
  redraw = false;
  const s = series;
  plots[0].setData([s.t, s.et, s.etm]);
  plots[1].setData([s.t, s.eth, s.ethm]);
  plots[2].setData([s.t, s.k1, s.vl, s.vr]);
  ["plot-et", "plot-etheta", "plot-k1"].forEach((id) => ($(id).dataset.points = String(s.t.length)));
}

function onStatus(st) {
  const s = series;
  s.t.push(st.t);
  s.et.push(st.true_e_t_mm);
  s.etm.push(st.e_t_mm);
  s.eth.push(st.true_e_theta_rad);
  s.ethm.push(st.e_theta_rad);
  s.k1.push(st.k1);
  s.vl.push(st.visible[0] / 6);
  s.vr.push(st.visible[1] / 6);
  $("selected-state").textContent = `${st.state}, t = ${st.t.toFixed(2)} s`;
  if (!redraw) {
    redraw = true;
    requestAnimationFrame(draw);
  }
}

function select(id) {
  if (source) source.close();
  selected = id;
  lastFrame = [null, null];
  $("selected").textContent = id;
  $("selected-state").textContent = "";
  document.querySelectorAll("tr.task").forEach((tr) => tr.classList.toggle("selected", tr.dataset.id === id));
  resetPlots();
  source = new EventSource(api(`/tasks/${id}/events`));
  source.addEventListener("status", (e) => onStatus(JSON.parse(e.data)));
  source.addEventListener("result", (e) => {
    const r = JSON.parse(e.data);
    $("selected-state").textContent = `${r.state}` + (r.error ? `: ${r.error}` : "");
    source.close();
    refreshImages();
  });
}

const SVG = "http://www.w3.org/2000/svg";
function el(name, attrs) {
  const e = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}

// Draws a frame whose image has already loaded and decoded (`href`, an
// object URL) into the pane's one <image>, which is never removed: until
// the next frame is ready, the last one stays on screen.
function drawCamera(svg, cam, href) {
  svg.setAttribute("viewBox", `0 0 ${cam.width} ${cam.height}`);
  let frame = svg.querySelector("image");
  if (!frame) {
    frame = svg.appendChild(el("image", { x: 0, y: 0 }));
    svg.appendChild(el("g", { class: "overlay" }));
  }
  frame.setAttribute("width", cam.width);
  frame.setAttribute("height", cam.height);
  frame.setAttribute("href", href);
  const g = svg.querySelector("g.overlay");
  g.replaceChildren();
  // Pixel centres are at integers; SVG's origin is the first pixel's corner.
  const at = (p) => [p[0] + 0.5, p[1] + 0.5];
  const est = cam.estimated.filter(Boolean).map(at);
  // The outline of the LEDs: ordered by angle around their centre.
  const cx = est.reduce((a, p) => a + p[0], 0) / est.length;
  const cy = est.reduce((a, p) => a + p[1], 0) / est.length;
  est.sort((a, b) => Math.atan2(a[1] - cy, a[0] - cx) - Math.atan2(b[1] - cy, b[0] - cx));
  if (est.length > 1) {
    g.appendChild(el("polygon", { points: est.map((p) => p.join(",")).join(" "), class: "gripper", fill: "none", stroke: "#e22", "stroke-width": 1 }));
  }
  est.forEach(([x, y]) => g.appendChild(el("circle", { cx: x, cy: y, r: 2.5, fill: "#e22", class: "estimated" })));
  cam.detected.forEach((p, i) => {
    if (!p) return;
    const [x, y] = at(p);
    g.appendChild(el("circle", { cx: x, cy: y, r: 5, fill: "none", stroke: "#1c2", "stroke-width": 1.5, class: "detected" }));
    const label = el("text", { x: x + 6, y: y - 6, fill: "#1c2", "font-size": 10 });
    label.textContent = String(i + 1);
    g.appendChild(label);
  });
}

async function refreshImages() {
  if (!selected) return;
  const id = selected;
  const res = await fetch(api(`/tasks/${id}/overlay`));
  if (!res.ok || id !== selected) return;
  const overlay = await res.json();
  overlay.cameras.forEach(async (cam, k) => {
    const svg = $(cam.side === "left" ? "cam-left" : "cam-right");
    if (lastFrame[k] === cam.frame || loading[k]) return;
    loading[k] = true;
    try {
      const image = await fetch(api(`/tasks/${id}/images/${cam.side}?frame=${cam.frame}`));
      if (!image.ok || id !== selected) return;
      const url = URL.createObjectURL(await image.blob());
      const probe = new Image();
      probe.src = url;
      try {
        await probe.decode();
      } catch {
        URL.revokeObjectURL(url);
        return;
      }
      if (id !== selected) {
        URL.revokeObjectURL(url);
        return;
      }
      lastFrame[k] = cam.frame;
      drawCamera(svg, cam, url);
      // The pane's <image> has the decoded pixels now; the old URL can go.
      const old = shown[k];
      shown[k] = url;
      if (old) setTimeout(() => URL.revokeObjectURL(old), 1000);
    } finally {
      loading[k] = false;
    }
  });
}

function cell(text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) td.className = cls;
  return td;
}

async function refreshTasks() {
  const res = await fetch(api("/tasks"));
  if (!res.ok) return;
  const tasks = await res.json();
  const body = document.querySelector("#task-list tbody");
  body.replaceChildren(
    ...tasks.map((t) => {
      const tr = document.createElement("tr");
      tr.className = "task" + (t.id === selected ? " selected" : "");
      tr.dataset.id = t.id;
      tr.append(
        cell(t.id), cell(t.controller), cell(t.seed), cell(t.state, `state-${t.state}`), cell(fmt(t.sim_time_s, 2)),
        cell(fmt(t.e_t_mm, 2)), cell(fmt(t.e_theta_rad, 4)), cell(fmt(t.true_e_t_mm, 2)), cell(fmt(t.true_e_theta_rad, 4)), cell(fmt(t.k1, 4)),
      );
      const last = document.createElement("td");
      if (t.state === "queued" || t.state === "running") {
        const b = document.createElement("button");
        b.textContent = "cancel";
        b.onclick = (e) => {
          e.stopPropagation();
          fetch(api(`/tasks/${t.id}`), { method: "DELETE", headers: auth() });
        };
        last.append(b);
      } else {
        const a = document.createElement("a");
        a.href = api(`/tasks/${t.id}/recording`);
        a.textContent = "recording";
        a.onclick = (e) => e.stopPropagation();
        last.append(a);
      }
      tr.append(last);
      tr.onclick = () => select(t.id);
      return tr;
    }),
  );
}

function auth() {
  const token = $("token").value.trim();
  return token ? { Authorization: `Bearer ${token}` } : {};
}

$("start-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  $("form-error").textContent = "";
  const body = {
    controller: $("controller").value,
    scenario: { preset: $("preset").value },
    seed: Number($("seed").value),
    clock: $("clock").value,
  };
  const res = await fetch(api("/tasks"), {
    method: "POST",
    headers: { "Content-Type": "application/json", ...auth() },
    body: JSON.stringify(body),
  });
  const answer = await res.json();
  if (!res.ok) {
    $("form-error").textContent = answer.error ? answer.error.message : `HTTP ${res.status}`;
    return;
  }
  await refreshTasks();
  select(answer.id);
});

async function refreshHealth() {
  const res = await fetch(api("/health"));
  if (!res.ok) return;
  const h = await res.json();
  $("health").textContent = `v${h.version} · ${h.active} active of ${h.max_running} at once · services: ${h.services.join(", ")}`;
}

resetPlots();
refreshTasks();
refreshHealth();
setInterval(refreshTasks, 1000);
setInterval(refreshHealth, 3000);
setInterval(refreshImages, 300);
