// The study's game page. The server holds the game: this script shows what it is told,
// sends moves (with their step index, so a retried request never moves twice), displays
// the server's clock, and reports page events. No build step: plain browser JavaScript.
"use strict";

(() => {
  const app = document.getElementById("app");
  if (!app) return;
  const study = app.dataset.study;
  const $ = (id) => document.getElementById(id);
  const SCREENS = ["screen-loading", "screen-lobby", "screen-ready", "screen-game", "screen-result"];
  // Action ids are the rules' (0 = up, then clockwise); keys as shown on screen.
  const KEYS = { KeyW: 0, KeyE: 1, KeyD: 2, KeyC: 3, KeyX: 4, KeyZ: 5, KeyA: 6, KeyQ: 7,
                 ArrowUp: 0, ArrowRight: 2, ArrowDown: 4, ArrowLeft: 6 };
  const STEPS = [[-1, 0], [-1, 1], [0, 1], [1, 1], [1, 0], [1, -1], [0, -1], [-1, -1]];

  let session = null;     // the server's view of this participant
  let game = null;        // the server's view of the current game
  let screen = "screen-loading";
  let busy = false;       // a request that changes the game is in flight
  let shownAt = 0;        // performance.now() when the current patch appeared
  let deadline = 0;       // performance.now() at which the server's clock runs out
  let tick = null;

  // ---- talking to the server -------------------------------------------------------
  class ApiError extends Error {
    constructor(status, body) {
      super((body && body.detail) || `request failed (${status})`);
      this.status = status;
      this.code = body && body.error;
    }
  }

  async function api(method, path, body, retries = 0) {
    for (let attempt = 0; ; attempt++) {
      try {
        const r = await fetch(path, {
          method, credentials: "same-origin", cache: "no-store",
          headers: body === undefined ? {} : { "content-type": "application/json" },
          body: body === undefined ? undefined : JSON.stringify(body),
        });
        if (r.status === 204) return null;
        const data = await r.json().catch(() => null);
        if (!r.ok) throw new ApiError(r.status, data);
        return data;
      } catch (e) {
        // Network trouble: retry (safe: moves carry their step index, starts are idempotent).
        if (e instanceof ApiError || attempt >= retries) throw e;
        showError("Connection problem, retrying…");
        await new Promise((res) => setTimeout(res, 500 * (attempt + 1)));
      }
    }
  }

  function event(kind, detail) {
    const body = { kind, client_ms: Math.round(performance.now()) };
    if (game && game.game) body.game = game.game;
    if (detail) body.detail = detail;
    const url = `/api/s/${study}/events`;
    if (kind === "unload" && navigator.sendBeacon) {
      navigator.sendBeacon(url, new Blob([JSON.stringify(body)], { type: "application/json" }));
      return;
    }
    api("POST", url, body).catch(() => {});
  }

  // ---- screens ----------------------------------------------------------------------
  function show(id) {
    screen = id;
    for (const s of SCREENS) $(s).hidden = s !== id;
    const first = $(id).querySelector(".btn.primary:not([hidden])");
    if (first && id !== "screen-game") first.focus({ preventScroll: true });
  }

  function showError(text) {
    const el = $("error");
    el.textContent = text || "";
    el.hidden = !text;
  }

  function phaseLabel() {
    const el = $("phase-label");
    if (!session) { el.textContent = ""; return; }
    if (game && game.practice) el.textContent = "Practice game";
    else if (game && game.number) el.textContent = `Game ${game.number} of ${game.of}`;
    else if (session.phase === "practice") el.textContent = "Practice";
    else el.textContent = "";
  }

  async function refresh() {
    session = await api("GET", `/api/s/${study}/session`, undefined, 3);
    game = session.current;
    route();
  }

  function route() {
    showError("");
    if (session.phase === "done") { location.assign(`/s/${study}/done`); return; }
    if (session.phase === "withdrawn") { location.assign(`/s/${study}/withdrawn`); return; }
    phaseLabel();
    if (game && game.status === "playing") return showGame(true);
    if (game && game.status === "assigned") return showReady();
    if (session.phase === "practice") return showLobby();
    // Scored phase with no game left to hand out: the server will say we are done.
    location.assign(`/s/${study}/done`);
  }

  function showLobby() {
    const n = session.practice_played;
    $("practice-count").textContent = n === 0 ? "You have not played a practice game yet."
      : `Practice games played: ${n}.`;
    show("screen-lobby");
  }

  function showReady() {
    $("ready-title").textContent = game.practice ? "Practice game" : `Game ${game.number} of ${game.of}`;
    for (const el of document.querySelectorAll(".limit-moves")) el.textContent = game.max_moves;
    for (const el of document.querySelectorAll(".limit-time")) el.textContent = Math.round(game.time_limit_s);
    show("screen-ready");
  }

  // ---- the game ---------------------------------------------------------------------
  function seenImages() {
    const m = new Map();
    for (const s of game.seen || []) m.set(s.cell.join(","), s.image);
    return m;
  }

  function inside(r, c) {
    return r >= 0 && c >= 0 && r < game.grid.rows && c < game.grid.cols;
  }

  async function loadImage(img, src) {
    if (img.getAttribute("src") !== src) img.src = src;
    try { await img.decode(); } catch (_) { /* shown when it arrives */ }
  }

  function drawMap(seen) {
    const map = $("map");
    const [pr, pc] = game.position;
    const cells = game.path.concat([game.position]);
    const r0 = Math.min(-1, ...cells.map((x) => x[0])), r1 = Math.max(game.grid.rows, ...cells.map((x) => x[0]));
    const c0 = Math.min(-1, ...cells.map((x) => x[1])), c1 = Math.max(game.grid.cols, ...cells.map((x) => x[1]));
    map.style.gridTemplateColumns = `repeat(${c1 - c0 + 1}, var(--map-cell))`;
    const frag = document.createDocumentFragment();
    for (let r = r0; r <= r1; r++) {
      for (let c = c0; c <= c1; c++) {
        const d = document.createElement("div");
        const on = inside(r, c);
        d.className = "mc " + (on ? "in" : "out");
        if (on && r === 0) d.classList.add("edge-t");
        if (on && r === game.grid.rows - 1) d.classList.add("edge-b");
        if (on && c === 0) d.classList.add("edge-l");
        if (on && c === game.grid.cols - 1) d.classList.add("edge-r");
        const src = seen.get(`${r},${c}`);
        if (src) {
          const img = document.createElement("img");
          img.src = src;
          img.alt = "";
          d.appendChild(img);
          d.classList.add("seen");
        }
        if (r === game.start[0] && c === game.start[1]) {
          d.classList.add("start");
          const s = document.createElement("span");
          s.className = "tag";
          s.textContent = "S";
          d.appendChild(s);
        }
        if (r === pr && c === pc) d.classList.add("here");
        frag.appendChild(d);
      }
    }
    map.replaceChildren(frag);
    const where = inside(pr, pc) ? `row ${pr + 1}, column ${pc + 1}` : "outside the image";
    map.setAttribute("aria-label", `Map of the ${game.grid.rows} by ${game.grid.cols} grid: you are at ${where}; ` +
      `${seen.size} squares seen`);
  }

  function drawRing(seen) {
    const [pr, pc] = game.position;
    for (const b of document.querySelectorAll(".nb")) {
      const a = Number(b.dataset.action);
      const r = pr + STEPS[a][0], c = pc + STEPS[a][1];
      const out = !inside(r, c);
      b.classList.toggle("outside", out);
      const peek = b.querySelector(".peek");
      const src = seen.get(`${r},${c}`);
      b.classList.toggle("visited", Boolean(src));
      if (src) peek.src = src; else peek.removeAttribute("src");
      b.disabled = busy || game.status !== "playing";
      const base = b.getAttribute("aria-label").replace(/ —.*$/, "");
      b.setAttribute("aria-label", base + (out ? " — outside the image" : src ? " — seen before" : ""));
    }
  }

  async function showGame(fresh) {
    // Load the new patches first, then change the whole screen at once.
    if (fresh) await loadImage($("goal"), game.goal_image);
    await loadImage($("current"), game.current_image);
    const seen = seenImages();
    app.dataset.game = game.status;     // "playing" or "finished": for tests and styles
    $("moves-left").textContent = game.moves_left;
    $("moves-max").textContent = game.max_moves;
    $("offarea").hidden = game.on_area;
    $("current").parentElement.classList.toggle("reached", game.outcome === "success");
    drawRing(seen);
    drawMap(seen);
    phaseLabel();
    if (screen !== "screen-game") show("screen-game");
    shownAt = performance.now();
    if (fresh) {
      startClock(game.time_left_ms);
      event("game_shown", { moves_made: game.moves_made });
    }
  }

  function startClock(ms) {
    if (ms === null || ms === undefined) return;
    deadline = performance.now() + ms;
    clearInterval(tick);
    tick = setInterval(drawClock, 100);
    drawClock();
  }

  let askedTimeout = false;
  function drawClock() {
    const left = Math.max(0, deadline - performance.now());
    const limit = game.time_limit_s * 1000;
    $("time-left").textContent = Math.ceil(left / 1000);
    $("time-bar").style.width = `${(100 * left) / limit}%`;
    $("timer").classList.toggle("low", left < 10000);
    if (left <= 0 && !askedTimeout && game.status === "playing") {
      askedTimeout = true;
      clockRanOut();
    }
  }

  async function clockRanOut() {
    try {
      const g = await api("POST", `/api/games/${game.game}/timeout`, {}, 3);
      game = g;
      if (g.status === "finished") { stopClock(); return showResult(); }
      askedTimeout = false;          // the server says there is time left: follow its clock
      startClock(g.time_left_ms);
    } catch (e) {
      askedTimeout = false;
      handle(e);
    }
  }

  function stopClock() {
    clearInterval(tick);
    tick = null;
  }

  function setBusy(on) {
    busy = on;
    app.dataset.busy = on ? "1" : "0";   // input is ignored while a move is on its way
  }

  async function move(action) {
    if (busy || !game || game.status !== "playing" || screen !== "screen-game") return;
    setBusy(true);
    drawRing(seenImages());
    const body = { step: game.moves_made, action, reaction_ms: Math.round((performance.now() - shownAt) * 10) / 10 };
    try {
      game = await api("POST", `/api/games/${game.game}/moves`, body, 5);
      showError("");
      if (game.status === "finished") {
        stopClock();
        await showGame(false);
        setTimeout(showResult, 600);   // let the last patch be seen before the result
      } else {
        await showGame(false);
        startClock(game.time_left_ms);
      }
    } catch (e) {
      if (e.code === "time_up" || e.code === "game_over") {
        stopClock();
        game = await api("GET", `/api/games/${game.game}`, undefined, 3);
        showResult();
      } else handle(e);
    } finally {
      setBusy(false);
      if (game && screen === "screen-game") drawRing(seenImages());
    }
  }

  function showResult() {
    const g = game;
    const moves = g.moves_made === 1 ? "1 move" : `${g.moves_made} moves`;
    const title = { success: "You found the goal!", out_of_moves: "Out of moves", timeout: "Time is up" }[g.outcome];
    $("result-title").textContent = title || "Game over";
    $("result-text").textContent = g.outcome === "success"
      ? `You reached the goal in ${moves} and ${g.time_used_s} seconds.`
      : g.outcome === "timeout" ? `The ${Math.round(g.time_limit_s)} seconds ran out after ${moves}. The goal was not reached.`
      : `You used all ${g.max_moves} moves without reaching the goal.`;
    const practice = g.practice;
    const last = !practice && g.number === g.of;
    $("btn-next").hidden = practice;
    $("btn-next").firstChild.textContent = last ? "Finish " : "Next game ";
    $("btn-again").hidden = !practice;
    $("btn-scored-2").hidden = !practice;
    show("screen-result");
    event("result_shown", { outcome: g.outcome });
  }

  function handle(e) {
    if (e instanceof ApiError && e.status === 401) {
      showError("Your session was not found in this browser. Please open your study link again.");
      return;
    }
    if (e instanceof ApiError && (e.code === "withdrawn" || e.code === "finished" || e.code === "released"
        || e.code === "not_next")) {
      refresh().catch(handle);
      return;
    }
    showError(e.message || "Something went wrong. Please reload the page.");
  }

  // ---- actions ----------------------------------------------------------------------
  async function newPractice() {
    if (busy) return;
    setBusy(true);
    try {
      game = await api("POST", `/api/s/${study}/practice`, {}, 3);
      session.phase = "practice";
      phaseLabel();
      showReady();
    } catch (e) { handle(e); } finally { setBusy(false); }
  }

  async function beginScored() {
    if (busy) return;
    const n = app.dataset.scored;
    if (!confirm(`Start the ${n} games that count? There is no more practice after this.`)) return;
    setBusy(true);
    try {
      session = await api("POST", `/api/s/${study}/scored`, {}, 3);
      game = session.current;
      route();
    } catch (e) { handle(e); } finally { setBusy(false); }
  }

  async function startGame() {
    if (busy || !game) return;
    setBusy(true);
    try {
      game = await api("POST", `/api/games/${game.game}/start`, {}, 3);
      askedTimeout = false;
    } catch (e) { setBusy(false); return handle(e); }
    setBusy(false);
    await showGame(true);
  }

  $("btn-practice").addEventListener("click", newPractice);
  $("btn-again").addEventListener("click", newPractice);
  $("btn-scored").addEventListener("click", beginScored);
  $("btn-scored-2").addEventListener("click", beginScored);
  $("btn-start").addEventListener("click", startGame);
  $("btn-next").addEventListener("click", () => refresh().catch(handle));
  for (const b of document.querySelectorAll(".nb")) {
    b.addEventListener("click", () => move(Number(b.dataset.action)));
  }
  document.addEventListener("keydown", (e) => {
    if (e.repeat || e.ctrlKey || e.metaKey || e.altKey) return;
    if (screen === "screen-game" && e.code in KEYS) {
      e.preventDefault();
      move(KEYS[e.code]);
    } else if (e.code === "Space" && screen === "screen-ready") {
      e.preventDefault();
      startGame();
    } else if (e.code === "Space" && screen === "screen-result" && !$("btn-next").hidden) {
      e.preventDefault();
      refresh().catch(handle);
    }
  });
  const wf = $("withdraw-form");
  if (wf) wf.addEventListener("submit", (e) => {
    if (!confirm("Withdraw from the study? You cannot continue afterwards.")) e.preventDefault();
  });

  // ---- page events ------------------------------------------------------------------
  document.addEventListener("visibilitychange", () => event(document.hidden ? "hidden" : "visible"));
  window.addEventListener("blur", () => event("focus_lost"));
  window.addEventListener("focus", () => event("focus_back"));
  window.addEventListener("pagehide", () => event("unload"));
  setInterval(() => { if (!document.hidden) api("POST", `/api/s/${study}/ping`, {}).catch(() => {}); }, 60000);

  const nav = performance.getEntriesByType("navigation")[0];
  refresh().then(() => {
    event(nav && nav.type === "reload" ? "reload" : "page_load",
          { navigation: nav ? nav.type : "unknown", resumed_game: Boolean(game && game.status === "playing") });
  }).catch(handle);
})();
