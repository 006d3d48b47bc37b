// blanketgen-farm dashboard: short polling of server-rendered fragments, the actions
// (JSON POSTs carrying the page's token) and the keyboard. No framework, no build.
(() => {
  "use strict";
  const $ = (sel, root = document) => root.querySelector(sel);
  const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));
  const body = document.body;
  const tokenMeta = $('meta[name="farm-token"]');
  const token = tokenMeta ? tokenMeta.content : null;
  const pollMs = Number(body.dataset.pollMs || 3000);
  const page = body.dataset.page;

  // -- feedback ------------------------------------------------------------------------
  let toastTimer = null;
  function toast(msg, bad = false) {
    const t = $("#toast");
    t.textContent = msg;
    t.classList.toggle("bad", bad);
    t.classList.add("show");
    clearTimeout(toastTimer);
    toastTimer = setTimeout(() => t.classList.remove("show"), bad ? 6000 : 2500);
  }

  // -- who is reviewing (kept in this browser) -----------------------------------------
  const reviewer = $("#reviewer");
  if (reviewer) {
    reviewer.value = localStorage.getItem("farm-reviewer") || "";
    reviewer.addEventListener("input", () =>
      localStorage.setItem("farm-reviewer", reviewer.value.trim()));
  }
  const who = () => (reviewer ? reviewer.value.trim() : "");

  // Every action bumps `actionSeq` when it starts and when its answer is in; a poll
  // that was under way meanwhile read the ledger before the action and would undo what
  // the action's answer just showed (or drop the item from a filtered view before its
  // new state is shown), so its answer is thrown away and the next poll reads afresh.
  let actionSeq = 0;
  let actionsInFlight = 0;
  async function post(path, payload) {
    if (!token) {
      toast("read-only: open the login link that `farm dashboard` printed", true);
      return null;
    }
    actionSeq += 1;
    actionsInFlight += 1;
    try { return await postNow(path, payload); } finally { actionsInFlight -= 1; actionSeq += 1; }
  }
  async function postNow(path, payload) {
    let res;
    try {
      res = await fetch(path, {
        method: "POST",
        credentials: "same-origin",
        headers: { "Content-Type": "application/json", "X-Farm-Token": token },
        body: JSON.stringify(payload),
      });
    } catch (err) {
      toast(`the dashboard did not answer: ${err}`, true);
      return null;
    }
    let data = null;
    try { data = await res.json(); } catch (_) { /* not JSON */ }
    if (!res.ok) {
      toast((data && data.error) || `${res.status} ${res.statusText}`, true);
      return null;
    }
    return data;
  }

  // -- live regions --------------------------------------------------------------------
  // Every page that changes while a run goes on (overview, jobs, review, workers, a
  // job) has one element with data-poll="<fragment URL>". It is fetched every pollMs
  // with the last ETag; a 304 changes nothing, new HTML is merged into the region (and
  // each data-oob element of it into the page's element with its id). The merge keeps
  // every node that did not change, so a button, a picture or a row the operator is
  // about to click stays where it is; the current item and the selection survive too.
  // Nothing is merged while a dialog is open or a text field of the region has focus.
  function sameShape(a, b) {
    return a.nodeType === Node.ELEMENT_NODE && b.nodeType === Node.ELEMENT_NODE
      && a.tagName === b.tagName && a.childNodes.length === b.childNodes.length
      && a.tagName !== "IMG" && a.tagName !== "SELECT";
  }
  function morphChildren(into, from) {
    const next = Array.from(from.childNodes);
    const prev = Array.from(into.childNodes);
    if (next.length !== prev.length) { into.replaceChildren(...next); return; }
    next.forEach((n, i) => morph(prev[i], n));
  }
  function morph(old, n) {
    if (old.isEqualNode(n)) return;
    if (!sameShape(old, n)) { old.replaceWith(n); return; }
    for (const a of Array.from(old.attributes)) if (!n.hasAttribute(a.name)) old.removeAttribute(a.name);
    for (const a of Array.from(n.attributes)) if (old.getAttribute(a.name) !== a.value) old.setAttribute(a.name, a.value);
    morphChildren(old, n);
  }
  function swapRegion(el, html) {
    const tpl = document.createElement("template");
    tpl.innerHTML = html;
    for (const part of $$("[data-oob][id]", tpl.content)) {
      const old = document.getElementById(part.id);
      part.remove();
      if (old) morph(old, part);
    }
    const curJob = current() ? current().dataset.job : null;
    const chosen = new Set(selected().map((i) => i.dataset.job));
    morphChildren(el, tpl.content);
    const list = items();
    for (const item of list) {
      const on = chosen.has(item.dataset.job);
      if (on !== item.classList.contains("selected")) toggleSelect(item, on);
      item.classList.toggle("cur", false);
    }
    updateSelectedCount();
    if (page !== "job" && list.length) {
      const at = list.findIndex((i) => i.dataset.job === curJob);
      cur = -1;
      setCur(at >= 0 ? at : Math.min(Math.max(lastCur, 0), list.length - 1), false);
    }
    el.dispatchEvent(new CustomEvent("farm:live", { bubbles: true }));
  }
  // A poll that fails (the ledger's Redis does not answer: 503; or the dashboard
  // itself is gone) must not leave the page looking current: a banner says since when
  // it is stale, and the region is greyed until a poll gets through again.
  const down = $("#ledger-down");
  let downSince = null;
  function pollFailed(el, what) {
    if (downSince === null) downSince = new Date();
    const at = downSince.toTimeString().slice(0, 8);
    if (down) {
      down.textContent = `${what} since ${at}: this page shows what it read before then.`;
      down.hidden = false;
    }
    el.classList.add("stale");
  }
  function pollOk(el) {
    downSince = null;
    if (down) down.hidden = true;
    el.classList.remove("stale");
  }
  for (const el of $$("[data-poll]")) {
    const url = el.dataset.poll;
    let etag = null;
    let busy = false;
    const tick = async () => {
      if (busy || actionsInFlight || document.visibilityState !== "visible" || $("dialog[open]")) return;
      const typing = document.activeElement;
      if (typing && el.contains(typing) && ["INPUT", "TEXTAREA", "SELECT"].includes(typing.tagName)
          && typing.type !== "checkbox") return;
      busy = true;
      const seq = actionSeq;
      const overtaken = () => seq !== actionSeq || actionsInFlight > 0;
      try {
        const r = await fetch(url, {
          credentials: "same-origin",
          headers: etag ? { "If-None-Match": etag } : {},
        });
        if (overtaken()) { etag = null; return; } // an action answered meanwhile: read again
        if (r.status === 304) { pollOk(el); return; }
        if (!r.ok) {
          let detail = "";
          try { detail = (await r.json()).error || ""; } catch (_) { /* not JSON */ }
          if (r.status === 503) pollFailed(el, `Ledger unreachable${detail ? ` (${detail})` : ""}`);
          else pollFailed(el, `The dashboard answers ${r.status}${detail ? ` (${detail})` : ""}`);
          return;
        }
        const html = await r.text();
        if (overtaken()) { etag = null; return; }
        etag = r.headers.get("ETag");
        pollOk(el);
        swapRegion(el, html);
        if ($("[data-terminal]", el)) clearInterval(timer); // the job is over
      } catch (_) {
        pollFailed(el, "The dashboard does not answer"); // try again next time
      } finally { busy = false; }
    };
    const timer = setInterval(tick, pollMs);
    el.addEventListener("farm:poll-now", () => { etag = null; busy = false; tick(); });
  }

  // -- the list being reviewed ---------------------------------------------------------
  const items = () => $$(".nav-item");
  let cur = -1;
  let lastCur = 0; // where the cursor was, for a live swap that removed its item
  function setCur(i, scroll = true) {
    const list = items();
    if (!list.length) return;
    i = Math.max(0, Math.min(list.length - 1, i));
    if (list[cur]) list[cur].classList.remove("cur");
    cur = i;
    lastCur = i;
    list[cur].classList.add("cur");
    if (scroll) list[cur].scrollIntoView({ block: "nearest" });
  }
  const current = () => items()[cur] || null;
  if (items().length && page !== "job") setCur(0, false);
  document.addEventListener("click", (e) => {
    const item = e.target.closest(".nav-item");
    if (item) setCur(items().indexOf(item), false);
  });

  function selected() { return $$(".nav-item.selected"); }
  function updateSelectedCount() {
    const n = $("#n-selected");
    if (n) n.textContent = String(selected().length);
  }
  function toggleSelect(item, on) {
    const box = $(".sel", item);
    const value = on === undefined ? !item.classList.contains("selected") : on;
    item.classList.toggle("selected", value);
    if (box) box.checked = value;
    updateSelectedCount();
  }
  document.addEventListener("change", (e) => {
    if (e.target.classList.contains("sel")) {
      toggleSelect(e.target.closest(".nav-item"), e.target.checked);
    }
  });

  // The review page's view counts follow the actions taken on it.
  const VIEW_OF = { succeeded: "review", excluded: "excluded", failed: "failed", running: "running" };
  function bumpView(state, by) {
    const el = VIEW_OF[state] && $(`[data-view="${VIEW_OF[state]}"]`);
    if (el) el.textContent = String(Math.max(0, Number(el.textContent) + by));
  }
  function setState(item, job) {
    if (item.dataset.state !== job.state) { bumpView(item.dataset.state, -1); bumpView(job.state, +1); }
    item.dataset.state = job.state;
    const badge = $(".badge", item);
    if (badge) { badge.className = `badge st-${job.state}`; badge.textContent = job.state; }
    const excl = $(".excl", item);
    if (excl) {
      excl.textContent = job.excluded
        ? `excluded: ${job.exclude_reason}${job.exclude_note ? ` "${job.exclude_note}"` : ""} by ${job.excluded_by}`
        : "";
    }
  }
  const afterAction = (item, job) => {
    if (page === "job") { location.reload(); return; }
    setState(item, job);
    if (page === "review") setCur(items().indexOf(item) + 1);
  };

  // -- actions -------------------------------------------------------------------------
  const dlg = $("#exclude-dialog");
  let dlgItem = null;
  function openExclude(item) {
    if (!dlg || !item) return;
    if (!token) { toast("read-only: open the login link that `farm dashboard` printed", true); return; }
    dlgItem = item;
    $("#exclude-form").reset();
    // A ground-truth suspect most likely goes for that reason; the reviewer still decides.
    const gt = item.dataset.suspect && $('input[name="reason"][value="gt_error"]', dlg);
    if (gt) gt.checked = true;
    $("#exclude-video").textContent = item.dataset.video || item.dataset.job;
    dlg.showModal();
    $('input[name="reason"]:checked', dlg).focus();
  }
  async function confirmExclude() {
    const form = $("#exclude-form");
    const reason = $('input[name="reason"]:checked', form).value;
    const note = form.elements.note.value.trim();
    const item = dlgItem;
    dlg.close();
    const data = await post("/api/exclude", { job: item.dataset.job, reason, note, who: who() });
    if (data) { toast(`excluded ${item.dataset.video || item.dataset.job}: ${reason}`); afterAction(item, data.job); }
  }
  if (dlg) {
    $("#exclude-form").addEventListener("submit", (e) => {
      e.preventDefault();
      if (e.submitter && e.submitter.value === "ok") confirmExclude(); else dlg.close();
    });
    dlg.addEventListener("keydown", (e) => {
      if (e.target.tagName === "TEXTAREA") {
        if (e.key === "Enter" && !e.shiftKey) { e.preventDefault(); confirmExclude(); }
        return;
      }
      const radios = $$('input[name="reason"]', dlg);
      const n = Number(e.key);
      if (n >= 1 && n <= radios.length) { radios[n - 1].checked = true; radios[n - 1].focus(); e.preventDefault(); }
      else if (e.key === "Enter") { e.preventDefault(); confirmExclude(); }
      else if (e.key === "n") { e.preventDefault(); dlg.querySelector("textarea").focus(); }
    });
  }
  async function include(item) {
    if (!item) return;
    const data = await post("/api/include", { job: item.dataset.job, who: who() });
    if (data) { toast(`included ${item.dataset.video || item.dataset.job}: now ${data.state}`); afterAction(item, data.job); }
  }
  async function requeue(list) {
    list = list.filter(Boolean);
    if (!list.length) { toast("nothing selected"); return; }
    const clearBox = $("#requeue-clear");
    const data = await post("/api/requeue", {
      jobs: list.map((i) => i.dataset.job), clear: !!(clearBox && clearBox.checked), who: who(),
    });
    if (!data) return;
    const queued = new Set(data.queued);
    for (const item of list) {
      if (queued.has(item.dataset.job)) { setState(item, { state: "queued", excluded: false }); toggleSelect(item, false); }
    }
    const skipped = Object.entries(data.skipped || {});
    if (skipped.length) toast(`re-queued ${data.queued.length}; skipped ${skipped.map(([j, why]) => `${j.split("/").pop()}: ${why}`).join("; ")}`, !data.queued.length);
    else toast(`re-queued ${data.queued.length}`);
    if (page === "job" && data.queued.length) location.reload();
  }
  async function cancel(list) {
    list = list.filter(Boolean);
    if (!list.length) { toast("nothing selected"); return; }
    const names = list.map((i) => i.dataset.video || i.dataset.job.split("/").pop());
    if (!confirm(`Cancel ${names.length === 1 ? names[0] : `${names.length} jobs`}? A running render is stopped; re-queue brings it back.`)) return;
    const data = await post("/api/cancel", { jobs: list.map((i) => i.dataset.job), who: who() });
    if (!data) return;
    for (const item of list) {
      if (item.dataset.job in data.cancelled) { setState(item, { state: "failed", excluded: false }); toggleSelect(item, false); }
    }
    const skipped = Object.entries(data.skipped || {});
    toast(`cancelled ${Object.keys(data.cancelled).length}${skipped.length ? `; skipped ${skipped.map(([j, why]) => `${j.split("/").pop()}: ${why}`).join("; ")}` : ""}`);
    if (page === "job") location.reload();
  }

  // -- a run's pause, resume and priority (the overview) -------------------------------
  async function runAction(act, extra = {}) {
    const run = body.dataset.run;
    const data = await post(`/api/${act}`, { run, who: who(), ...extra });
    if (!data) return;
    if (act === "pause") toast(`paused ${run}: no new job starts; running ones finish`);
    else if (act === "resume") toast(`resumed ${run}: ${data.published} queued jobs published`);
    else toast(`${run} is now ${data.priority} priority (was ${data.previous}; ${data.moved} waiting jobs moved)`);
    const live = $("[data-poll]");
    if (live) live.dispatchEvent(new CustomEvent("farm:poll-now"));
  }
  document.addEventListener("click", (e) => {
    const btn = e.target.closest("[data-run-action]");
    if (btn) runAction(btn.dataset.runAction);
  });
  // -- a worker's drain, resume and stop (the workers page) ---------------------------
  const workerSays = {
    drain: "finishes its current job and claims no more",
    resume: "claims again (a quarantined worker once its device probe passes)",
    stop: "hands its current job back and exits",
  };
  async function workerAction(act, worker) {
    if (act === "stop" && !confirm(`Stop ${worker}? Its current job goes back to the queue.`)) return;
    const data = await post(`/api/workers/${act}`, { worker, who: who() });
    if (!data) return;
    toast(`${act} ${worker} (by ${data.by}): it ${workerSays[act]}`);
    const live = $("[data-poll]");
    if (live) live.dispatchEvent(new CustomEvent("farm:poll-now"));
  }
  document.addEventListener("click", (e) => {
    const btn = e.target.closest("[data-worker-action]");
    const row = btn && btn.closest("[data-worker]");
    if (row) workerAction(btn.dataset.workerAction, row.dataset.worker);
  });
  document.addEventListener("change", (e) => {
    if (e.target.id === "priority-select") runAction("priority", { priority: e.target.value });
  });

  document.addEventListener("click", (e) => {
    const btn = e.target.closest("[data-action]");
    if (!btn) return;
    const item = btn.closest(".nav-item");
    const act = btn.dataset.action;
    if (act === "exclude") openExclude(item);
    else if (act === "include") include(item);
    else if (act === "requeue") requeue([item]);
    else if (act === "cancel") cancel([item]);
  });
  const cancelSel = $("#cancel-selected");
  if (cancelSel) cancelSel.addEventListener("click", () => cancel(selected()));
  const reqSel = $("#requeue-selected");
  if (reqSel) reqSel.addEventListener("click", () => requeue(selected()));
  const selFailed = $("#select-failed");
  if (selFailed) selFailed.addEventListener("click", () => {
    for (const item of items()) if (item.dataset.state === "failed") toggleSelect(item, true);
  });
  const runSwitch = $("#run-switch");
  if (runSwitch) runSwitch.addEventListener("change", () => { location.href = `/runs/${encodeURIComponent(runSwitch.value)}`; });
  const help = $("#help");
  for (const b of $$("[data-help]")) b.addEventListener("click", () => help.showModal());

  // -- keyboard ------------------------------------------------------------------------
  document.addEventListener("keydown", (e) => {
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    if ($("dialog[open]")) return;
    const tag = (e.target.tagName || "").toLowerCase();
    if (["input", "textarea", "select"].includes(tag) && e.target.type !== "checkbox") return;
    const item = page === "job" ? $("#job-actions") : current();
    switch (e.key) {
      case "j": setCur(cur + 1); break;
      case "k": setCur(cur - 1); break;
      case "x": openExclude(item); break;
      case "i": include(item); break;
      case "r": requeue(selected().length ? selected() : [item]); break;
      case "c": cancel(selected().length ? selected() : [item]); break;
      case " ": if (item && page !== "job") toggleSelect(item); break;
      case "o":
      case "Enter": {
        const a = item && page !== "job" ? $('a[href^="/job/"]', item) : null;
        if (a) location.href = a.href; else return;
        break;
      }
      case "n": { const a = $("[data-page-next]"); if (a) location.href = a.href; break; }
      case "p": { const a = $("[data-page-prev]"); if (a) location.href = a.href; break; }
      case "?": help.showModal(); break;
      default: return;
    }
    e.preventDefault();
  });
})();
