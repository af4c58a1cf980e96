// The study's game page. The server holds the game: this script shows what it is told, sends
// moves (with their step index, so a retried request never moves twice), shows the server's
// clock and reports page events. Every tab follows the server: one that falls behind (another
// tab moved, the game ended) fetches the game again and says so in plain words, never the
// server's text. No build step: plain browser JavaScript.
"use strict";

(() => {
  const app = document.getElementById("app");
  if (!app) return;
  const study = app.dataset.study;
  const $ = (id) => document.getElementById(id);
  const SCREENS = ["screen-loading", "screen-lobby", "screen-ready", "screen-game", "screen-result"];
  // The rules' action table as the server renders it (model.rules): id, name, delta, key (the
  // letter on the key cap), codes (KeyboardEvent.code values), glyph.
  const ACTIONS = JSON.parse(app.dataset.actions);
  const BY_KEY = Object.create(null), BY_CODE = Object.create(null);
  for (const a of ACTIONS) {
    BY_KEY[a.key.toLowerCase()] = a.id;
    for (const c of a.codes) (c.startsWith("Key") ? BY_CODE : BY_KEY)[c] = a.id;   // arrows: key = code
    BY_CODE[`Numpad${5 - 3 * a.delta[0] + a.delta[1]}`] = a.id;                   // 7 8 9 / 4 6 / 1 2 3
  }
  const SAY = {
    moved: "This game moved on in another tab; showing where it is now.",
    ended: "This game ended in another tab; here is how it went.",
    away: "The study moved on in another tab; showing where it is now.",
    late: "Time ran out before that move reached the server.",
    slept: "The time ran out while this page was not in view.",
    released: "This game was set aside after a long break; showing where the study is now.",
    lost: "This browser has lost your place in the study. Please open your study link again.",
    net: "Connection problem, retrying…",
    offline: "The server cannot be reached. Please check your connection; your game is kept.",
    other: "Something went wrong. Please reload the page.",
    back: "The game is still running. To leave the study, use Withdraw at the top.",
    wait: "Your moves are on their way: one moment.",
  };

  let session = null;     // the server's view of this participant
  let game = null;        // the server's view of the current game
  let screen = "screen-loading";
  let busy = false;       // a request that changes the game is in flight
  let epoch = 0;          // counts this tab's moves: a state fetched before the latest one is old
  const queue = [];       // [action, reaction ms] asked for while a move was on its way: played in order
  let shownAt = 0;        // performance.now() when the current patch appeared
  let deadline = 0;       // performance.now() at which the server's clock runs out
  let tick = null;
  let askedTimeout = false;
  const chan = window.BroadcastChannel ? new BroadcastChannel(`airloc-${study}`) : null;
  const plural = (n, word) => `${n} ${word}${n === 1 ? "" : "s"}`;
  const playing = () => game && game.status === "playing" && screen === "screen-game";

  // ---- talking to the server -------------------------------------------------------
  class ApiError extends Error {
    constructor(status, body) {
      super(`request failed (${status})`);   // body.detail is for developers: never shown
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
        note(SAY.net, true);
        await new Promise((res) => setTimeout(res, 500 * (attempt + 1)));
      }
    }
  }
  const fetchGame = (retries) => api("GET", `/api/games/${game.game}`, undefined, retries);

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

  function tell() {   // the other tabs of this study: look again
    if (chan && game) chan.postMessage({ game: game.game, moves: game.moves_made, status: game.status });
  }

  // ---- screens ----------------------------------------------------------------------
  function show(id) {
    screen = id;
    for (const s of SCREENS) $(s).hidden = s !== id;
    if (id !== "screen-game") stopClock();
    const first = $(id).querySelector(".btn.primary:not([hidden])");
    if (first) first.focus({ preventScroll: true });
  }

  // A message in the box of the screen on show: beside the board in a game, on the card elsewhere.
  function note(text, bad) {
    const where = { "screen-game": "status", "screen-result": "result-note" }[screen] || "error";
    for (const id of ["status", "result-note", "error"]) {
      const el = $(id), t = id === where && text ? text : "";
      if (el.textContent !== t) el.textContent = t;
      if (id !== "status") el.hidden = !t;
    }
    $("status").classList.toggle("bad", Boolean(bad));
  }

  function phaseLabel() {
    $("phase-label").textContent = !session ? "" : game && game.practice ? "Practice game"
      : game && game.number ? `Game ${game.number} of ${game.of}` : session.phase === "practice" ? "Practice" : "";
  }

  async function refresh(msg) {
    session = await api("GET", `/api/s/${study}/session`, undefined, 3);
    game = session.current;
    await route();
    if (msg) note(msg);
  }

  function route() {
    note("");
    if (session.phase === "done") return location.assign(`/s/${study}/done`);
    if (session.phase === "withdrawn") return location.assign(`/s/${study}/withdrawn`);
    phaseLabel();
    if (game && game.status === "playing") return showGame(true);
    if (game && game.status === "assigned") return showReady();
    if (session.phase === "practice") return showLobby();
    // Scored phase with no game left to hand out: the server will say we are done.
    location.assign(`/s/${study}/done`);
  }

  function showLobby() {
    const n = session.practice_played;
    $("practice-count").textContent = n === 0 ? "You have not played a practice game yet." : `Practice games played: ${n}.`;
    show("screen-lobby");
  }

  function showReady() {
    $("ready-title").textContent = game.practice ? "Practice game" : `Game ${game.number} of ${game.of}`;
    const t = game.time_limit_s;
    $("limits").textContent = plural(game.max_moves, "move") + (t ? ` and ${plural(Math.round(t), "second")}` : "");
    show("screen-ready");
  }

  // In the lobby or before a start: has another tab moved the study on?
  async function follow() {
    if (busy || !session) return;
    const s = await api("GET", `/api/s/${study}/session`);
    const key = (g) => (g ? g.game + g.status : "");
    if (busy || (screen !== "screen-lobby" && screen !== "screen-ready")) return;
    const same = s.phase === session.phase && key(s.current) === key(game);
    session = s;
    if (!same) { game = s.current; await route(); note(SAY.away); }
  }

  // ---- the game ---------------------------------------------------------------------
  // Patches the server sent inline with a move (data: URIs), by their URL: the map and the move
  // buttons show them without asking the server again. Kept for the current game only.
  const inline = new Map();
  let inlineGame = null;
  const srcOf = (url) => inline.get(url) || url;

  function keepInline() {
    if (inlineGame !== game.game) { inline.clear(); inlineGame = game.game; }
    if (game.current_image_data) inline.set(game.current_image, game.current_image_data);
  }

  function seenImages() {
    const m = new Map();
    for (const s of game.seen || []) m.set(s.cell.join(","), srcOf(s.image));
    return m;
  }

  const inside = (r, c) => r >= 0 && c >= 0 && r < game.grid.rows && c < game.grid.cols;

  async function loadImage(img, src) {
    if (img.getAttribute("src") !== src) img.src = src;
    try { await img.decode(); } catch (_) { /* shown when it arrives */ }
  }

  // The map: a window of cells (the grid and a margin of one) in a box of fixed size. Off the
  // area it pans to keep the player a cell from its edge; nothing else on the page moves.
  function drawMap(seen) {
    const map = $("map"), { rows, cols } = game.grid, [pr, pc] = game.position, V = Math.max(rows, cols) + 2;
    const from = (n, p) => Math.max(Math.min(Math.floor((n - V) / 2), p - 1), p + 2 - V);
    const r0 = from(rows, pr), c0 = from(cols, pc), cells = [];
    map.style.gridTemplateColumns = map.style.gridTemplateRows = `repeat(${V}, 1fr)`;
    for (let r = r0; r < r0 + V; r++) {
      for (let c = c0; c < c0 + V; c++) {
        const d = document.createElement("div"), src = seen.get(`${r},${c}`);
        d.className = ["mc", ...(inside(r, c) ? ["in", r === 0 && "edge-t", r === rows - 1 && "edge-b",
          c === 0 && "edge-l", c === cols - 1 && "edge-r"] : ["out"]), src && "seen", r === pr && c === pc && "here"]
          .filter(Boolean).join(" ");
        if (src) d.appendChild(Object.assign(document.createElement("img"), { src, alt: "" }));
        if (r === game.start[0] && c === game.start[1]) {
          d.appendChild(Object.assign(document.createElement("span"), { className: "tag", textContent: "S" }));
        }
        cells.push(d);
      }
    }
    map.replaceChildren(...cells);
    // Far off the area, the window no longer shows it: point the way back.
    const hint = $("maphint"), clamp = (x, n) => Math.sign(Math.min(Math.max(x, 0), n - 1) - x);
    hint.hidden = !(r0 + V <= 0 || r0 >= rows || c0 + V <= 0 || c0 >= cols);
    if (!hint.hidden) {
      const back = ACTIONS.find((a) => a.delta[0] === clamp(pr, rows) && a.delta[1] === clamp(pc, cols));
      hint.textContent = `${back.glyph} the image is this way`;
    }
    map.setAttribute("aria-label", `Map of the ${rows} by ${cols} grid: you are at ` +
      (inside(pr, pc) ? `row ${pr + 1}, column ${pc + 1}` : "outside the image") + `; ${seen.size} squares seen`);
  }

  function drawRing(seen) {
    const [pr, pc] = game.position;
    for (const b of document.querySelectorAll(".nb")) {
      const a = ACTIONS[Number(b.dataset.action)], r = pr + a.delta[0], c = pc + a.delta[1];
      const out = !inside(r, c), src = seen.get(`${r},${c}`), peek = b.querySelector(".peek");
      b.classList.toggle("outside", out);
      b.classList.toggle("visited", Boolean(src));
      if (src) peek.src = src; else peek.removeAttribute("src");
      b.disabled = game.status !== "playing";   // not while a move is on its way: focus stays
      b.setAttribute("aria-label", `Move ${a.name} (${a.key})` + (out ? " — outside the image" : src ? " — seen before" : ""));
    }
  }

  function guard() {   // Back during a game comes back here (see popstate)
    if (!(history.state && history.state.game)) history.pushState({ game: 1 }, "");
  }

  async function showGame(fresh) {
    // Load the new patches first, then change the whole screen at once.
    if (fresh) await loadImage($("goal"), game.goal_image);
    keepInline();
    await loadImage($("current"), srcOf(game.current_image));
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
      if (game.status === "playing") guard();
      event("game_shown", { moves_made: game.moves_made });
    }
  }

  function startClock(ms) {
    if (ms === null || ms === undefined || game.status !== "playing") return;
    deadline = performance.now() + ms;
    clearInterval(tick);
    tick = setInterval(drawClock, 100);
    drawClock();
  }

  function stopClock() {
    clearInterval(tick);
    tick = null;
  }

  function drawClock() {
    const left = Math.max(0, deadline - performance.now());
    $("time-left").textContent = Math.ceil(left / 1000);
    $("time-bar").style.width = `${left / game.time_limit_s / 10}%`;
    $("timer").classList.toggle("low", left < 10000);
    if (left <= 0 && !askedTimeout && game.status === "playing") {
      askedTimeout = true;
      clockRanOut();
    }
  }

  async function clockRanOut() {
    try {
      const g = await api("POST", `/api/games/${game.game}/timeout`, {}, 3);
      if (g.game !== game.game) return;
      game = g;
      if (g.status === "finished") { tell(); return finish(); }
      askedTimeout = false;          // the server says there is time left: follow its clock
      startClock(g.time_left_ms);
    } catch (e) {
      askedTimeout = false;
      handle(e);
    }
  }

  function setBusy(on) {
    busy = on;
    app.dataset.busy = on ? "1" : "0";   // a move is on its way (more input waits in the queue)
  }

  // A move asked for by key or click: sent at once, or after the ones still on their way.
  function ask(action) {
    if (!playing()) return;
    if (queue.length >= 4) return note(SAY.wait);
    queue.push([action, performance.now() - shownAt]);   // reaction time to the patch on screen now
    pump();
  }

  async function pump() {
    while (!busy && queue.length) {
      if (!playing()) { queue.length = 0; return; }
      await move(...queue.shift());
    }
  }

  async function move(action, reaction) {
    setBusy(true);
    epoch++;
    const body = { step: game.moves_made, action, reaction_ms: Math.round(Math.max(0, reaction) * 10) / 10 };
    try {
      const g = await api("POST", `/api/games/${game.game}/moves`, body, 5);
      note("");
      await adopt(g);
      tell();
    } catch (e) {
      queue.length = 0;
      await handle(e);
    } finally {
      setBusy(false);
    }
  }

  // Show a state of the game from the server; `msg` says why it is not the one this tab expected.
  async function adopt(g, msg) {
    game = g;
    await showGame(false);
    if (g.status === "playing") {
      startClock(g.time_left_ms);
      if (msg) note(msg);
    } else if (msg) {
      finish(msg);
    } else {
      stopClock();
      queue.length = 0;
      setTimeout(finish, 600);   // let the last patch be seen before the result
    }
  }

  function finish(msg) {
    stopClock();
    queue.length = 0;
    if (screen !== "screen-result") showResult();
    if (msg) note(msg);
  }

  // Look at the server's game: another tab may have moved it on or ended it.
  async function check() {
    if (!playing() || busy) return;
    const e0 = epoch, token = game.game;
    let g;
    try { g = await fetchGame(0); } catch (e) { if (e instanceof ApiError) handle(e); return; }
    if (e0 !== epoch || busy || !playing() || game.game !== token) return;
    if (g.status === game.status && g.moves_made === game.moves_made) return startClock(g.time_left_ms);
    await adopt(g, g.status === "playing" ? SAY.moved : ["timeout", "abandoned"].includes(g.outcome) ? SAY.slept
      : SAY.ended);
  }

  function wake() {
    if (screen === "screen-game") check();
    else if (screen === "screen-lobby" || screen === "screen-ready") follow().catch(() => {});
  }

  function showResult() {
    const g = game, moves = plural(g.moves_made, "move");
    $("result-title").textContent = { success: "You found the goal!", out_of_moves: "Out of moves",
                                      timeout: "Time is up" }[g.outcome] || "Game over";
    $("result-text").textContent = g.outcome === "success"
      ? `You reached the goal in ${moves} and ${plural(g.time_used_s, "second")}.`
      : g.outcome === "timeout" ? `The ${plural(Math.round(g.time_limit_s), "second")} ran out after ${moves}. The goal was not reached.`
      : g.outcome === "abandoned" ? "This game ended while the page was closed or out of view (or after you withdrew). It is not counted as reached or missed."
      : `You used all ${plural(g.max_moves, "move")} without reaching the goal.`;
    const practice = g.practice;
    $("btn-next").hidden = practice;
    $("btn-next").firstChild.textContent = !practice && g.number === g.of ? "Finish " : "Next game ";
    $("btn-again").hidden = !practice;
    $("btn-scored-2").hidden = !practice;
    show("screen-result");
    note("");
    event("result_shown", { outcome: g.outcome });
  }

  // What the server refused, in plain words, after catching up with it.
  const FOLLOW = { released: SAY.released, not_next: SAY.away, not_started: SAY.away, practice_over: SAY.away,
                   game_running: SAY.away, withdrawn: "", finished: "" };
  async function handle(e) {
    try {
      if (!(e instanceof ApiError)) return note(SAY.offline, true);
      if (e.status === 401) { stopClock(); queue.length = 0; return note(SAY.lost, true); }
      const c = e.code;
      if (game && ["step_taken", "wrong_step", "game_over", "time_up"].includes(c)) {
        const g = await fetchGame(3);
        return adopt(g, c === "time_up" ? SAY.late : g.status === "playing" ? SAY.moved : SAY.ended);
      }
      if (c in FOLLOW) return refresh(FOLLOW[c]);
      note(SAY.other, true);
    } catch (e2) {
      note(e2 instanceof ApiError && e2.status === 401 ? SAY.lost : SAY.offline, true);
    }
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
      tell();
    } catch (e) { handle(e); } finally { setBusy(false); }
  }

  async function beginScored() {
    if (busy) return;
    if (!confirm(`Start the ${app.dataset.scored} games that count? There is no more practice after this.`)) return;
    setBusy(true);
    try {
      session = await api("POST", `/api/s/${study}/scored`, {}, 3);
      game = session.current;
      await route();
      tell();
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
    tell();
  }

  // e.key first: letters as labelled on the player's keyboard (AZERTY's A types "a"). The key's
  // place (e.code) only for keys that type no Latin letter: the number pad, other alphabets.
  function actionOf(e) {
    const k = e.key && e.key.length === 1 ? e.key.toLowerCase() : e.key;
    if (k in BY_KEY) return BY_KEY[k];
    return /^[a-z]$/.test(k) ? undefined : BY_CODE[e.code];
  }

  $("btn-practice").addEventListener("click", newPractice);
  $("btn-again").addEventListener("click", newPractice);
  $("btn-scored").addEventListener("click", beginScored);
  $("btn-scored-2").addEventListener("click", beginScored);
  $("btn-start").addEventListener("click", startGame);
  $("btn-next").addEventListener("click", () => refresh().catch(handle));
  for (const b of document.querySelectorAll(".nb")) {
    b.addEventListener("click", () => {
      b.focus({ preventScroll: true });   // some browsers do not focus a clicked button
      ask(Number(b.dataset.action));
    });
  }
  document.addEventListener("keydown", (e) => {
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    const space = !e.repeat && (e.key === " " || e.code === "Space");
    if (screen === "screen-game") {
      const a = actionOf(e);
      if (a === undefined) return;
      e.preventDefault();
      if (!e.repeat) ask(a);
    } else if (space && screen === "screen-ready") {
      e.preventDefault();
      startGame();
    } else if (space && screen === "screen-result" && !$("btn-next").hidden) {
      e.preventDefault();
      refresh().catch(handle);
    }
  });
  const wf = $("withdraw-form");
  if (wf) wf.addEventListener("submit", (e) => {
    if (!confirm("Withdraw from the study? You cannot continue afterwards.")) e.preventDefault();
  });
  window.addEventListener("popstate", () => {
    if (history.state && history.state.game) return;
    if (playing()) { guard(); note(SAY.back); } else history.back();   // no game running: on back, as asked
  });
  if (chan) chan.onmessage = ({ data }) => {
    if (screen !== "screen-game") wake();
    else if (game && data.game === game.game && (data.moves !== game.moves_made || data.status !== game.status)) check();
  };

  // ---- page events ------------------------------------------------------------------
  document.addEventListener("visibilitychange", () => {
    event(document.hidden ? "hidden" : "visible");
    if (!document.hidden) wake();
  });
  window.addEventListener("blur", () => event("focus_lost"));
  window.addEventListener("focus", () => { event("focus_back"); wake(); });
  window.addEventListener("pageshow", (e) => { if (e.persisted) wake(); });
  window.addEventListener("pagehide", () => event("unload"));
  setInterval(() => { if (!document.hidden) api("POST", `/api/s/${study}/ping`, {}).catch(() => {}); }, 60000);
  setInterval(() => { if (!document.hidden) check(); }, 15000);   // a game moved on or ended elsewhere

  const nav = performance.getEntriesByType("navigation")[0];
  refresh().then(() => {
    event(nav && nav.type === "reload" ? "reload" : "page_load",
          { navigation: nav ? nav.type : "unknown", resumed_game: Boolean(game && game.status === "playing") });
  }).catch(handle);
})();
