// The participant's page: instructions, then one group of trials, then the completion code.
// The session token lives in sessionStorage, so a reload (or a server restart) resumes the session.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const KEYS = { f: "fall", j: "stand" };
  const BLANK_MS = 200; // a short blank between pictures, so one does not run into the next
  let session = null;   // {token, images, next, n_trials}
  let shownAt = 0, busy = false;
  let refocus = null;   // the answer button that had the keyboard focus: it gets it back on the next picture
  let retried = false;  // the last answer got no reply: the one given again includes the wait, so no time is sent

  function show(id) {
    for (const s of ["intro", "again", "trial", "done"]) $(s).hidden = s !== id;
  }
  function message(text) {
    $("message").textContent = text || "";
    $("message").hidden = !text;
  }
  async function post(path, body) {
    let r;
    try {
      r = await fetch(path, { method: "POST", headers: { "Content-Type": "application/json" },
                              body: JSON.stringify(body) });
    } catch (e) { // no reply at all (offline, the server restarting): the answer may or may not be recorded
      // (given again, a recorded one gets 409 and the page moves on to where the server is)
      throw Object.assign(new Error("The server cannot be reached right now: please check your connection " +
                                    "and answer again."), { status: 0 });
    }
    const data = await r.json().catch(() => ({ error: "the server did not answer properly" }));
    if (!r.ok) throw Object.assign(new Error(data.error || ("error " + r.status)), { status: r.status });
    return data;
  }
  function finish(code) {
    // The token stays: a reload of this tab shows the code again (the server still knows the session).
    $("completion-code").textContent = code;
    session = null;
    show("done");
  }
  function showTrial() {
    if (session.next >= session.n_trials) return;
    const img = $("stimulus");
    img.classList.add("blank");
    $("progress").textContent = "Picture " + (session.next + 1) + " of " + session.n_trials;
    setButtons(false);
    img.onload = () => setTimeout(() => {
      img.classList.remove("blank");
      shownAt = performance.now();
      retried = false;
      setButtons(true);
      busy = false;
    }, BLANK_MS);
    img.onerror = () => message("The picture did not load: please reload the page.");
    img.src = session.images[session.next];
    if (session.next + 1 < session.n_trials) new Image().src = session.images[session.next + 1]; // preload
  }
  function setButtons(on) {
    $("btn-fall").disabled = !on;
    $("btn-stand").disabled = !on;
    document.body.dataset.ready = on ? "1" : "0"; // lets tests (and people) see when a picture is up
    if (on && refocus) { // disabling the button took the focus away: a keyboard user keeps their place
      refocus.focus();
      refocus = null;
    }
  }
  async function answer(value) {
    if (!session || busy || $("trial").hidden || $("btn-fall").disabled) return;
    busy = true;
    const focused = document.activeElement;
    refocus = focused === $("btn-fall") || focused === $("btn-stand") ? focused : null;
    setButtons(false);
    try {
      const r = await post("/api/answer", { token: session.token, position: session.next, answer: value,
                                            rt_ms: retried ? null : Math.round(performance.now() - shownAt) });
      message("");
      if (r.done) return finish(r.completion_code);
      session.next = r.next;
      showTrial();
    } catch (e) {
      message(e.message);
      if (e.status === 410) { // this session may not go on: back to the start (the id gets another group)
        sessionStorage.removeItem("token");
        session = null;
        busy = false;
        return show("intro");
      }
      if (e.status === 409 || e.status === 403) return resume();
      if (e.status === 0) retried = true;
      busy = false;
      setButtons(true);
    }
  }
  function again(finished) {
    // this id finished a group before and has none under way: its code(s), and the choice to do another
    $("earlier-codes").textContent = finished.map((f) => f.completion_code).join(", ");
    show("again");
  }
  async function start(another) {
    const r = await post("/api/start", { participant_id: $("participant-id").value.trim(), another });
    message("");
    if (!r.token) return again(r.finished);
    begin(r.token, r);
  }
  async function guarded(button, request) {
    // the button stays disabled while its request runs, so a second click sends nothing twice
    button.disabled = true;
    try {
      await request();
    } catch (e) {
      message(e.message);
    } finally {
      button.disabled = false;
    }
  }
  function begin(token, state) {
    sessionStorage.setItem("token", token);
    session = Object.assign({ token }, state);
    if (state.done) return finish(state.completion_code);
    show("trial");
    showTrial();
  }
  async function resume() {
    const token = sessionStorage.getItem("token");
    if (!token) return false;
    try {
      begin(token, await post("/api/state", { token }));
      return true;
    } catch (e) {
      sessionStorage.removeItem("token");
      show("intro");
      return false;
    }
  }

  document.addEventListener("DOMContentLoaded", async () => {
    const q = new URLSearchParams(location.search);
    const id = q.get("workerId") || q.get("PROLIFIC_PID") || q.get("participant") || "";
    if (id) {  // the platform's id: shown, not edited (another id would be another participant)
      $("participant-id").value = id;
      $("participant-id").readOnly = true;
    }
    $("start-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      guarded($("start"), () => start(false));
    });
    $("another").addEventListener("click", () => guarded($("another"), () => start(true)));
    for (const b of [$("btn-fall"), $("btn-stand")]) b.addEventListener("click", () => answer(b.dataset.answer));
    document.addEventListener("keydown", (ev) => {
      // the letter typed; on a layout without Latin letters (Cyrillic, Greek) the key where F and J are
      const letter = /^[a-z]$/i.test(ev.key) ? ev.key.toLowerCase() : { KeyF: "f", KeyJ: "j" }[ev.code];
      const v = KEYS[letter];
      if (v && !ev.repeat && !ev.ctrlKey && !ev.metaKey && !ev.altKey) answer(v);
    });
    await resume();
  });
})();
