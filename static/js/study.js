// The instructions page: report the device once (viewport, screen, pixel ratio, pointer) as a
// page event `device`, and check it against the study's device rules. The server keeps the
// report and checks it again (it is the server that lets a participant on to the games); here
// a device that does not meet the rules goes straight to the polite page that says why.
"use strict";

(() => {
  const link = document.getElementById("to-practice");
  if (!link || !link.dataset.deviceStudy) return;
  const study = link.dataset.deviceStudy;
  const media = (q) => window.matchMedia(q).matches;
  const pointer = media("(pointer: fine)") ? "fine" : media("(pointer: coarse)") ? "coarse" : "none";
  const detail = {
    viewport_w: window.innerWidth, viewport_h: window.innerHeight,
    screen_w: window.screen.width, screen_h: window.screen.height,
    pixel_ratio: Math.round(window.devicePixelRatio * 100) / 100,
    pointer, any_fine_pointer: media("(any-pointer: fine)"), hover: media("(hover: hover)"),
    touch_points: navigator.maxTouchPoints || 0,
    orientation: (window.screen.orientation && window.screen.orientation.type) || "unknown",
  };
  const minW = Number(link.dataset.minWidth), minH = Number(link.dataset.minHeight);
  const fits = !(minW && detail.viewport_w < minW) && !(minH && detail.viewport_h < minH)
    && (link.dataset.touch === "1" || detail.any_fine_pointer);
  const sent = fetch(`/api/s/${study}/events`, {
    method: "POST", credentials: "same-origin", cache: "no-store",
    headers: { "content-type": "application/json" },
    body: JSON.stringify({ kind: "device", client_ms: Math.round(performance.now()), detail }),
  }).catch(() => null);
  if (!fits) {
    sent.then(() => location.assign(`/s/${study}/device`));
    return;
  }
  // Continue only once the report is in: the server checks it before the games.
  link.addEventListener("click", (e) => {
    e.preventDefault();
    sent.then(() => location.assign(link.href));
  });
})();
