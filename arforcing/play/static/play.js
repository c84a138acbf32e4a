// The page of `arforcing play`: keys -> POST /api/step, the answer (the session state) -> the views.
// Requests run one at a time in the order pressed; at most MAX_QUEUED keys wait (a held key must not
// pile up seconds of steps).
"use strict";

const KEYS = {
  ArrowUp: "forward", w: "forward", ArrowDown: "back", s: "back",
  ArrowLeft: "left", a: "left", ArrowRight: "right", d: "right",
  q: "forward_left", e: "forward_right", " ": "stay",
};
const MAX_QUEUED = 2;
let config = null, state = null, queued = 0, chain = Promise.resolve();
const $ = (id) => document.getElementById(id);

function fmt(v, digits, unit) { return v === null || v === undefined ? "–" : v.toFixed(digits) + (unit || ""); }

async function call(path, body) {
  const opts = body === undefined ? {} : { method: "POST", headers: { "Content-Type": "application/json" },
                                           body: JSON.stringify(body) };
  const res = await fetch(path, opts);
  const data = await res.json();
  if (!res.ok) throw new Error(data.error || res.statusText);
  return data;
}

// Serialise every request: the session is one robot.
function enqueue(path, body) {
  if (queued >= MAX_QUEUED) return;
  queued += 1;
  chain = chain.then(async () => {
    try {
      const next = await call(path, body);
      $("status").textContent = "";
      await show(next);
    } catch (err) {
      $("status").textContent = err.message;
    } finally {
      queued -= 1;
    }
  });
}

async function loadConfig() {
  config = await call("/api/config");
  const sel = $("traj");
  sel.innerHTML = "";
  for (const [name, n] of Object.entries(config.trajectories)) {
    const o = document.createElement("option");
    o.value = name; o.textContent = `${name} (${n} frames)`;
    sel.appendChild(o);
  }
  const c = config.commands;
  const desc = (k) => `dx ${c[k][0]}, dyaw ${c[k][2].toFixed(2)} rad`;
  $("keys-help").innerHTML = config.mode === "simulator"
    ? `One key = one step at ${config.rollout_fps} fps in dataset units (dx, dy in steps of ${config.spacing_m} m, dyaw in rad): ` +
      `<kbd>↑</kbd>/<kbd>W</kbd> forward (${desc("forward")}), <kbd>↓</kbd>/<kbd>S</kbd> back, ` +
      `<kbd>←</kbd>/<kbd>A</kbd> turn left (${desc("left")}), <kbd>→</kbd>/<kbd>D</kbd> turn right, ` +
      `<kbd>Q</kbd>/<kbd>E</kbd> forward while turning, <kbd>space</kbd> stay.`
    : `No simulator for this dataset: every step key plays the next recorded step (${config.rollout_fps} fps).`;
  $("map-hint").textContent = config.mode === "simulator" ? "or click the map to plan to that point" : "";
  $("true-caption").textContent = config.mode === "simulator" ? "world: simulator at the true pose"
                                                              : "world: the recorded frame";
}

async function show(next) {
  if (config === null || (next.map_key && (!config.map || config.map.key !== next.map_key))) await loadConfig();
  state = next;
  $("true-view").src = state.images.true;
  $("imagined-view").src = state.images.imagined;
  $("where").textContent = `${state.dataset} · ${state.traj} · start frame ${state.start}` +
    (state.mode === "recording" ? ` · frame ${state.frame} (${state.steps_left} recorded steps left)` : "");
  $("horizon").textContent = `${state.horizon_steps} steps / ${state.horizon_s.toFixed(2)} s`;
  $("psnr").textContent = fmt(state.psnr, 2, " dB");
  $("idm").textContent = state.idm_available ? fmt(state.idm_error, 3, " std") : "–";
  $("steps").textContent = String(state.steps);
  $("collided").hidden = !state.collided;
  $("traj").value = state.traj;
  const [lo, hi] = state.start_range;
  Object.assign($("start-frame"), { min: lo, max: hi });
  if ($("start-frame").value === "") $("start-frame").value = state.start;
  Object.assign($("goal-frame"), { min: 0, max: state.n_frames - 1 });
  if ($("goal-frame").value === "") $("goal-frame").value = Math.min(state.start + 8, state.n_frames - 1);
  showPlan(state.plan);
  drawMap();
}

function showPlan(plan) {
  $("plan").hidden = plan === null;
  $("btn-drive").disabled = !plan || plan.remaining === 0;
  if (!plan) return;
  $("plan-info").textContent = `plan to ${plan.goal}: ${plan.steps} steps, CEM ${plan.candidates} candidates, ` +
    `${plan.elites} elites, ${plan.repeats} repeat(s), cost ${plan.cost} ${plan.best_cost.toFixed(4)}; ` +
    `${plan.remaining} steps not driven yet. Imagined frames of the plan:`;
  $("plan-goal").src = plan.goal_image;
  const strip = $("plan-frames");
  strip.innerHTML = "";
  plan.frames.forEach((src, i) => {
    const f = document.createElement("figure");
    f.innerHTML = `<img alt="plan step ${i + 1}" src="${src}"><figcaption>+${i + 1}</figcaption>`;
    strip.appendChild(f);
  });
}

