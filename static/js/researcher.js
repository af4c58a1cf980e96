// The researcher pages: live counters (polled every 5 s) and confirmations. Plain JavaScript.
"use strict";

(() => {
  // Forms that ask first (withdrawing a participant).
  for (const f of document.querySelectorAll("form[data-confirm]")) {
    f.addEventListener("submit", (e) => { if (!window.confirm(f.dataset.confirm)) e.preventDefault(); });
  }

  // Export page: the single-file links follow the options of the zip's form.
  const exportForm = document.getElementById("export-form");
  if (exportForm) {
    const sync = () => {
      const q = new URLSearchParams(new FormData(exportForm)).toString();
      for (const a of document.querySelectorAll("a.dl-file")) a.search = q;
    };
    exportForm.addEventListener("change", sync);
    sync();
  }

  const box = document.querySelector("[data-progress-url]");
  if (!box) return;
  const url = box.dataset.progressUrl;

  function get(obj, path) {
    return path.split(".").reduce((o, k) => (o == null ? undefined : o[k]), obj);
  }

  function jobText(j) {
    if (!j) return "idle";
    return `${j.status} ${j.done}/${j.total}` + (j.error ? `: ${j.error}` : "");
  }

  async function poll() {
    if (document.hidden) return;
    let data;
    try {
      const r = await fetch(url, { credentials: "same-origin", cache: "no-store" });
      if (r.status === 401) { location.reload(); return; }   // the session ended: show the login page
      if (!r.ok) return;
      data = await r.json();
    } catch (e) { return; }
    for (const el of box.querySelectorAll("[data-k]")) {
      let v = get(data, el.dataset.k);
      if (el.dataset.k === "at" && typeof v === "string") v = v.slice(11, 19);
      if (v !== undefined && v !== null) el.textContent = v;
    }
    for (const a of data.agents || []) {
      const row = box.querySelector(`tr[data-agent="${CSS.escape(a.name)}"]`);
      if (!row) continue;
      row.querySelector('[data-a="played"]').textContent = `${a.played[0]} / ${a.played[1]}`;
      row.querySelector('[data-a="eval"]').textContent = `${a.eval[0]} / ${a.eval[1]}`;
      row.querySelector('[data-a="job"]').textContent = jobText(a.job);
    }
  }

  setInterval(poll, 5000);
})();
