// The replay page (researcher only): a participant's game and an agent's game of the same key,
// side by side, step by step or playing. The server sends both trajectories, the agent's
// probabilities at each of its states, and its probabilities at each of the participant's states.
"use strict";

(() => {
  const root = document.getElementById("replay");
  if (!root) return;
  const $ = (id) => document.getElementById(id);
  const SVG = "http://www.w3.org/2000/svg";
  const ARROWS = ["↑", "↗", "→", "↘", "↓", "↙", "←", "↖"];
  // compass layout of the 8 actions (0 = up, clockwise) in a 3x3 grid; 8 = the centre
  const LAYOUT = [7, 0, 1, 6, 8, 2, 5, 4, 3];
  const COLOURS = { human: "#1f77b4", agent: "#ff7f0e" };

  let data = null;
  let step = 0;       // moves shown so far
  let maxStep = 0;
  let timer = null;

  function showError(text) {
    const el = $("replay-error");
    el.textContent = text || "";
    el.hidden = !text;
  }

  function el(tag, attrs, parent) {
    const e = document.createElementNS(SVG, tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (parent) parent.appendChild(e);
    return e;
  }

  function cellsOf(actor) {
    return actor ? [actor.steps.length ? actor.steps[0].from : data.game.start, ...actor.steps.map((s) => s.to)] : [];
  }

  function box(cell) {
    const g = data.grid;
    return { x: g.offset[1] + cell[1] * g.stride, y: g.offset[0] + cell[0] * g.stride, w: g.patch, h: g.patch };
  }

  function centre(cell) {
    const b = box(cell);
    return [b.x + b.w / 2, b.y + b.h / 2];
  }

  // ---- the area views -----------------------------------------------------------------
  function viewBox() {
    const g = data.grid;
    let x0 = 0, y0 = 0, x1 = g.area_px, y1 = g.area_px;
    for (const c of [...cellsOf(data.human), ...cellsOf(data.agent)]) {
      const b = box(c);
      x0 = Math.min(x0, b.x); y0 = Math.min(y0, b.y); x1 = Math.max(x1, b.x + b.w); y1 = Math.max(y1, b.y + b.h);
    }
    const m = g.stride / 2;
    const w = x1 - x0 + 2 * m, h = y1 - y0 + 2 * m, s = Math.max(w, h);
    return [x0 - m - (s - w) / 2, y0 - m - (s - h) / 2, s, s];
  }

  function drawStatic(svg) {
    svg.replaceChildren();
    const vb = viewBox();
    svg.setAttribute("viewBox", vb.join(" "));
    el("rect", { x: vb[0], y: vb[1], width: vb[2], height: vb[3], fill: "#2b2b2b" }, svg);
    el("image", { href: data.area_image, x: 0, y: 0, width: data.grid.area_px, height: data.grid.area_px,
                  preserveAspectRatio: "none", class: "area-img" }, svg);
    const grid = el("g", { fill: "none", stroke: "rgba(255,255,255,.55)", "stroke-width": 0.8 }, svg);
    for (let r = 0; r < data.grid.rows; r++) {
      for (let c = 0; c < data.grid.cols; c++) {
        const b = box([r, c]);
        el("rect", { x: b.x, y: b.y, width: b.w, height: b.h }, grid);
      }
    }
    const s = box(data.game.start), g = box(data.game.goal);
    el("rect", { x: s.x, y: s.y, width: s.w, height: s.h, fill: "none", stroke: "#28c850", "stroke-width": 3 }, svg);
    el("rect", { x: g.x - 1, y: g.y - 1, width: g.w + 2, height: g.h + 2, fill: "none", stroke: "#e62828",
                 "stroke-width": 3.5 }, svg);
    el("g", { class: "visited" }, svg);
    el("polyline", { class: "path", fill: "none", "stroke-width": 3.2, "stroke-linejoin": "round",
                     "stroke-linecap": "round" }, svg);
    el("g", { class: "dots" }, svg);
    el("circle", { class: "here", r: 7, stroke: "#fff", "stroke-width": 2.2 }, svg);
  }

  function drawPath(svg, actor, side) {
    const cells = cellsOf(actor).slice(0, Math.min(step, actor.steps.length) + 1);
    const colour = COLOURS[side];
    const visited = svg.querySelector("g.visited");
    visited.replaceChildren();
    for (const c of cells) {
      if (c[0] < 0 || c[1] < 0 || c[0] >= data.grid.rows || c[1] >= data.grid.cols) {
        const b = box(c);       // off the area: the black patch the player saw
        el("rect", { x: b.x, y: b.y, width: b.w, height: b.h, fill: "#000", stroke: "#777", "stroke-width": 0.8 }, visited);
      }
    }
    const pts = cells.map(centre);
    const line = svg.querySelector("polyline.path");
    line.setAttribute("points", pts.map((p) => p.join(",")).join(" "));
    line.setAttribute("stroke", colour);
    const dots = svg.querySelector("g.dots");
    dots.replaceChildren();
    pts.slice(0, -1).forEach((p) => el("circle", { cx: p[0], cy: p[1], r: 3.2, fill: colour }, dots));
    const here = svg.querySelector("circle.here");
    const last = pts[pts.length - 1];
    here.setAttribute("cx", last[0]);
    here.setAttribute("cy", last[1]);
    here.setAttribute("fill", colour);
  }

  // ---- the probabilities ---------------------------------------------------------------
  function compass(box, probs, taken, note) {
    box.replaceChildren();
    // the most likely move, when there is one (a uniform distribution has none)
    const top = probs ? Math.max(...probs) : 0;
    const best = probs && probs.filter((p) => p > top - 1e-9).length === 1 ? probs.indexOf(top) : -1;
    for (const a of LAYOUT) {
      const d = document.createElement("div");
      d.className = "pc";
      if (a === 8) {
        d.classList.add("mid");
        d.textContent = note || "";
      } else {
        const p = probs ? probs[a] : null;
        const bar = document.createElement("div");
        bar.className = "bar-v";
        bar.style.height = `${p === null ? 0 : Math.round(p * 100)}%`;
        const arrow = document.createElement("span");
        arrow.className = "arrow";
        arrow.textContent = ARROWS[a];
        const pct = document.createElement("span");
        pct.className = "pct";
        pct.textContent = p === null ? "–" : `${(100 * p).toFixed(p >= 0.995 || p < 0.001 ? 0 : 1)}%`;
        d.append(bar, arrow, pct);
        d.title = `${data.actions[a]}: ${p === null ? "–" : (100 * p).toFixed(2) + "%"}`;
        d.dataset.action = a;
        if (a === taken) d.classList.add("taken");
        if (a === best) d.classList.add("argmax");
      }
      box.appendChild(d);
    }
  }

  function fmt(v, digits, unit) {
    return v === null || v === undefined ? "–" : `${Number(v).toFixed(digits)}${unit}`;
  }

  function facts(dl, rows) {
    dl.replaceChildren();
    for (const [k, v] of rows) {
      const dt = document.createElement("dt");
      dt.textContent = k;
      const dd = document.createElement("dd");
      dd.textContent = v;
      dl.append(dt, dd);
    }
  }

  function render(side) {
    const col = $(`col-${side}`);
    const actor = data[side];
    const svg = col.querySelector("svg");
    const title = col.querySelector(".col-title");
    const outcome = col.querySelector(".col-outcome");
    const probsTitle = col.querySelector(".probs-title");
    const comp = col.querySelector(".compass");
    if (!actor) {
      title.textContent = side === "agent" ? (data.agent_name || "no agent") : "Participant";
      outcome.textContent = "";
      svg.replaceChildren();
      facts(col.querySelector(".step-facts"), [["", data.agent_error || "No agent to compare with."]]);
      comp.replaceChildren();
      probsTitle.textContent = "";
      col.querySelector(".patch-now").removeAttribute("src");
      return;
    }
    title.textContent = side === "human" ? `Participant ${actor.participant}` : `Agent ${actor.actor}`;
    outcome.textContent = actor.outcome === "success" ? `reached the goal in ${actor.n_moves}`
      : `${actor.outcome.replaceAll("_", " ")} (${actor.residual_distance} from the goal)`;
    outcome.className = `oc col-outcome oc-${actor.outcome}`;
    drawPath(svg, actor, side);
    const k = Math.min(step, actor.steps.length);          // moves made so far
    const last = k > 0 ? actor.steps[k - 1] : null;
    const next = k < actor.steps.length ? actor.steps[k] : null;
    col.querySelector(".patch-now").src = last ? last.patch : actor.start_patch;
    col.querySelector(".patch-goal").src = data.goal_patch;
    const cell = last ? last.to : data.game.start;
    const rows = [["Moves made", `${k} of ${actor.n_moves}${k === actor.n_moves ? " (end)" : ""}`],
                  ["Cell", `(${cell[0]}, ${cell[1]})`]];
    if (last) {
      rows.push(["Last move", `${ARROWS[last.action] || "jump"} ${last.action_name}`]);
      if (side === "human") {
        rows.push(["Reaction time", fmt(last.reaction_ms, 0, " ms")], ["Time left", fmt(last.time_left_s, 1, " s")]);
      } else {
        rows.push(["Time to choose", fmt(last.think_ms, 2, " ms")]);
      }
    }
    if (side === "human" && k === actor.n_moves && actor.time_used_s !== null) rows.push(["Game time", fmt(actor.time_used_s, 1, " s")]);
    facts(col.querySelector(".step-facts"), rows);
    // the distribution over the next move at this state, and the move actually taken next
    let probs = null, note = "";
    if (side === "agent") {
      probsTitle.textContent = `${actor.actor}: next move`;
      probs = next ? next.probs : null;
      note = next ? "" : "game over";
    } else {
      const along = actor.probe && actor.probe.along;
      probsTitle.textContent = data.agent_name ? `${data.agent_name} at the participant's state: next move` : "";
      probs = next && along ? along[k] : null;
      note = !next ? "game over" : along ? "" : "–";
    }
    compass(comp, probs, next ? next.action : -1, note || (next ? "next:\n" + (ARROWS[next.action] || "") : ""));
    if (!data.agent_name && side === "human") comp.replaceChildren();
  }

  function update() {
    $("step-slider").value = step;
    $("step-label").textContent = `step ${step} of ${maxStep}`;
    render("human");
    render("agent");
  }

  function go(k) {
    step = Math.max(0, Math.min(maxStep, k));
    update();
    if (step >= maxStep) stop();
  }

  function stop() {
    if (timer) clearInterval(timer);
    timer = null;
    $("btn-play").textContent = "▶ Play";
  }

  function play() {
    if (timer) { stop(); return; }
    if (step >= maxStep) step = 0;
    $("btn-play").textContent = "❚❚ Pause";
    update();
    timer = setInterval(() => go(step + 1), Number($("speed").value));
  }

  async function load(agent) {
    stop();
    showError("");
    $("game-info").textContent = "Loading… (an agent that has not played this game plays it now)";
    const url = root.dataset.api + (agent ? `?agent=${encodeURIComponent(agent)}` : "");
    const r = await fetch(url, { credentials: "same-origin", cache: "no-store" });
    if (r.status === 401) { location.reload(); return; }
    const body = await r.json().catch(() => null);
    if (!r.ok) { showError((body && body.detail) || `loading failed (${r.status})`); return; }
    data = body;
    const g = data.game;
    $("game-info").textContent = `${g.area_id} · difficulty ${g.difficulty} · start (${g.start}) → goal (${g.goal}) · T = ${g.max_moves}`
      + (g.time_limit_s ? ` · ${g.time_limit_s} s` : "") + (g.practice ? " · practice" : "");
    maxStep = Math.max(data.human.steps.length, data.agent ? data.agent.steps.length : 0);
    $("step-slider").max = maxStep;
    for (const side of ["human", "agent"]) {
      const svg = $(`col-${side}`).querySelector("svg");
      if (data[side]) drawStatic(svg);
    }
    if (data.agent_error) showError(data.agent_error);
    root.dataset.loaded = "1";
    go(0);
  }

  $("btn-first").addEventListener("click", () => { stop(); go(0); });
  $("btn-prev").addEventListener("click", () => { stop(); go(step - 1); });
  $("btn-next").addEventListener("click", () => { stop(); go(step + 1); });
  $("btn-last").addEventListener("click", () => { stop(); go(maxStep); });
  $("btn-play").addEventListener("click", play);
  $("step-slider").addEventListener("input", (e) => { stop(); go(Number(e.target.value)); });
  $("speed").addEventListener("change", () => { if (timer) { stop(); play(); } });
  $("agent-select").addEventListener("change", (e) => {
    const u = new URL(location.href);
    u.searchParams.set("agent", e.target.value);
    history.replaceState(null, "", u);
    load(e.target.value).catch((err) => showError(String(err)));
  });
  document.addEventListener("keydown", (e) => {
    if (e.target.closest("input, select, textarea")) return;
    if (e.key === "ArrowRight") { stop(); go(step + 1); e.preventDefault(); }
    else if (e.key === "ArrowLeft") { stop(); go(step - 1); e.preventDefault(); }
    else if (e.key === " ") { play(); e.preventDefault(); }
    else if (e.key === "Home") { stop(); go(0); }
    else if (e.key === "End") { stop(); go(maxStep); }
  });

  load(root.dataset.agent).catch((err) => showError(String(err)));
})();