// ---------------------------------------------------------------- the map (x right, y up, metres)
// The view frames the paths driven and the plan (3 m margin, at least 10 m across), so single
// steps stay visible on a large map; the recorded trajectory and walls outside it are cut off.
function mapTransform() {
  const c = $("map");
  let pts = state.true_path.concat(state.commanded_path);
  if (state.plan) pts = pts.concat(state.plan.path, [state.plan.goal_pose]);
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  const side = Math.max(10, Math.max(...xs) - Math.min(...xs) + 6, Math.max(...ys) - Math.min(...ys) + 6);
  const x0 = (Math.max(...xs) + Math.min(...xs) - side) / 2, y0 = (Math.max(...ys) + Math.min(...ys) - side) / 2;
  const w = side, h = side;
  const scale = Math.min(c.width / w, c.height / h);
  return {
    scale,
    to: (p) => [(p[0] - x0) * scale, c.height - (p[1] - y0) * scale],
    from: (px, py) => [px / scale + x0, (c.height - py) / scale + y0],
  };
}

function drawPath(ctx, t, pts, color, width, dash) {
  if (!pts || pts.length === 0) return;
  ctx.beginPath();
  ctx.setLineDash(dash || []);
  ctx.strokeStyle = color; ctx.lineWidth = width;
  pts.forEach((p, i) => { const [x, y] = t.to(p); if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y); });
  ctx.stroke();
  ctx.setLineDash([]);
}

function drawMap() {
  const c = $("map"), ctx = c.getContext("2d"), t = mapTransform();
  ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, c.width, c.height);
  if (config.map) {
    ctx.fillStyle = "#555";
    const cs = config.map.cell_size * t.scale;
    config.map.grid.forEach((row, iy) => row.forEach((v, ix) => {
      // one pixel of overlap: cells at fractional positions would otherwise leave seams
      if (v) { const [x, y] = t.to([ix * config.map.cell_size, (iy + 1) * config.map.cell_size]); ctx.fillRect(x, y, cs + 1, cs + 1); }
    }));
  }
  drawPath(ctx, t, state.recorded_path, "#ccc", 1);
  drawPath(ctx, t, state.commanded_path, "#e8890c", 2, [4, 3]);
  drawPath(ctx, t, state.true_path, "#1a9e3a", 2);
  if (state.plan) {
    drawPath(ctx, t, [state.plan.origin].concat(state.plan.path), "#2060d0", 2);
    const [gx, gy] = t.to(state.plan.goal_pose);
    ctx.strokeStyle = "#2060d0"; ctx.strokeRect(gx - 4, gy - 4, 8, 8);
  }
  const [x, y] = t.to(state.pose), yaw = state.pose[2];
  ctx.fillStyle = "#c00";
  ctx.beginPath(); ctx.arc(x, y, 4, 0, 2 * Math.PI); ctx.fill();
  ctx.beginPath(); ctx.strokeStyle = "#c00"; ctx.moveTo(x, y);
  ctx.lineTo(x + 10 * Math.cos(yaw), y - 10 * Math.sin(yaw)); ctx.stroke();
  $("map-caption").textContent = "map: true path (green), commanded (orange, dashed), plan (blue)";
}

// ---------------------------------------------------------------- inputs
document.addEventListener("keydown", (ev) => {
  if (ev.target.tagName === "INPUT" || ev.target.tagName === "SELECT") return;
  const key = KEYS[ev.key] || KEYS[ev.key.toLowerCase()];
  if (!key) return;
  ev.preventDefault();
  enqueue("/api/step", { key });
});
$("btn-start").addEventListener("click", () => { $("start-frame").value = ""; $("goal-frame").value = ""; enqueue("/api/start", {}); });
$("btn-start-at").addEventListener("click", () => {
  $("goal-frame").value = "";
  enqueue("/api/start", { traj: $("traj").value, frame: Number($("start-frame").value) });
});
$("btn-reset").addEventListener("click", () => enqueue("/api/reset", {}));
$("btn-resync").addEventListener("click", () => enqueue("/api/resync", {}));
$("btn-plan").addEventListener("click", () => enqueue("/api/plan", { frame: Number($("goal-frame").value) }));
$("btn-drive").addEventListener("click", () => enqueue("/api/drive", {}));
$("map").addEventListener("click", (ev) => {
  if (!config || config.mode !== "simulator") return;
  const r = $("map").getBoundingClientRect();
  const px = (ev.clientX - r.left) * $("map").width / r.width, py = (ev.clientY - r.top) * $("map").height / r.height;
  enqueue("/api/plan", { point: mapTransform().from(px, py) });
});

(async () => {
  try {
    await loadConfig();
    await show(await call("/api/state"));
  } catch (err) {
    $("status").textContent = err.message;
  }
})();
