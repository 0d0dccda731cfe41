"use strict";
// The e-stop, on its own: no dependency on app.js or on any data the page loads. Buttons with
// data-estop="engage|release" (and data-robot for one robot) and the e-stop forms go through here.
// If fetch is missing or throws before sending, the form is submitted the plain way.
(function () {
  const meta = document.querySelector('meta[name="csrf-token"]');
  const csrf = meta ? meta.content : "";
  const status = document.getElementById("estop-status");

  function show(text, bad) {
    if (!status) return;
    status.textContent = text;
    status.className = bad ? "banner bad" : "banner estop-on";
  }

  async function send(engage, robotId) {
    const url = engage ? "/api/estop" : "/api/estop/release";
    const body = robotId ? { robot_id: robotId } : {};
    const r = await fetch(url, {
      method: "POST",
      credentials: "same-origin",
      headers: { "Content-Type": "application/json", "X-CSRF-Token": csrf },
      body: JSON.stringify(body),
    });
    const data = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(data.error || `HTTP ${r.status}`);
    const who = robotId || "every robot";
    show(`${engage ? "E-STOP ENGAGED" : "e-stop released"} for ${who} at ${new Date().toLocaleTimeString()}`, false);
    document.dispatchEvent(new CustomEvent("sarmesh-estop", { detail: data }));
    return data;
  }
  window.sarmeshEstop = send;

  document.querySelectorAll("form.estop-form").forEach((form) => {
    form.addEventListener("submit", (ev) => {
      if (typeof fetch !== "function") return; // the browser posts the form
      ev.preventDefault();
      const engage = form.action.endsWith("/api/estop");
      send(engage, null).catch((e) => {
        show(`e-stop request failed (${e.message}); retrying as a plain form`, true);
        form.submit();
      });
    });
  });

  document.addEventListener("click", (ev) => {
    const b = ev.target.closest ? ev.target.closest("button[data-estop]") : null;
    if (!b) return;
    ev.preventDefault();
    send(b.dataset.estop === "engage", b.dataset.robot || null).catch((e) =>
      show(`e-stop for ${b.dataset.robot || "all"} failed: ${e.message}`, true),
    );
  });
})();
